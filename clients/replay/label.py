"""Label the cell's own picks with the dataset's protocol, in the exact scene of each attempt.

When a pick fails in the cell there are two different stories: the grasp was a bad one and the
labels the network trained on say so (the network is wrong), or the labels would have called it
good (the cell and the data disagree, and more training cannot help). This tells them apart. For
every executed attempt of a log the scene is rebuilt and the logged grasps before it replayed
(the cloud digest checks that it is the same scene), then ``sim.trial.label_grasp`` labels the
attempt's grasp as the generator labels training grasps: ``n_trials`` trials with the paper's pose,
density and friction perturbations, the target being the object nearest the TCP.

A fresh scene per attempt, not one scene restored with ``World.save_state``: after a restore the
next settle differs slightly, and the following attempts would no longer see the logged cloud.
"""
from __future__ import annotations

import logging
import time
from typing import Any, Iterable

import numpy as np

_logger = logging.getLogger(__name__)

__all__ = ["label_attempts", "label_picks", "grasped_label", "label_summary", "label_markdown"]


def _nearest_body(scene, t: np.ndarray) -> tuple[int, float]:
    """(index, distance in m) of the body whose AABB is nearest the point t."""
    gaps = []
    for b in scene.bodies:
        lo, hi = b.aabb()
        gaps.append(float(np.linalg.norm(np.maximum(np.maximum(np.asarray(lo) - t, t - np.asarray(hi)), 0.0))))
    i = int(np.argmin(gaps))
    return i, gaps[i]


def label_attempts(log: dict[str, Any], *, protocol: str = "fast", n_trials: int = 25, seed: int = 0,
                   object_set=None, target: str = "nearest", nominal: bool = False) -> list[dict[str, Any]]:
    """One row per executed attempt: the cell's outcome, the network's q and c of the pick (from
    the logged plan response), and the dataset label of the same grasp in the same scene:
    ``label_q`` = successes / trials (0 for a colliding grasp), ``label_collision``.

    protocol: ``sim.trial.PROTOCOLS`` key (data v2 train was labelled with ``fast``); n_trials:
    the paper's 25; seed: the perturbations' generator seed (the same for every attempt).
    target: which object the label lifts: ``nearest`` (the body whose AABB is nearest the TCP) or
    ``between_pads`` (the label with the most cloud points in the open hand's closing region; an
    attempt with none there gets ``label_q`` 0 and ``target`` None: nothing to lift).
    nominal: also one unperturbed trial of the grasp placed directly (``nominal``: its outcome),
    which tells the label's perturbations from the cell's approach."""
    from clients.replay.episode import attempt_cells
    from model.pose import Pose
    from sim.trial import PROTOCOLS, label_grasp, run_trial

    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol: expected one of {sorted(PROTOCOLS)}, got {protocol!r}")
    if isinstance(n_trials, bool) or not isinstance(n_trials, (int, np.integer)) or n_trials < 1:
        raise ValueError(f"n_trials: expected an integer >= 1, got {n_trials!r}")
    if target not in ("nearest", "between_pads"):
        raise ValueError(f"target: expected nearest or between_pads, got {target!r}")
    rows = []
    for _, att, cell, points, labels in attempt_cells(log, object_set):
        T = Pose.from_matrix(np.asarray(att["grasp"], np.float64))
        if target == "nearest":
            index, gap = _nearest_body(cell.scene, T.t)
        else:
            index, gap = grasped_label(points, labels, np.asarray(att["grasp"], np.float64)), None
        picked = (att["plan"]["response"].get("grasps") or [{}])[0]
        row = {"episode": log["episode"], "kind": log["config"]["kind"], "attempt": int(att["index"]),
               "outcome": att["outcome"], "net_q": picked.get("quality"), "net_c": picked.get("collision"),
               "target": index, "target_gap_m": gap, "protocol": protocol}
        if index is None:
            rows.append({**row, "label_q": 0.0, "label_collision": False, "trials": 0, "successes": 0,
                         **({"nominal": "empty"} if nominal else {})})
            continue
        state = cell.scene.world.save_state()
        if nominal:
            row["nominal"] = run_trial(cell.scene, cell.gripper, T, index).outcome.name.lower()
            cell.scene.world.restore_state(state)
        lab = label_grasp(cell.scene, cell.gripper, T, index, np.random.default_rng(seed), state, n_trials,
                          protocol=PROTOCOLS[protocol])
        rows.append({**row, "label_q": 0.0 if lab.collision else lab.successes / max(lab.trials, 1),
                     "label_collision": bool(lab.collision), "trials": int(lab.trials), "successes": int(lab.successes)})
    return rows


def label_picks(logs, outcomes: set[str], n_trials: int = 25, progress: bool = True) -> list[dict]:
    """Executed attempts with an outcome in ``outcomes`` (``"all"``: every one), isolated or
    cluttered, labelled by ``label_attempts`` in the scene as the attempt saw it: the full protocol
    (as val and the labeller's own checks), the object between the pads, seed 0, plus one nominal
    trial. ``cluster``: the cell's bootstrap cluster (isolated: the object; cluttered: the scene).
    The picks of a selection suite and of ``bench.shared_failures picks`` are labelled by this.
    ``progress``: log episodes, attempts/s and ETA after each episode (off where the caller logs
    its own over many calls, as ``select.labelled_picks`` does)."""
    todo = [lg for lg in logs if lg["kind"] in ("isolated", "cluttered")
            and ("all" in outcomes or any(a["outcome"] in outcomes for a in lg["attempts"]))]
    n_att = sum(len(lg["attempts"]) for lg in todo)
    rows, done_att, t0 = [], 0, time.monotonic()
    for k, log in enumerate(todo, 1):
        for r in label_attempts(log, protocol="full", n_trials=n_trials, target="between_pads", nominal=True):
            if not ("all" in outcomes or r["outcome"] in outcomes):
                continue
            rows.append({"episode": r["episode"], "kind": log["kind"], "attempt": r["attempt"], "cell": r["outcome"],
                         "cluster": log["spec"]["objects"][0]["object_id"] if log["kind"] == "isolated" else log["episode"],
                         "object": None if r["target"] is None else log["spec"]["objects"][r["target"]]["object_id"],
                         "q": float(r["net_q"]), "teleported": r["nominal"], "label_collision": int(r["label_collision"]),
                         "label_successes": r["successes"], "label_trials": r["trials"] or n_trials,
                         "label_robustness": r["label_q"]})
        done_att += len(log["attempts"])
        if progress:
            rate = done_att / max(time.monotonic() - t0, 1e-9)
            _logger.info("labelled %d/%d episodes, %d/%d attempts, %.2f attempts/s, ETA %.0f s",
                         k, len(todo), done_att, n_att, rate, (n_att - done_att) / rate)
    return rows


def grasped_label(points: np.ndarray, labels: np.ndarray, T_world_grasp: np.ndarray, region=None) -> int | None:
    """The object a grasp closes on: the label with the most cloud points inside ``region``
    (``(lo, hi)`` in the grasp frame; default ``planners.hand.closing_region()``, what the open
    pads sweep) at ``T_world_grasp`` (4, 4); None when no object point (label >= 0) is there."""
    from planners.hand import closing_region

    T = np.asarray(T_world_grasp, np.float64)
    local = (np.asarray(points, np.float64) - T[:3, 3]) @ T[:3, :3]
    lo, hi = closing_region() if region is None else region
    inside = np.all((local >= lo) & (local <= hi), axis=1) & (np.asarray(labels) >= 0)
    if not inside.any():
        return None
    ks, n = np.unique(np.asarray(labels)[inside], return_counts=True)
    return int(ks[np.argmax(n)])


def label_summary(rows: Iterable[dict[str, Any]], threshold: float = 0.5) -> list[dict[str, Any]]:
    """Per cell outcome: attempts, mean label q, how many the labels call robust (q >= threshold),
    label collisions, and the network's mean q on them."""
    rows = list(rows)
    out = []
    for outcome in sorted({r["outcome"] for r in rows}):
        sel = [r for r in rows if r["outcome"] == outcome]
        q = np.array([r["label_q"] for r in sel])
        nq = np.array([r["net_q"] for r in sel if r["net_q"] is not None], dtype=np.float64)
        out.append({"outcome": outcome, "attempts": len(sel), "label_q_mean": float(q.mean()),
                    "label_robust": int((q >= threshold).sum()),
                    "label_collision": int(sum(r["label_collision"] for r in sel)),
                    "net_q_mean": float(nq.mean()) if len(nq) else None})
    return out


def label_markdown(summary: list[dict[str, Any]], threshold: float = 0.5) -> str:
    lines = [f"| cell outcome | attempts | dataset label q (mean) | label q >= {threshold:g} | label: collision | network q (mean) |",
             "|---|---:|---:|---:|---:|---:|"]
    for s in summary:
        nq = "–" if s["net_q_mean"] is None else f"{s['net_q_mean']:.2f}"
        lines.append(f"| {s['outcome']} | {s['attempts']} | {s['label_q_mean']:.2f} | {s['label_robust']} | "
                     f"{s['label_collision']} | {nq} |")
    return "\n".join(lines)
