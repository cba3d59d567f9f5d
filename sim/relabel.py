"""Relabel a dataset's collisions the way the replay cell executes a grasp.

The generator's collision label places the open hand at the grasp (``sim.trial.label_grasp``); the
cell drives it in a straight line from the pre-grasp pose and stops on Bullet's first contact point
(``sim.trial.execute_grasp``). A grasp whose finger grazes a side on the way in is labelled free and
fails in the cell: 7.6 % of the household val candidates the label calls free, 4.4 % of the pybullet
ones (``sim.agreement.measure_approach_agreement``, clients/replay/RESULTS.md R). ``relabel_approach``
writes a copy of a dataset in which every such grasp is a collision (robustness 0, no trials, as the
generator writes a collision), shard by shard, resumably; every other row is copied unchanged.
"""
from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

__all__ = ["approach_stopped", "relabel_shard", "relabel_approach"]


def approach_stopped(scene, gripper, poses, state: int) -> np.ndarray:
    """(M,) bool per ``Pose``: the cell's approach (``sim.trial.approach_blocked``) does not reach it.
    The world is restored to ``state`` before each."""
    from sim.trial import approach_blocked

    out = np.zeros(len(poses), dtype=bool)
    for i, T in enumerate(poses):
        scene.world.restore_state(state)
        out[i] = approach_blocked(gripper, T)
    return out


def relabel_shard(src: Path, dst_dir: Path, entry: dict) -> tuple[dict, dict]:
    """One shard of ``src``'s folder rewritten into ``dst_dir``; returns (its manifest entry, counts)."""
    from model.pose import Pose, quat_to_matrix
    from sim.dataset import _read_shard, write_shard
    from sim.gripper import Gripper
    from sim.scene import SceneSpec, build_scene
    from sim.world import World

    t0, c0 = time.time(), time.process_time()
    d = _read_shard(src, entry)
    meta = dict(d["meta"])
    cols = {k: d[k].copy() for k in ("scene", "instance", "position", "quaternion", "successes", "trials",
                                     "collision", "sampler")}
    free = np.flatnonzero(cols["collision"] == 0)
    stopped = np.zeros(len(cols["scene"]), dtype=bool)
    with World() as world:
        for j, spec_json in enumerate(d["specs"]):
            si = meta["first_scene"] + j
            rows = free[cols["scene"][free] == si]
            if not len(rows):
                continue
            scene = build_scene(SceneSpec.from_json(str(spec_json)), world)
            gripper = Gripper(world)
            state = world.save_state()
            R = quat_to_matrix(cols["quaternion"][rows].astype(np.float64))
            poses = [Pose(R[k], cols["position"][i].astype(np.float64)) for k, i in enumerate(rows)]
            stopped[rows] = approach_stopped(scene, gripper, poses, state)
            world.p.removeState(state)
    cols["collision"][stopped] = 1
    cols["successes"][stopped] = 0
    cols["trials"][stopped] = 0
    meta["relabel"] = {"rule": "approach", "stopped": int(stopped.sum()), "free_before": int(len(free)),
                       "seconds": round(time.time() - t0, 2), "cpu_seconds": round(time.process_time() - c0, 2)}
    extra = {k: d[k] for k in ("net_q", "net_c") if k in d} or None
    shard = int(src.stem.split("_")[1])
    new = write_shard(dst_dir, shard, [str(s) for s in d["specs"]], cols, meta, extra)
    by = {}
    for code in np.unique(cols["sampler"][free]):
        m = cols["sampler"][free] == code
        by[int(code)] = [int(m.sum()), int(stopped[free][m].sum())]
    return new, {"free": int(len(free)), "stopped": int(stopped.sum()), "by_sampler": by}


def _job(args):
    src, dst, entry = args
    return src.name, *relabel_shard(src, dst, entry)


def relabel_approach(src: str | os.PathLike, dst: str | os.PathLike, workers: int = 1,
                     progress: Callable[[int, int], None] | None = None) -> dict:
    """``dst`` = ``src`` with approach collisions labelled (module docstring). Rerun to resume: shards
    already in ``dst``'s manifest are kept. Returns the counts over every shard done so far."""
    from concurrent.futures import ProcessPoolExecutor

    from sim.dataset import _read_manifest, _write_manifest, open_derived

    src, dst, man = open_derived(src, dst, workers)
    dst.mkdir(parents=True, exist_ok=True)
    out = _read_manifest(dst)
    if out is None:
        out = {k: v for k, v in man.items() if k not in ("shards", "totals")}
        out["shards"], out["relabel"] = {}, {"rule": "approach", "from": str(src), "counts": {}}
    elif out.get("relabel", {}).get("from") != str(src):
        raise ValueError(f"dst: {dst} holds a relabel of {out.get('relabel', {}).get('from')!r}, not of {str(src)!r}")
    todo = [(src / e["file"], dst, e) for k, e in man["shards"].items() if k not in out["shards"]]
    done = 0
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for name, entry, counts in pool.map(_job, todo):
            out["shards"][Path(name).stem] = entry
            out["relabel"]["counts"][Path(name).stem] = counts
            _write_manifest(dst, out)  # after every shard: a kill loses at most the shards in flight
            done += 1
            if progress is not None:
                progress(done, len(todo))
    if (src / "README.md").exists() and not (dst / "README.md").exists():
        shutil.copy(src / "README.md", dst / "README.md")
    c = out["relabel"]["counts"].values()
    free, stopped = sum(v["free"] for v in c), sum(v["stopped"] for v in c)
    return {"shards": len(out["shards"]), "of": len(man["shards"]), "free_before": free, "stopped": stopped,
            "share": round(stopped / max(free, 1), 4)}
