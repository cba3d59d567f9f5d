"""One episode of the simulated robot cell, and its log.

Per attempt (CONVENTIONS.md, "Evaluation protocol"; issue 7)::

    render depth -> cloud + instance labels        sim (Scene.render: what the camera sees in its
                                                   workspace box, table included with label -1)
    POST /encode (points, labels, up, plane)       SDK -> service: one crop per visible object; the
                                                   cell's table plane (z = 0), as a calibrated cell knows it
    POST /plan   (cem | rank, seed)                SDK -> service: best grasp first
    execute the best grasp                         sim.trial.execute_grasp: pre-grasp 5 cm back along
                                                   the approach, straight approach, close, lift
    remove lifted objects, park the hand, let the rest settle, remove objects off the workspace

A cluttered episode ends when the table is clear, after ``max_failures`` (paper: 2) consecutive
failures, when the planner returns no grasp, or at ``max_attempts``; an isolated episode is one
attempt. Success = some object came up ``LIFT_SUCCESS`` (0.15 m).

The log holds the scene spec, every request (cloud included unless ``store_clouds=False``) and
response, the executed grasp and the outcome. Nothing else is random: rebuilding the spec and
executing the logged grasps reproduces every cloud and outcome bit for bit (``replay_episode``),
and the logged requests can be sent to another server for comparison (``resend_episode``).
"""
from __future__ import annotations

import copy
import hashlib
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from clients import GraspClient, wire

__all__ = ["PlannerConfig", "EpisodeConfig", "run_episode", "save_log", "load_log", "replay_episode",
           "resend_episode", "rejudge_episode", "attempt_cells", "ReplayMismatch", "FORMAT", "OUTCOMES",
           "attempt_seed", "without_clouds", "pack_logs"]

FORMAT = "equigq-replay/1"
#: the keys of ``sim.trial.APPROACH_STOPS`` (not imported: this module loads without the simulator)
APPROACH_STOPS = ("contact", "force")
#: ``sim.scene.SETTLES``, for the same reason
SCENE_SETTLES = ("v1", "rest")
#: ``sim.trial.Outcome`` names, plus the harness's own: the planner returned no grasp.
OUTCOMES = ("success", "collision", "empty", "slipped", "no_grasp")
UP = (0.0, 0.0, 1.0)
#: The simulated table (sim.world: the plane z = 0), as [nx, ny, nz, d].
TABLE_PLANE = (0.0, 0.0, 1.0, 0.0)
#: Where the hand waits between attempts: far above the camera's view and the workspace.
PARK_Z = 5.0
#: Simulated seconds the remaining objects get to come to rest after an attempt (a failed grasp
#: may have knocked something over) before the next picture is taken.
SETTLE_S = 0.5


@dataclass(frozen=True)
class PlannerConfig:
    """What ``/plan`` is asked. ``cem``: CEM parameters (None = the server's, i.e. the paper's:
    10 x 128, 256 seeds); for ``rank`` the server ranks ``cem['seeds_per_crop']`` antipodal seeds."""

    method: str = "cem"
    cem: dict[str, Any] | None = None
    top_k: int = 1
    max_approach_deg: float = 45.0
    admissibility: dict[str, Any] | None = None  # None: the server's defaults (all scene tests on)
    sampler: str | None = None  # None: the server's default (image_antipodal)

    def __post_init__(self):
        if self.method not in ("cem", "rank"):
            raise ValueError(f"method: expected 'cem' or 'rank', got {self.method!r}")


@dataclass(frozen=True)
class EpisodeConfig:
    kind: str = "cluttered"  # "isolated" | "cluttered"
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    max_failures: int = 2  # consecutive failed attempts that end a cluttered episode (paper)
    max_attempts: int | None = None  # None: 1 isolated, 2 x objects + 2 cluttered
    store_clouds: bool = True
    #: The support plane sent with each observation: the simulated table z = 0, known to the cell
    #: as a calibrated cell knows its table. None: the server fits it or falls back (planners.scene).
    plane: tuple[float, float, float, float] | None = TABLE_PLANE
    #: Send the camera's position with each observation (a calibrated cell knows where its camera
    #: is): the planner then keeps the fingers out of what the camera could not see.
    viewpoint: bool = True
    #: What stops the hand's approach (``sim.trial.APPROACH_STOPS``): "contact", the protocol (any
    #: contact point Bullet reports), or "force" (a contact that pushes). Recorded in the log, so a
    #: replay executes the same way.
    approach_stop: str = "contact"
    #: How the suite's scenes were settled (``sim.scene.SETTLES``; the scenes themselves are in the
    #: log's spec, so this only records it): "v1", the protocol, or "rest".
    scene_settle: str = "v1"

    def __post_init__(self):
        if self.kind not in ("isolated", "cluttered"):
            raise ValueError(f"kind: expected 'isolated' or 'cluttered', got {self.kind!r}")
        if self.approach_stop not in APPROACH_STOPS:
            raise ValueError(f"approach_stop: expected one of {APPROACH_STOPS}, got {self.approach_stop!r}")
        if self.scene_settle not in SCENE_SETTLES:
            raise ValueError(f"scene_settle: expected one of {SCENE_SETTLES}, got {self.scene_settle!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "EpisodeConfig":
        d = dict(d)
        d["planner"] = PlannerConfig(**d["planner"])
        # logs written before the plane was sent had none
        d["plane"] = tuple(d["plane"]) if d.get("plane") is not None else None
        d.setdefault("viewpoint", False)  # logs written before the camera position was sent
        d.setdefault("approach_stop", "contact")  # logs written before the rule was a setting
        d.setdefault("scene_settle", "v1")
        return cls(**d)


class ReplayMismatch(AssertionError):
    """A replayed episode diverged from its log (cloud digest or outcome)."""


def attempt_seed(episode_seed: int, attempt: int) -> int:
    """CEM seed of one attempt: distinct per attempt, fixed by the episode seed."""
    h = hashlib.sha256(f"{episode_seed}:{attempt}".encode()).digest()
    return int.from_bytes(h[:4], "little") & 0x7FFFFFFF


def cloud_digest(points: np.ndarray, labels: np.ndarray) -> str:
    h = hashlib.sha256(np.ascontiguousarray(points, dtype="<f4").tobytes())
    h.update(np.ascontiguousarray(labels, dtype="<i4").tobytes())
    return h.hexdigest()


# -- the simulated cell -----------------------------------------------------------------------------
class _Cell:
    """The scene of one episode plus the hand; the only place that steps physics, so that running
    and replaying an episode perform the same simulator calls in the same order."""

    def __init__(self, spec, object_set=None, approach_stop: str = "contact"):
        from sim.gripper import Gripper
        from sim.scene import build_scene

        self.approach_stop = approach_stop
        self.scene = build_scene(spec, object_set=object_set)
        self.gripper = Gripper(self.scene.world)
        self.initial = len(self.scene.bodies)

    def close(self) -> None:
        self.scene.world.close()

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        data = self.scene.render()
        return data.points, data.labels

    def execute(self, T_world_grasp: np.ndarray) -> dict[str, Any]:
        from model.pose import Pose
        from sim.clutter import remove_lifted, remove_out_of_workspace
        from sim.trial import execute_grasp

        world = self.scene.world
        t0 = world.sim_time
        res = execute_grasp(self.scene, self.gripper, Pose.from_matrix(T_world_grasp), approach_stop=self.approach_stop)
        lifted = remove_lifted(self.scene, res)
        self.gripper.reset(Pose(np.eye(3), np.array([0.0, 0.0, PARK_Z])))
        world.step(int(round(SETTLE_S / world.time_step)))
        left = remove_out_of_workspace(self.scene)
        return {"outcome": res.outcome.name.lower(), "lifted": lifted, "left_workspace": left,
                "width": float(res.width), "rise": float(res.rise), "sim_s": float(world.sim_time - t0)}

    def remaining(self) -> list[int]:
        from sim.clutter import remaining

        return remaining(self.scene)


def _plan_request(cfg: PlannerConfig, seed: int) -> dict[str, Any]:
    req = {"method": cfg.method, "top_k": int(cfg.top_k), "max_approach_deg": float(cfg.max_approach_deg),
           "seed": int(seed)}
    if cfg.cem is not None:
        req["cem"] = dict(cfg.cem)
    if cfg.admissibility is not None:
        req["admissibility"] = dict(cfg.admissibility)
    if cfg.sampler is not None:
        req["sampler"] = cfg.sampler
    return req


def _grasp_dict(g) -> dict[str, Any]:
    return {"matrix": np.asarray(g.matrix, np.float32), "quality": g.quality, "collision": g.collision,
            "score": g.score, "crop": g.crop, "width": g.width}


def _ask(client: GraspClient, points, labels, plan_req: dict, plane=None, viewpoint=None
         ) -> tuple[dict, dict, float, float]:
    """encode + plan through the SDK; (encode record, plan record, encode s, plan s) wall time."""
    t0 = time.perf_counter()
    session = client.encode(points, labels=labels, up=UP, plane=plane, viewpoint=viewpoint)
    t1 = time.perf_counter()
    plan = client.plan(session, method=plan_req["method"], cem=plan_req.get("cem"), top_k=plan_req["top_k"],
                       max_approach_deg=plan_req["max_approach_deg"], seed=plan_req["seed"],
                       admissibility=plan_req.get("admissibility"), sampler=plan_req.get("sampler"))
    t2 = time.perf_counter()
    try:
        client.delete_session(session)  # one observation per session: free the server's cache now
    except Exception:
        pass
    enc = {"session_id": session.session_id, "crop_source": session.crop_source, "weights_id": session.weights_id,
           "crops": [{"index": c.index, "center": np.asarray(c.center, np.float32), "n_points": c.n_points}
                     for c in session.crops], "timings": dict(session.timings)}
    pl = {"method": plan.method, "evaluations": plan.evaluations, "candidates": plan.candidates,
          "reason": plan.reason, "timings": dict(plan.timings), "grasps": [_grasp_dict(g) for g in plan.grasps],
          "dropped": dict(plan.dropped), "seeds": dict(plan.seeds), "plane_source": plan.plane_source}
    return enc, pl, t1 - t0, t2 - t1


def _max_attempts(cfg: EpisodeConfig, n_objects: int) -> int:
    if cfg.max_attempts is not None:
        return cfg.max_attempts
    return 1 if cfg.kind == "isolated" else 2 * n_objects + 2


def run_episode(client: GraspClient, spec, cfg: EpisodeConfig, episode_id: str = "", cluster: str | None = None,
                object_set=None, on_attempt: Callable[[dict], None] | None = None) -> dict[str, Any]:
    """Run one episode of ``spec`` (a ``sim.scene.SceneSpec``) against the service behind
    ``client``; returns its log (a dict; ``save_log`` writes it). ``cluster``: the bootstrap
    cluster (isolated: the object id; cluttered: the scene), default the episode id."""
    info = client.info()
    cell = _Cell(spec, object_set, cfg.approach_stop)
    attempts: list[dict[str, Any]] = []
    end, failures = "max_attempts", 0
    try:
        for k in range(_max_attempts(cfg, cell.initial)):
            if not cell.remaining():
                end = "clear"
                break
            points, labels = cell.observe()
            if not np.any(labels >= 0):  # objects left but none visible: nothing a camera-driven cell can do
                end = "nothing_visible"
                break
            plan_req = _plan_request(cfg.planner, attempt_seed(spec.seed, k))
            viewpoint = [float(v) for v in spec.camera.eye] if cfg.viewpoint else None
            enc, pl, enc_s, plan_s = _ask(client, points, labels, plan_req, cfg.plane, viewpoint)
            att: dict[str, Any] = {
                "index": k, "cloud_sha256": cloud_digest(points, labels), "n_points": int(len(points)),
                "visible": sorted(int(v) for v in np.unique(labels[labels >= 0])),
                "encode": {"request": {"up": list(UP), "plane": None if cfg.plane is None else list(cfg.plane),
                                       "viewpoint": viewpoint,
                                       **({"points": points, "labels": labels}
                                                           if cfg.store_clouds else {})}, "response": enc},
                "plan": {"request": plan_req, "response": pl},
                "time": {"encode_s": enc_s, "plan_s": plan_s, "sim_s": 0.0},
            }
            if not pl["grasps"]:
                att.update(grasp=None, outcome="no_grasp", lifted=[], left_workspace=[], width=0.0, rise=0.0)
                attempts.append(att)
                end = "no_grasp"
                if on_attempt:
                    on_attempt(att)
                break
            grasp = np.asarray(pl["grasps"][0]["matrix"], np.float64)
            res = cell.execute(grasp)
            att["grasp"] = grasp.astype(np.float32)
            att["time"]["sim_s"] = res.pop("sim_s")
            att.update(res)
            attempts.append(att)
            if on_attempt:
                on_attempt(att)
            failures = 0 if att["outcome"] == "success" else failures + 1
            if cfg.kind == "isolated":
                end = "single_attempt"
                break
            if failures >= cfg.max_failures:
                end = "consecutive_failures"
                break
        else:
            if not cell.remaining():
                end = "clear"
    finally:
        cell.close()
    removed = sum(len(a["lifted"]) for a in attempts)
    episode_id = episode_id or f"{cfg.kind}-{spec.seed}"
    return {
        "format": FORMAT, "episode": episode_id, "cluster": cluster or episode_id,
        "kind": cfg.kind, "seed": int(spec.seed), "spec": spec.to_dict(), "config": cfg.to_dict(),
        "server": {"url": client.base_url, "name": info.name, "weights_id": info.weights_id,
                   "random_init": info.random_init, "version": info.version,
                   "precision": (info.precision or {}).get("precision"),  # scoring precision served
                   "crop_radius": float(info.crop_radius)},  # r_c of the crop spheres (replay view)
        "attempts": attempts, "end": end, "initial_objects": cell.initial, "removed": removed,
        "left_workspace": sum(len(a["left_workspace"]) for a in attempts),
        "successes": sum(a["outcome"] == "success" for a in attempts),
        "n_attempts": sum(a["outcome"] != "no_grasp" for a in attempts),
    }


# -- logs -------------------------------------------------------------------------------------------
def save_log(log: dict[str, Any], path: str | Path) -> Path:
    """msgpack with raw little-endian arrays (``clients.wire``): clouds are float32 already, so
    nothing is rounded; written to a temporary name first so a killed run leaves no torn log."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(wire.pack(log))
    tmp.replace(path)
    return path


def load_log(path: str | Path) -> dict[str, Any]:
    log = wire.unpack(Path(path).read_bytes())
    if log.get("format") != FORMAT:
        raise ValueError(f"{path}: not a replay log (format {log.get('format')!r}, expected {FORMAT!r})")
    return log


def without_clouds(log: dict[str, Any]) -> dict[str, Any]:
    """A copy of ``log`` without its stored clouds, as ``store_clouds=False`` would have written it:
    the scene spec and every digest stay, so ``attempt_cells`` re-renders and checks each cloud."""
    attempts = []
    for att in log["attempts"]:  # keys stay in their order: a log without clouds packs to the same bytes
        req = {k: v for k, v in att["encode"]["request"].items() if k not in ("points", "labels")}
        enc = {k: (req if k == "request" else v) for k, v in att["encode"].items()}
        attempts.append({k: (enc if k == "encode" else v) for k, v in att.items()})
    out = copy.deepcopy({k: (attempts if k == "attempts" else v) for k, v in log.items()})
    if "store_clouds" in out.get("config", {}):
        out["config"]["store_clouds"] = False
    return out


def pack_logs(src: str | Path, dst: str | Path) -> int:
    """Every log under ``src`` (its ``server-logs`` left out) written under ``dst`` at the same
    relative path, ``without_clouds``: an archive small enough to commit (RESULTS.md W). Returns
    the number of logs; a ``dst`` inside ``src`` or an ``src`` with no log is a ValueError."""
    src, dst = Path(src).resolve(), Path(dst).resolve()
    if dst == src or src in dst.parents:
        raise ValueError(f"dst: {dst} lies inside src {src}")
    files = [f for f in sorted(src.rglob("*.msgpack")) if "server-logs" not in f.relative_to(src).parts]
    if not files:
        raise ValueError(f"src: no replay log (*.msgpack) under {src}")
    for f in files:
        save_log(without_clouds(load_log(f)), dst / f.relative_to(src))
    return len(files)


def _spec(log: dict[str, Any]):
    from sim.scene import SceneSpec

    return SceneSpec.from_dict(log["spec"])


def _log_cell(log: dict[str, Any], object_set=None, approach_stop: str | None = None) -> _Cell:
    """The cell of a logged episode, executing as the log's run did unless ``approach_stop`` says otherwise."""
    stop = approach_stop or (log.get("config") or {}).get("approach_stop", "contact")
    return _Cell(_spec(log), object_set, stop)


def attempt_cells(log: dict[str, Any], object_set=None, declined: bool = False):
    """For every executed attempt of a log (``declined``: the ``no_grasp`` ones too):
    ``(k, attempt, cell, points, labels)`` with the cell's scene as that attempt saw it (a fresh
    scene, the logged grasps before it replayed; a restored ``World.save_state`` would settle
    differently) and its re-rendered cloud, checked against the logged digest
    (``ReplayMismatch``). The cell is closed when the caller moves on."""
    attempts = log["attempts"]
    for k, att in enumerate(attempts):
        if att["grasp"] is None and not declined:
            continue
        cell = _log_cell(log, object_set)
        try:
            for prev in attempts[:k]:
                cell.observe()
                if prev["grasp"] is not None:
                    cell.execute(np.asarray(prev["grasp"], np.float64))
            points, labels = cell.observe()
            if cloud_digest(points, labels) != att["cloud_sha256"]:
                raise ReplayMismatch(f"{log['episode']} attempt {att['index']}: re-rendered cloud differs from the log")
            yield k, att, cell, points, labels
        finally:
            cell.close()


def replay_episode(log: dict[str, Any], object_set=None, strict: bool = True,
                   approach_stop: str | None = None) -> list[dict[str, Any]]:
    """Rebuild the scene and execute the logged grasps, without any server. Returns one row per
    attempt (logged vs replayed outcome, cloud digest match); ``strict`` raises
    ``ReplayMismatch`` at the first difference. ``approach_stop``: execute with this rule instead
    of the log's (``sim.trial.APPROACH_STOPS``); then outcomes may differ by design."""
    cell = _log_cell(log, object_set, approach_stop)
    rows = []
    try:
        for att in log["attempts"]:
            points, labels = cell.observe()
            row = {"index": att["index"], "cloud_match": cloud_digest(points, labels) == att["cloud_sha256"],
                   "logged": att["outcome"], "replayed": "no_grasp"}
            if att["grasp"] is not None:
                res = cell.execute(np.asarray(att["grasp"], np.float64))
                row["replayed"] = res["outcome"]
                row["lifted_match"] = list(res["lifted"]) == list(att["lifted"])
            rows.append(row)
            if strict and not (row["cloud_match"] and row["logged"] == row["replayed"] and row.get("lifted_match", True)):
                raise ReplayMismatch(f"{log['episode']} attempt {att['index']}: {row}")
    finally:
        cell.close()
    return rows


def rejudge_episode(log: dict[str, Any], approach_stop: str, object_set=None) -> dict[str, Any]:
    """An isolated episode's logged grasp executed again with another ``approach_stop`` rule
    (``sim.trial.APPROACH_STOPS``): a copy of the log with the new outcome. The plan does not
    depend on how the cell executes, so the copy is what a run with that rule would have logged.
    Cluttered episodes are refused: their later observations depend on the earlier outcomes, so
    they must be run again (``equigq replay run --approach-stop``)."""
    import copy

    if log["kind"] != "isolated":
        raise ValueError(f"log: rejudge takes isolated episodes only, {log['episode']} is {log['kind']!r}")
    new = copy.deepcopy(log)
    new["config"]["approach_stop"] = approach_stop
    new["rejudged_from"] = (log.get("config") or {}).get("approach_stop", "contact")
    cell = _log_cell(log, object_set, approach_stop)
    try:
        for att in new["attempts"]:
            points, labels = cell.observe()
            if cloud_digest(points, labels) != att["cloud_sha256"]:
                raise ReplayMismatch(f"{log['episode']} attempt {att['index']}: re-rendered cloud differs from the log")
            if att["grasp"] is not None:
                res = cell.execute(np.asarray(att["grasp"], np.float64))
                res.pop("sim_s")
                att.update(res)
    finally:
        cell.close()
    new["successes"] = sum(a["outcome"] == "success" for a in new["attempts"])
    new["removed"] = sum(len(a["lifted"]) for a in new["attempts"])
    new["left_workspace"] = sum(len(a["left_workspace"]) for a in new["attempts"])
    return new


def _rot_angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    c = (np.trace(A[:3, :3].T @ B[:3, :3]) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def resend_episode(log: dict[str, Any], client: GraspClient, object_set=None) -> list[dict[str, Any]]:
    """Send every logged observation and plan request to the server behind ``client`` and compare
    its best grasp with the logged one. The logged grasps are still the ones executed, so every
    attempt sees the scene the original run saw (clouds not stored in the log are re-rendered and
    checked against the logged digest)."""
    cell = _log_cell(log, object_set)
    rows = []
    try:
        for att in log["attempts"]:
            points, labels = cell.observe()
            if cloud_digest(points, labels) != att["cloud_sha256"]:
                raise ReplayMismatch(f"{log['episode']} attempt {att['index']}: re-rendered cloud differs from the log")
            req = att["encode"]["request"]
            if "points" in req:
                points, labels = req["points"], req["labels"]
            enc, pl, enc_s, plan_s = _ask(client, points, labels, att["plan"]["request"], req.get("plane"),
                                          req.get("viewpoint"))
            old = att["plan"]["response"]["grasps"]
            new = pl["grasps"]
            row: dict[str, Any] = {"index": att["index"], "logged_grasps": len(old), "grasps": len(new),
                                   "encode_s": enc_s, "plan_s": plan_s}
            if old and new:
                A, B = np.asarray(old[0]["matrix"], np.float64), np.asarray(new[0]["matrix"], np.float64)
                row.update(dt_m=float(np.linalg.norm(A[:3, 3] - B[:3, 3])), dR_deg=_rot_angle_deg(A, B),
                           d_score=float(new[0]["score"]) - float(old[0]["score"]),
                           same=bool(np.allclose(A, B, atol=1e-5)))
            rows.append(row)
            if att["grasp"] is not None:
                cell.execute(np.asarray(att["grasp"], np.float64))
    finally:
        cell.close()
    return rows
