"""The synthetic grasp dataset: generation into self-describing shards, verification, statistics.

Layout of a dataset folder (one split per folder, e.g. ``data/train``)::

    manifest.json           config, code version, one entry per finished shard (sha256, counts)
    shard_00000.npz         scenes [0, S), shard_00001.npz scenes [S, 2S), ...

A shard holds, for its scenes, the ``SceneSpec`` JSON (object ids, scales, settled poses, camera:
enough to re-render the cloud) and per grasp:

    scene       (N,) int32    global scene index (its spec is ``specs[scene - first_scene]``)
    instance    (N,) int16    object index inside that scene's spec
    position    (N,3) float32 T_world_grasp translation (TCP), m, world frame
    quaternion  (N,4) float32 T_world_grasp rotation (x, y, z, w)
    successes   (N,) uint8    successful trials
    trials      (N,) uint8    trials run (0 for a colliding grasp)
    collision   (N,) uint8    1 when the open hand at the grasp intersects the scene
    sampler     (N,) uint8    ``sim.grasps.Sampler`` code (0-2 the paper's samplers, 3-8 data v2's
                              near-miss and CEM-shaped kinds, 9 a planner's own pick)

and, only in folders of the network's own picks (``sim.onpolicy``, ``equigq data onpolicy``), the
optional columns (``EXTRA_ARRAYS``; readers that do not know them ignore them):

    net_q       (N,) float32  the proposing network's robustness q of the grasp, in [0, 1]
    net_c       (N,) float32  its collision probability c, in [0, 1]

robustness = successes / trials (0 when trials == 0). Scene ``i`` of a split is generated from
seed ``scene_seed(base_seed, split, i)`` and shard ``k`` always holds the same scenes, so a run
that is killed and restarted regenerates only unfinished shards and never duplicates one: the
worker writes ``shard_k.npz`` atomically (temp file + rename) and the manifest is rewritten
atomically after every shard, so a kill loses at most the shards in flight.

The sampler mix (``GenerationConfig.mix``, ``sim.grasps.MIXES``) is part of a folder's identity:
its name is in the config of the manifest and of every shard's ``meta``, with its shares under
``mix``. A folder from before the mix was a setting has no ``mix`` in its config and reads as
``"paper"``, the only mix there was. The same holds for how its scenes settle
(``GenerationConfig.settle``, ``sim.scene.SETTLES``): folders from before it read as ``"v1"``.
"""
from __future__ import annotations

import functools
import hashlib
import io
import json
import logging
import os
import subprocess
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["GenerationConfig", "ShardCorrupt", "ConfigMismatch", "generate", "load_dataset", "verify", "stats",
           "format_stats", "scene_seed", "code_version", "generate_shard", "write_shard", "render_scene",
           "scene_grasps", "resume_folder", "run_shards", "EXTRA_ARRAYS", "files_sha256"]

log = logging.getLogger(__name__)
FORMAT = "equigq-grasps/1"
_ARRAYS = {"scene": np.int32, "instance": np.int16, "position": np.float32, "quaternion": np.float32,
           "successes": np.uint8, "trials": np.uint8, "collision": np.uint8, "sampler": np.uint8}
#: optional per-grasp columns: a shard has all of them or none
EXTRA_ARRAYS = {"net_q": np.float32, "net_c": np.float32}


class ShardCorrupt(ValueError):
    """A shard whose bytes or contents do not match the manifest / the format."""


@dataclass(frozen=True)
class GenerationConfig:
    split: str = "train"
    n_scenes: int = 100
    scenes_per_shard: int = 2  # ~1,000 grasps: small enough that a kill costs little
    seed: int = 0
    object_set: str = "pybullet"
    grasps_per_object: int = 100  # paper
    n_objects: tuple[int, int] = (1, 12)  # paper
    n_trials: int = 25  # paper
    early_stop: int = 0  # 0 = full protocol; k > 0: stop after k unanimous trials (measured, README)
    mix: str = "paper"  # sim.grasps.MIXES: "paper" 50/25/25, "v2" with near-miss and CEM-shaped grasps
    label: str = "full"  # sim.trial.PROTOCOLS: "full" (the paper's trials) or "fast" (measured, data/README.md)
    settle: str = "v1"  # sim.scene.SETTLES: "v1" (every folder before 2026-12-24) or "rest" (clients/replay/RESULTS.md U)

    def __post_init__(self):
        from sim.grasps import MIXES
        from sim.objects import SET_NAMES, SPLITS

        if self.split not in SPLITS:
            raise ValueError(f"split: expected one of {SPLITS}, got {self.split!r}")
        for name in ("n_scenes", "scenes_per_shard", "grasps_per_object", "n_trials", "early_stop", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name}: expected an integer, got {v!r}")
        for name in ("n_scenes", "scenes_per_shard", "grasps_per_object", "n_trials"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.seed < 0:
            raise ValueError(f"seed: expected >= 0, got {self.seed}")
        if not (0 <= self.early_stop <= self.n_trials):
            raise ValueError(f"early_stop: expected 0..n_trials, got {self.early_stop}")
        lo_hi = tuple(self.n_objects)
        if len(lo_hi) != 2 or not all(isinstance(v, (int, np.integer)) for v in lo_hi) or not 1 <= lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"n_objects: expected (lo, hi) integers with 1 <= lo <= hi, got {self.n_objects!r}")
        if self.mix not in MIXES:
            raise ValueError(f"mix: expected one of {sorted(MIXES)}, got {self.mix!r}")
        from sim.trial import PROTOCOLS

        if self.label not in PROTOCOLS:
            raise ValueError(f"label: expected one of {sorted(PROTOCOLS)}, got {self.label!r}")
        from sim.scene import SETTLES

        if self.settle not in SETTLES:
            raise ValueError(f"settle: expected one of {SETTLES}, got {self.settle!r}")
        if not isinstance(self.object_set, str) or not (self.object_set in SET_NAMES or Path(self.object_set).is_dir()):
            raise ValueError(f"object_set: expected one of {SET_NAMES} or a folder of meshes, got {self.object_set!r}")

    def identity(self) -> dict:
        """What must match for a resumed run to extend a folder (n_scenes may grow)."""
        d = asdict(self)
        d.pop("n_scenes")
        d["n_objects"] = list(d["n_objects"])
        return d


def _identity_of(config: dict) -> dict:
    """A stored config as ``GenerationConfig.identity`` writes it today: folders from before the mix,
    the label protocol or the settle were settings were generated with the paper's mix, the full
    protocol and the v1 settle (the only ones then)."""
    return {"mix": "paper", "label": "full", "settle": "v1", **config}


def scene_seed(base_seed: int, split: str, index: int) -> int:
    h = hashlib.sha256(f"{base_seed}/{split}/{index}".encode()).digest()
    return int.from_bytes(h[:8], "little") >> 1


#: the files whose code decides a candidate or its label (paths from the repository root); their
#: hash identifies the generator's code. The hand's numbers live in planners/hand.py, and the
#: CEM-shaped kind runs the planner's seed sampler, admissibility and CEM.
LABEL_CODE = ("sim/world.py", "sim/gripper.py", "sim/objects.py", "sim/scene.py", "sim/grasps.py", "sim/trial.py",
              "planners/hand.py", "planners/scene.py", "planners/seeds.py", "planners/image_seeds.py",
              "planners/admissibility.py", "planners/cem.py")


@functools.lru_cache(maxsize=1)
def code_version() -> dict:
    """Git commit (when available) + a hash of the ``LABEL_CODE`` sources, read once per process: a
    worker reports the code it imported, not files edited while it runs."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=5).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        commit = None
    import pybullet

    return {"git_commit": commit, "label_code_sha256": files_sha256(LABEL_CODE), "pybullet_api": pybullet.getAPIVersion()}


def files_sha256(files: tuple[str, ...]) -> str:
    """16 hex digits of a hash over the named sources (paths from the repository root), names included."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for name in files:
        h.update(name.encode())
        h.update((root / name).read_bytes())
    return h.hexdigest()[:16]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- one shard ---------------------------------------------------------------------------------
def generate_shard(cfg: GenerationConfig, shard: int, out: str, camera: dict | None = None) -> dict:
    """Generate scenes [shard*S, (shard+1)*S) ∩ [0, n_scenes) and write ``shard_{shard:05d}.npz``.
    ``camera``: the sensor (``CameraSpec.sensor_dict``) every scene is seen with (None: the default
    camera). Runs in a worker process; returns the manifest entry."""
    from sim.grasps import Sampler, mix_record, mix_shares, observe, sample_object_grasps
    from sim.gripper import Gripper
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.trial import PROTOCOLS, label_grasp
    from sim.world import World

    t0, cpu0 = time.time(), time.process_time()
    protocol = PROTOCOLS[cfg.label]
    sensor = _sensor(camera)
    oset = load_object_set(cfg.object_set)
    ids = oset.usable_ids(cfg.split)
    first = shard * cfg.scenes_per_shard
    scenes = range(first, min(first + cfg.scenes_per_shard, cfg.n_scenes))
    cols: dict[str, list] = {k: [] for k in _ARRAYS}
    specs = []
    # The CEM-shaped kind asks what the planner sees: the stored spec's first frame, which is
    # also what training renders (labels still do not depend on the camera).
    needs_view = Sampler.CEM_GAUSSIAN in mix_shares(cfg.mix)
    world = World()
    try:
        for si in scenes:
            seed = scene_seed(cfg.seed, cfg.split, si)
            spec = generate_scene(seed, ids, cfg.n_objects, cfg.object_set, world=world, sensor=sensor,
                                  settle=cfg.settle)
            specs.append(spec.to_json())
            scene = build_scene(spec, world, oset)
            cloud = scene.render() if needs_view else None
            observed = observe(cloud) if needs_view else None
            gripper = Gripper(world)
            rng = np.random.default_rng(seed)
            cands = []
            for inst in range(len(spec.objects)):
                cands += sample_object_grasps(scene, gripper, inst, cfg.grasps_per_object, rng, mix=cfg.mix,
                                              observed=observed, cloud=cloud)
            state = world.save_state()
            for c in cands:
                lab = label_grasp(scene, gripper, c.pose, c.instance, rng, state, cfg.n_trials, cfg.early_stop,
                                  protocol=protocol)
                cols["scene"].append(si)
                cols["instance"].append(c.instance)
                cols["position"].append(c.pose.t)
                cols["quaternion"].append(c.pose.quaternion)
                cols["successes"].append(lab.successes)
                cols["trials"].append(lab.trials)
                cols["collision"].append(lab.collision)
                cols["sampler"].append(int(c.sampler))
            world.p.removeState(state)
    finally:
        world.close()
    arrays = {k: np.asarray(v, dtype=dt).reshape((-1, 3) if k == "position" else (-1, 4) if k == "quaternion"
                                                 else (-1,)) for k, (v, dt) in
              ((k, (cols[k], _ARRAYS[k])) for k in _ARRAYS)}
    meta = {"format": FORMAT, "shard": shard, "first_scene": first, "n_scenes": len(scenes),
            "config": cfg.identity(), "mix": mix_record(cfg.mix), "code": code_version(), "camera": sensor.sensor_dict(),
            "protocol": {**asdict(protocol), "checkpoints": [list(c) for c in protocol.checkpoints]},
            "seconds": time.time() - t0, "cpu_seconds": time.process_time() - cpu0}
    return write_shard(out, shard, specs, arrays, meta)


def _sensor(camera: dict | None):
    """A sensor dict (``CameraSpec.sensor_dict``) -> a ``CameraSpec`` with that sensor."""
    from sim.world import CameraSpec

    return CameraSpec() if camera is None else CameraSpec.from_dict({**CameraSpec().to_dict(), **camera})


def _folder_camera(out: Path, man: dict) -> dict | None:
    """The sensor a folder's scenes were rendered with: the manifest's record, else (folders from
    before it was recorded) the first stored spec's; None for a new or unreadable folder."""
    if man.get("camera") is not None:
        return man["camera"]
    for e in man["shards"].values():
        try:
            with np.load(out / e["file"], allow_pickle=False) as z:
                cam = json.loads(str(z["specs"][0]))["camera"]
            return _sensor_of(cam)
        except Exception:  # a damaged or empty shard: let the generator's own checks report it
            continue
    return None


def _sensor_of(camera_dict: dict) -> dict:
    from sim.world import CameraSpec

    return CameraSpec.from_dict(camera_dict).sensor_dict()


def write_shard(out: str | os.PathLike, shard: int, specs: list[str], arrays: dict, meta: dict,
                extra: dict | None = None) -> dict:
    """Write ``shard_{shard:05d}.npz`` atomically (temp file + rename); returns its manifest entry.
    ``extra``: every ``EXTRA_ARRAYS`` column, or None."""
    arrays = {k: np.asarray(arrays[k], dtype=dt) for k, dt in _ARRAYS.items()}
    cols = {}
    if extra is not None:
        if set(extra) != set(EXTRA_ARRAYS):
            raise ValueError(f"extra: expected the columns {sorted(EXTRA_ARRAYS)}, got {sorted(extra)}")
        cols = {k: np.asarray(extra[k], dtype=dt) for k, dt in EXTRA_ARRAYS.items()}
    buf = io.BytesIO()
    np.savez_compressed(buf, specs=np.array(specs, dtype=str), meta=np.array(json.dumps(meta)), **arrays, **cols)
    path = Path(out) / f"shard_{shard:05d}.npz"
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(buf.getvalue())
    os.replace(tmp, path)
    return _entry(path, arrays, meta)


def _entry(path: Path, arrays: dict, meta: dict) -> dict:
    return {"file": path.name, "sha256": _sha256(path), "n_grasps": int(len(arrays["scene"])),
            "n_scenes": int(meta["n_scenes"]), "first_scene": int(meta["first_scene"]),
            "seconds": round(float(meta["seconds"]), 2), "cpu_seconds": round(float(meta["cpu_seconds"]), 2),
            "trials_run": int(np.asarray(arrays["trials"]).astype(np.int64).sum())}


# -- reading / checking ---------------------------------------------------------------------------
def _read_shard(path: Path, entry: dict | None = None) -> dict:
    """Load and check one shard; raises ``ShardCorrupt`` naming the shard and what is wrong."""
    if entry is not None and _sha256(path) != entry["sha256"]:
        raise ShardCorrupt(f"{path.name}: sha256 does not match the manifest (file changed or truncated)")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except Exception as e:  # zipfile.BadZipFile, zlib.error, ValueError, EOFError ...
        raise ShardCorrupt(f"{path.name}: unreadable ({type(e).__name__}: {e})") from e
    missing = [k for k in [*_ARRAYS, "specs", "meta"] if k not in d]
    if missing:
        raise ShardCorrupt(f"{path.name}: missing arrays {missing}")
    meta = json.loads(str(d["meta"]))
    n = len(d["scene"])
    for k, dt in _ARRAYS.items():
        if d[k].dtype != dt or len(d[k]) != n:
            raise ShardCorrupt(f"{path.name}: array {k!r} has dtype {d[k].dtype} / length {len(d[k])}, "
                               f"expected {np.dtype(dt)} / {n}")
    first, ns = meta["first_scene"], meta["n_scenes"]
    if len(d["specs"]) != ns or (n and (d["scene"].min() < first or d["scene"].max() >= first + ns)):
        raise ShardCorrupt(f"{path.name}: scene indices outside [{first}, {first + ns})")
    if np.any(d["successes"] > d["trials"]) or np.any(d["collision"] > 1) or np.any(d["sampler"] > _MAX_SAMPLER):
        raise ShardCorrupt(f"{path.name}: label values out of range")
    if np.any((d["collision"] == 1) & (d["trials"] > 0)):
        raise ShardCorrupt(f"{path.name}: colliding grasps must have 0 trials")
    present = [k for k in EXTRA_ARRAYS if k in d]
    if present and len(present) != len(EXTRA_ARRAYS):
        raise ShardCorrupt(f"{path.name}: has {present} but not all of {sorted(EXTRA_ARRAYS)}")
    for k in present:
        v = d[k]
        if v.dtype != EXTRA_ARRAYS[k] or len(v) != n:
            raise ShardCorrupt(f"{path.name}: array {k!r} has dtype {v.dtype} / length {len(v)}, "
                               f"expected {np.dtype(EXTRA_ARRAYS[k])} / {n}")
        if n and not (np.all(np.isfinite(v)) and v.min() >= 0 and v.max() <= 1):
            raise ShardCorrupt(f"{path.name}: {k} outside [0, 1]")
    q = d["quaternion"].astype(np.float64)
    if n and (not np.all(np.isfinite(d["position"])) or np.abs(np.linalg.norm(q, axis=1) - 1).max() > 1e-3):
        raise ShardCorrupt(f"{path.name}: non-finite positions or non-unit quaternions")
    if entry is not None and n != entry["n_grasps"]:
        raise ShardCorrupt(f"{path.name}: {n} grasps, manifest says {entry['n_grasps']}")
    d["meta"] = meta
    return d


_MAX_SAMPLER = 9  # max(sim.grasps.Sampler), without importing pybullet to read a shard (a test checks)


def _read_manifest(out: Path) -> dict | None:
    p = out / "manifest.json"
    return json.loads(p.read_text()) if p.exists() else None


def open_derived(src: str | os.PathLike, dst: str | os.PathLike, workers: int) -> tuple[Path, Path, dict]:
    """The argument checks of a command that writes a shard-by-shard copy of ``src`` into ``dst``
    (``sim.relabel``, ``sim.resettle``); returns (src, dst, src's manifest)."""
    src, dst = Path(src), Path(dst)
    man = _read_manifest(src)
    if man is None:
        raise ValueError(f"src: {src} has no manifest.json")
    if dst.resolve() == src.resolve():
        raise ValueError("dst: must differ from src (the source is kept as it is)")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    return src, dst, man


def _write_manifest(out: Path, man: dict) -> None:
    tot = {"n_shards": len(man["shards"]), "n_scenes": sum(e["n_scenes"] for e in man["shards"].values()),
           "n_grasps": sum(e["n_grasps"] for e in man["shards"].values()),
           "cpu_seconds": round(sum(e["cpu_seconds"] for e in man["shards"].values()), 1)}
    tot["grasps_per_cpu_second"] = round(tot["n_grasps"] / tot["cpu_seconds"], 3) if tot["cpu_seconds"] else None
    man["totals"] = tot
    man["shards"] = dict(sorted(man["shards"].items()))
    tmp = out / f"manifest.json.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(man, indent=1))
    os.replace(tmp, out / "manifest.json")


def verify(out: str | os.PathLike) -> list[str]:
    """Check every shard against the manifest; returns the list of problems (empty when sound)."""
    out = Path(out)
    man = _read_manifest(out)
    if man is None:
        return [f"{out}: no manifest.json"]
    problems = []
    for name, e in man["shards"].items():
        p = out / e["file"]
        if not p.exists():
            problems.append(f"{name}: file {e['file']} missing")
            continue
        try:
            _read_shard(p, e)
        except ShardCorrupt as err:
            problems.append(str(err))
    return problems


def load_dataset(out: str | os.PathLike, check: bool = True) -> dict:
    """All shards of a folder concatenated: the ``_ARRAYS`` columns plus ``specs`` (dict scene index ->
    SceneSpec JSON) and ``robustness`` (N,) float32, and the ``EXTRA_ARRAYS`` columns when every
    shard has them. Raises ``ShardCorrupt`` on any bad shard."""
    out = Path(out)
    man = _read_manifest(out)
    if man is None:
        raise ValueError(f"out: {out} has no manifest.json")
    cols: dict[str, list] = {k: [] for k in _ARRAYS}
    extra: dict[str, list] = {k: [] for k in EXTRA_ARRAYS}
    specs: dict[int, str] = {}
    for e in man["shards"].values():
        d = _read_shard(out / e["file"], e if check else None)
        for k in _ARRAYS:
            cols[k].append(d[k])
        for k in EXTRA_ARRAYS:
            if k in d:
                extra[k].append(d[k])
        for j, s in enumerate(d["specs"]):
            specs[d["meta"]["first_scene"] + j] = str(s)
    data = {k: (np.concatenate(v) if v else np.zeros((0,) + ((3,) if k == "position" else (4,) if k == "quaternion"
                                                          else ()), dtype=_ARRAYS[k])) for k, v in cols.items()}
    n_shards = len(cols["scene"])
    for k, v in extra.items():
        if n_shards and len(v) == n_shards:
            data[k] = np.concatenate(v)
    data["specs"] = specs
    tr = data["trials"].astype(np.float32)
    data["robustness"] = np.where(tr > 0, data["successes"] / np.maximum(tr, 1), 0.0).astype(np.float32)
    data["manifest"] = man
    return data


def render_scene(spec, world=None, sensor=None):
    """Re-render the cloud of a stored scene: ``spec`` is a ``SceneSpec`` or its JSON (as in
    ``load_dataset(...)["specs"][i]``). Returns ``sim.world.CameraData`` whose ``labels`` are the
    ``instance`` values of the grasps (-1: the table). Pass a ``World`` to reuse one physics
    client; ``sensor`` (a ``CameraSpec``) to see the scene with another camera from the stored pose."""
    from sim.scene import SceneSpec, build_scene

    if isinstance(spec, str):
        spec = SceneSpec.from_json(spec)
    if sensor is not None:
        spec = spec.with_sensor(sensor)
    return build_scene(spec, world).render()


def scene_grasps(data: dict, scene: int) -> dict:
    """The grasp columns of ``load_dataset`` restricted to one scene index."""
    m = data["scene"] == scene
    return {k: data[k][m] for k in (*_ARRAYS, "robustness")}


# -- generation ---------------------------------------------------------------------------------------
class ConfigMismatch(ValueError):
    """A folder made with another config than the one asked to extend it; ``fields`` names the
    settings that differ (so that a CLI can name its options)."""

    def __init__(self, message: str, fields: list[str]) -> None:
        super().__init__(message)
        self.fields = fields


def resume_folder(out: str | os.PathLike, identity: dict, n_scenes: int, scenes_per_shard: int, header: dict,
                  normalize=_identity_of, code: dict | None = None) -> tuple[dict, dict, list[int]]:
    """The resumable part of every shard-writing command: create or reopen ``out``, refuse a changed
    config (``ConfigMismatch``), keep the folder's camera, adopt shards written but not yet in the
    manifest, and list the shards still to make. ``identity``: the config as stored (everything that
    must match except ``n_scenes``); ``header``: manifest fields written on every run (mix, planner,
    ...); ``normalize``: reads a stored config as ``identity`` would be written today; ``code``: the
    code version a new manifest records (default ``code_version()``).
    Returns (manifest, camera sensor dict, shard indices to make)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for stale in out.glob("*.tmp"):  # a killed worker's half-written shard
        stale.unlink()
    man = _read_manifest(out) or {"format": FORMAT, "config": identity, "code": code or code_version(), "shards": {}}
    stored = normalize(man["config"])
    if stored != identity:
        diff = sorted(k for k in set(identity) | set(stored) if stored.get(k) != identity.get(k))
        raise ConfigMismatch(f"cfg: {out} was generated with {man['config']}, not {identity} (differs in "
                             f"{', '.join(diff)}); use another folder", diff)
    man["config"] = identity
    man.update(header)
    man["n_scenes_requested"] = max(n_scenes, man.get("n_scenes_requested", 0))
    # A folder is seen by one camera: a resumed folder keeps the one its scenes were rendered
    # with, even when the code's default has changed since (re-render with SceneSpec.with_sensor).
    camera = _folder_camera(out, man) or _sensor(None).sensor_dict()
    if camera != _sensor(None).sensor_dict():
        log.warning("%s: resuming with the folder's camera %s, not the default %s", out, camera,
                    _sensor(None).sensor_dict())
    man["camera"] = camera
    n_shards = -(-n_scenes // scenes_per_shard)
    todo = []
    for k in range(n_shards):
        name = f"shard_{k:05d}"
        p = out / f"{name}.npz"
        want = min(scenes_per_shard, n_scenes - k * scenes_per_shard)
        if name in man["shards"] and man["shards"][name]["n_scenes"] == want and p.exists():
            continue
        if name not in man["shards"] and p.exists():
            # Written but the run died before the manifest update: adopt it when it is sound.
            try:
                d = _read_shard(p)
                if normalize(d["meta"]["config"]) == identity and d["meta"]["n_scenes"] == want:
                    man["shards"][name] = _entry(p, d, d["meta"])
                    continue
            except ShardCorrupt as e:
                log.warning("regenerating %s: %s", p.name, e)
        todo.append(k)
    _write_manifest(out, man)
    return man, camera, todo


def run_shards(out: str | os.PathLike, man: dict, todo: list[int], n_scenes: int, task, *, workers: int = 1,
               inline: bool = False, progress: bool = True, postfix=None, desc: str | None = None) -> dict:
    """Make the shards ``todo`` of ``resume_folder``: ``task(k)`` -> ``(function, args)``, the
    function returning the shard's manifest entry (``write_shard``); the manifest is rewritten after
    every shard. A process pool of ``workers`` (spawned, as torch and pybullet want), or this process
    when ``inline``. ``postfix(man, new_grasps, seconds)`` -> dict shown on the progress bar next to
    tqdm's own rate and ETA."""
    from tqdm import tqdm

    out = Path(out)
    done_scenes = sum(e["n_scenes"] for e in man["shards"].values())
    bar = tqdm(total=n_scenes, initial=done_scenes, unit="scene", disable=not progress, smoothing=0.05, desc=desc)
    t0, new = time.time(), [0]

    def finished(e: dict) -> None:
        man["shards"][e["file"][:-4]] = e
        _write_manifest(out, man)
        new[0] += e["n_grasps"]
        bar.update(e["n_scenes"])
        if postfix is not None:
            bar.set_postfix(**postfix(man, new[0], max(time.time() - t0, 1e-9)))

    try:
        if todo and inline:
            for k in todo:
                fn, args = task(k)
                finished(fn(*args))
        elif todo:
            import multiprocessing as mp
            from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

            from sim.lifetime import die_with_parent

            # the workers end with this process, however it ends (sim/lifetime.py)
            with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                     initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
                def submit(k: int):
                    fn, args = task(k)
                    return pool.submit(fn, *args)

                pending = {submit(k) for k in todo[:workers * 2]}
                queue = todo[workers * 2:]
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        finished(f.result())
                        if queue:
                            pending.add(submit(queue.pop(0)))
    finally:
        bar.close()
    return man


def generate(cfg: GenerationConfig, out: str | os.PathLike, workers: int | None = None, progress: bool = True) -> dict:
    """Generate (or resume) ``cfg.n_scenes`` scenes into ``out`` with a process pool; returns the manifest."""
    from sim.grasps import mix_record

    man, camera, todo = resume_folder(out, cfg.identity(), cfg.n_scenes, cfg.scenes_per_shard,
                                      {"mix": mix_record(cfg.mix)})
    workers = workers or os.cpu_count() or 1

    def postfix(man, new_grasps, seconds):
        return {"grasps": man["totals"]["n_grasps"], "gps": f"{new_grasps / seconds:.1f}"}

    return run_shards(out, man, todo, cfg.n_scenes, lambda k: (generate_shard, (cfg, k, str(out), camera)),
                      workers=workers, progress=progress, postfix=postfix)


# -- statistics ---------------------------------------------------------------------------------------
def stats(out: str | os.PathLike) -> dict:
    """Folder statistics; ``per_sampler`` has every ``Sampler`` code (n, share of the folder's
    grasps, collision and positive rate; rates None where a sampler has no grasp)."""
    from sim.grasps import Sampler, mix_record

    d = load_dataset(out)
    n = len(d["scene"])
    r, col = d["robustness"], d["collision"].astype(bool)
    objs = [o["object_id"] for s in d["specs"].values() for o in json.loads(s)["objects"]]
    man = d["manifest"]
    hist, edges = np.histogram(r, bins=10, range=(0.0, 1.0))
    per = {}
    for s in Sampler:
        m = d["sampler"] == s
        per[s.name.lower()] = {"code": int(s), "n": int(m.sum()), "share": float(m.mean()) if n else None,
                               "collision_rate": float(col[m].mean()) if m.any() else None,
                               "positive_rate": float((r[m] >= 0.5).mean()) if m.any() else None}
    mix = _identity_of(man["config"])["mix"]
    # Which object set each grasp's object comes from: the part of its id before the first "/"
    # ("household/...", "random_urdfs/..."); ids without one (or a grasp whose spec does not list
    # its instance) belong to the folder's own set.
    spec_objs = {si: [o["object_id"] for o in json.loads(js)["objects"]] for si, js in d["specs"].items()}

    def object_of(si, i) -> str:
        ids = spec_objs.get(int(si), [])
        return ids[int(i)] if 0 <= int(i) < len(ids) else man["config"]["object_set"]

    grasp_objs = [object_of(si, i) for si, i in zip(d["scene"], d["instance"])]
    group = np.array([o.split("/", 1)[0] if "/" in o else man["config"]["object_set"] for o in grasp_objs],
                     dtype=object)
    per_set = {}
    for g in sorted(set(group.tolist())):
        m = group == g
        free = m & ~col
        per_set[g] = {"n": int(m.sum()), "n_unique_objects": len({grasp_objs[j] for j in np.flatnonzero(m)}),
                      "positive_rate": float((r[m] >= 0.5).mean()), "collision_rate": float(col[m].mean()),
                      "positive_rate_collision_free": float((r[free] >= 0.5).mean()) if free.any() else None}
    net = None
    if "net_q" in d and n:
        # A folder of the network's own picks: how often its confidence is contradicted by the
        # labels (a false positive: q >= 0.5 where the physics gives robustness < 0.5).
        confident = d["net_q"] >= 0.5
        fp = confident & (r < 0.5)
        net = {"n": n, "mean_net_q": float(d["net_q"].mean()), "mean_net_c": float(d["net_c"].mean()),
               "mean_label_robustness": float(r.mean()), "n_net_q_ge_0.5": int(confident.sum()),
               "false_positive_rate": float(fp.mean()),
               "false_positive_rate_of_confident": float(fp.sum() / confident.sum()) if confident.any() else None,
               "label_collision_rate_of_confident": float(col[confident].mean()) if confident.any() else None}
        # An on-policy shard stores each object's picks best first: the first row of an object is
        # the pick the planner would execute on it.
        _, first = np.unique(np.c_[d["scene"], d["instance"]], axis=0, return_index=True)
        fc, fr = confident[first], r[first]
        net["best_per_object"] = {"n": int(len(first)), "positive_rate": float((fr >= 0.5).mean()),
                                  "false_positive_rate_of_confident": float((fr[fc] < 0.5).mean()) if fc.any() else None}
    return {
        "folder": str(out), "split": man["config"]["split"], "n_scenes": len(d["specs"]),
        "n_object_instances": len(objs), "n_unique_objects": len(set(objs)), "n_grasps": n,
        "positive_rate@0.5": float((r >= 0.5).mean()) if n else None,
        "collision_rate": float(col.mean()) if n else None,
        "mean_robustness_collision_free": float(r[~col].mean()) if (~col).any() else None,
        "mean_trials_per_collision_free_grasp": float(d["trials"][~col].mean()) if (~col).any() else None,
        "robustness_histogram": {"edges": edges.round(2).tolist(), "counts": hist.tolist()},
        "mix": man.get("mix") or mix_record(mix), "per_sampler": per, "per_object_set": per_set,
        "grasps_per_cpu_second": man["totals"]["grasps_per_cpu_second"],
        "collision_free_grasps_per_cpu_second": round(float((~col).sum()) / man["totals"]["cpu_seconds"], 3)
        if man["totals"]["cpu_seconds"] else None,
        "cpu_seconds": man["totals"]["cpu_seconds"], "label": _identity_of(man["config"])["label"],
        "config": man["config"], "code": man["code"], "camera": _folder_camera(Path(out), man),
        "label_agreement": man.get("label_agreement") or _agreement_near(Path(out)),
        "network_vs_label": net,
    }


def _agreement_near(out: Path) -> dict | None:
    """A dataset root may keep one ``label_agreement.json`` for all its split folders."""
    for p in (out / "label_agreement.json", out.parent / "label_agreement.json"):
        if p.exists():
            return json.loads(p.read_text())
    return None


def format_stats(s: dict) -> str:
    def pct(x):
        return "n/a" if x is None else f"{100 * x:.1f} %"

    lines = [f"dataset {s['folder']} (split {s['split']})",
             f"  scenes {s['n_scenes']}, object instances {s['n_object_instances']}, unique objects {s['n_unique_objects']}",
             f"  grasps {s['n_grasps']}", f"  positive rate @0.5  {pct(s['positive_rate@0.5'])}",
             f"  collision rate      {pct(s['collision_rate'])}",
             f"  mean robustness of collision-free grasps {s['mean_robustness_collision_free'] or 0:.3f}, "
             f"mean trials run {s['mean_trials_per_collision_free_grasp'] or 0:.1f}",
             f"  per sampler (mix {s['mix']['name']}: share of the folder / the mix's share):"]
    want = s["mix"]["shares"]
    for k, v in s["per_sampler"].items():
        if not v["n"] and k not in want:
            continue  # a code this folder's mix never draws
        target = f"{100 * want[k]:.0f} %" if k in want else "-"
        lines.append(f"    {v.get('code', ''):>1} {k:<15} n={v['n']:<7} share {pct(v.get('share'))} / {target:<5} "
                     f"collision {pct(v['collision_rate'])}, positive {pct(v['positive_rate'])}")
    for k, v in (s.get("per_object_set") or {}).items():
        lines.append(f"  object set {k:<13} n={v['n']:<7} objects {v['n_unique_objects']:<4} positive "
                     f"{pct(v['positive_rate'])}, collision {pct(v['collision_rate'])}, positive when "
                     f"collision-free {pct(v['positive_rate_collision_free'])}")
    net = s.get("network_vs_label")
    if net:
        lines.append(f"  network vs label ({net['n']} picks): mean q {net['mean_net_q']:.3f}, mean c "
                     f"{net['mean_net_c']:.3f}, mean label robustness {net['mean_label_robustness']:.3f}; "
                     f"q >= 0.5 on {net['n_net_q_ge_0.5']}, false positives (q >= 0.5, label < 0.5) "
                     f"{pct(net['false_positive_rate'])} of all, {pct(net['false_positive_rate_of_confident'])} "
                     f"of q >= 0.5 (label collision {pct(net['label_collision_rate_of_confident'])})")
        best = net.get("best_per_object")
        if best:
            lines.append(f"    best pick per object ({best['n']}): positive {pct(best['positive_rate'])}, false "
                         f"positives {pct(best['false_positive_rate_of_confident'])} of q >= 0.5")
    lines.append("  robustness histogram (all grasps):")
    e, c = s["robustness_histogram"]["edges"], s["robustness_histogram"]["counts"]
    top = max(c) if c and max(c) else 1
    for i, n in enumerate(c):
        lines.append(f"    [{e[i]:.1f}, {e[i + 1]:.1f}{']' if i == len(c) - 1 else ')'} {n:>7}  {'#' * int(40 * n / top)}")
    lines.append(f"  throughput: {s['grasps_per_cpu_second']} grasps per CPU-second, "
                 f"{s.get('collision_free_grasps_per_cpu_second')} collision-free ({s['cpu_seconds']} CPU-s; "
                 f"label protocol {s.get('label', 'full')})")
    cam = s.get("camera")
    if cam:
        box = cam.get("workspace")
        lines.append(f"  camera: {cam['width']}x{cam['height']}, {cam['fov_deg']} deg vertical FOV, workspace "
                     f"{'none' if box is None else box}, noise {cam.get('noise') or 'off'}")
    agr = s.get("label_agreement")
    if agr:
        lines.append(f"  label agreement with the full 25-trial protocol ({agr['rules'][0]['n_grasps']} held-out "
                     f"collision-free grasps, split {agr['split']}):")
        for r in agr["rules"]:
            lines.append(f"    {r['rule']:<36} binary@0.5 {100 * r['binary_agreement@0.5']:.1f} %, "
                         f"mean |dq| {r['mean_abs_robustness_diff']:.3f}, mean trials {r['mean_trials']}")
    return "\n".join(lines)
