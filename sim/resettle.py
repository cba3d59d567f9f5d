"""Re-settle a dataset's scenes that are not at rest.

The generator's ``v1`` settle stops when every body is below 20 mm/s or after 1.5 s and stores the
poses; Bullet has no rolling friction, so cans and bottles on their side start rolling again as
soon as a scene is rebuilt. Their labels' trials then ran on objects in motion while the clouds show
them where they were stored (clients/replay/RESULTS.md U: 10 of 60 sampled data v2 train scenes move
> 1 mm in the cell's 0.25 s approach, holding 16 % of their grasps). ``resettle`` writes a copy of a
folder in which every scene passes ``sim.scene``'s rest check (no object moves more than
``REST_TOL`` in ``REST_CHECK_S`` from its stored pose): a shard with a scene that fails it is
generated again with ``settle="rest"`` (the same draws settled further, hence new candidates and
labels); every other shard is copied byte for byte. Resumable shard by shard, like the generator.
"""
from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

__all__ = ["shard_drift", "resettle"]


def shard_drift(path: Path, entry: dict | None = None) -> list[float]:
    """Per scene of a shard, the largest distance (m) one of its objects moves in ``REST_CHECK_S``
    of physics from its stored pose, nothing touching it (``sim.scene.scene_drift``)."""
    from sim.dataset import _read_shard

    return _drifts(_read_shard(path, entry)["specs"])


def _drifts(specs) -> list[float]:
    from sim.scene import REST_CHECK_S, SceneSpec, scene_drift

    return [float(scene_drift(SceneSpec.from_json(str(sj)), REST_CHECK_S).max(initial=0.0)) for sj in specs]


def _job(src: Path, dst: Path, entry: dict, n_scenes: int, camera: dict | None) -> tuple[str, dict, dict]:
    """One shard: copied when every scene is at rest, else generated again with ``settle="rest"``."""
    from sim.dataset import GenerationConfig, _identity_of, _read_shard, generate_shard
    from sim.scene import REST_TOL

    d = _read_shard(src, entry)
    before = _drifts(d["specs"])
    if max(before, default=0.0) <= REST_TOL:
        shutil.copyfile(src, dst / src.name)
        return src.stem, entry, {"drift_m": before, "regenerated": False}
    ident = _identity_of(d["meta"]["config"])
    cfg = GenerationConfig(**{**ident, "n_objects": tuple(ident["n_objects"]), "n_scenes": n_scenes,
                              "settle": "rest"})
    new = generate_shard(cfg, int(src.stem.split("_")[1]), str(dst), camera)
    return src.stem, new, {"drift_m": before, "regenerated": True, "drift_after_m": shard_drift(dst / src.name, new)}


def resettle(src: str | os.PathLike, dst: str | os.PathLike, workers: int = 1,
             progress: Callable[[int, int, int], None] | None = None) -> dict:
    """``dst`` = ``src`` with every scene at rest (module docstring). Rerun to resume: shards already
    in ``dst``'s manifest are kept. ``progress(done, todo, regenerated)`` after every shard.
    Returns the counts over every shard done so far."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    from sim.dataset import _folder_camera, _identity_of, _read_manifest, _write_manifest, open_derived
    from sim.lifetime import die_with_parent
    from sim.scene import REST_CHECK_S, REST_TOL

    src, dst, man = open_derived(src, dst, workers)
    if _identity_of(man["config"])["settle"] != "v1":
        raise ValueError(f"src: {src} is settled {_identity_of(man['config'])['settle']!r} already")
    dst.mkdir(parents=True, exist_ok=True)
    for stale in dst.glob("*.tmp"):
        stale.unlink()
    out = _read_manifest(dst)
    if out is None:
        out = {k: v for k, v in man.items() if k not in ("shards", "totals")}
        out["config"] = {**_identity_of(man["config"]), "settle": "rest"}
        out["shards"], out["resettle"] = {}, {
            "from": str(src), "rest_tol_m": REST_TOL, "rest_check_s": REST_CHECK_S,
            "rule": "a shard with a scene moving > rest_tol_m in rest_check_s is generated again with "
                    "settle 'rest' (same draws); the others are copied", "counts": {}}
    elif out.get("resettle", {}).get("from") != str(src):
        raise ValueError(f"dst: {dst} holds a re-settle of {out.get('resettle', {}).get('from')!r}, not of {str(src)!r}")
    camera = _folder_camera(src, man)
    n_scenes = max((e["first_scene"] + e["n_scenes"] for e in man["shards"].values()), default=0)
    todo = [(src / e["file"], dst, e, n_scenes, camera) for k, e in sorted(man["shards"].items())
            if k not in out["shards"]]
    counts = out["resettle"]["counts"]
    done = 0

    def finished(name: str, entry: dict, c: dict) -> None:
        nonlocal done
        out["shards"][name], counts[name] = entry, c
        _write_manifest(dst, out)  # after every shard: a kill loses at most the shards in flight
        done += 1
        if progress is not None:
            progress(done, len(todo), sum(v["regenerated"] for v in counts.values()))

    if workers == 1:
        for args in todo:
            finished(*_job(*args))
    elif todo:
        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
            pending = {pool.submit(_job, *a) for a in todo[:workers * 2]}
            queue = todo[workers * 2:]
            while pending:
                ready, pending = wait(pending, return_when=FIRST_COMPLETED)
                for f in ready:
                    finished(*f.result())
                    if queue:
                        pending.add(pool.submit(_job, *queue.pop(0)))
    if (src / "README.md").exists() and not (dst / "README.md").exists():
        shutil.copy(src / "README.md", dst / "README.md")
    regen = [v for v in counts.values() if v["regenerated"]]
    return {"shards": len(out["shards"]), "of": len(man["shards"]), "regenerated": len(regen),
            "grasps_before": sum(man["shards"][k]["n_grasps"] for k, v in counts.items() if v["regenerated"]),
            "grasps_after": sum(out["shards"][k]["n_grasps"] for k, v in counts.items() if v["regenerated"]),
            "still_moving_after": sum(max(v["drift_after_m"], default=0.0) > REST_TOL for v in regen)}
