"""The paper's two simulated settings as lists of seeded episodes, and running them.

* isolated: ``n_objects`` test objects (drawn once from the split with ``seed``), each dropped in
  ``poses_per_object`` random poses, one grasp per pose; bootstrap clusters are the objects.
* cluttered: ``n_scenes`` scenes of ``objects_per_scene`` (paper: 5) test objects; clusters are
  the scenes.

Episode ``i`` of a suite always has the same scene (its seed is ``seed * 1_000_003 + i`` for
cluttered, ``(seed, object, pose)``-derived for isolated), so two evaluators see the same scenes
and a suite can be extended or resumed: finished episodes (their log exists) are skipped.
"""
from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from clients import GraspClient
from clients.replay.episode import EpisodeConfig, load_log, run_episode, save_log

__all__ = ["EpisodeSpec", "isolated_episodes", "cluttered_episodes", "run_suite", "skipped_marker"]

log = logging.getLogger("equigq.replay")


@dataclass(frozen=True)
class EpisodeSpec:
    """What to build: ``make()`` returns the ``SceneSpec`` (dropping and settling happen there, in
    the harness process, once per episode)."""

    episode_id: str
    cluster: str
    kind: str
    seed: int
    object_ids: tuple[str, ...]
    n_objects: int
    object_set: str
    settle: str = "v1"  # sim.scene.SETTLES

    def make(self):
        from sim.scene import generate_scene

        return generate_scene(self.seed, list(self.object_ids), n_objects=self.n_objects, object_set=self.object_set,
                              settle=self.settle)


def _seed(*parts) -> int:
    return int.from_bytes(hashlib.sha256(":".join(map(str, parts)).encode()).digest()[:4], "little") & 0x7FFFFFFF


def _test_ids(object_set: str, split: str) -> list[str]:
    """Usable ids of ``split`` ("all": every split, e.g. a mesh folder kept only for evaluation)."""
    from sim.objects import load_object_set

    ids = load_object_set(object_set).usable_ids(None if split == "all" else split)
    if not ids:
        raise ValueError(f"object set {object_set!r} has no usable {split!r} objects")
    return ids


def isolated_episodes(n_objects: int, poses_per_object: int, seed: int = 0, object_set: str = "pybullet",
                      split: str = "test", settle: str = "v1") -> list[EpisodeSpec]:
    ids = _test_ids(object_set, split)
    rng = np.random.default_rng(seed)
    chosen = [ids[i] for i in rng.permutation(len(ids))[:n_objects]]
    # Pose-major order: a suite cut short still covers every object evenly.
    return [EpisodeSpec(f"isolated-{oid.replace('/', '_')}-{j:03d}", oid, "isolated", _seed(seed, oid, j), (oid,), 1,
                        object_set, settle)
            for j in range(poses_per_object) for oid in chosen]


def cluttered_episodes(n_scenes: int, objects_per_scene: int = 5, seed: int = 0, object_set: str = "pybullet",
                       split: str = "test", settle: str = "v1") -> list[EpisodeSpec]:
    ids = tuple(_test_ids(object_set, split))
    return [EpisodeSpec(f"cluttered-{i:04d}", f"scene-{i:04d}", "cluttered", seed * 1_000_003 + i, ids,
                        objects_per_scene, object_set, settle) for i in range(n_scenes)]


def skipped_marker(log_path: Path) -> Path:
    """``<episode>.skipped`` next to where the episode's log would be: the episode has nothing to
    evaluate (deterministic in its seed), so it counts as done."""
    return Path(log_path).with_suffix(".skipped")


def run_suite(client: GraspClient, episodes: list[EpisodeSpec], cfg_for: Callable[[str], EpisodeConfig],
              out_dir: str | Path, on_episode: Callable[[dict], None] | None = None,
              extra: dict | None = None) -> Iterator[dict]:
    """Run every episode not yet logged in ``out_dir`` (``<episode_id>.msgpack``); yields each log
    (loaded ones too), in order. ``extra`` is merged into each new log (e.g. the evaluator label)."""
    out_dir = Path(out_dir)
    for ep in episodes:
        path = out_dir / f"{ep.episode_id}.msgpack"
        if path.exists():
            yield load_log(path)
            continue
        if skipped_marker(path).exists():
            continue
        t0 = time.perf_counter()
        spec = ep.make()
        t1 = time.perf_counter()
        if not spec.objects:  # every object rolled off while settling: nothing to evaluate
            log.warning("%s: no object stayed in the workspace; skipped", ep.episode_id)
            # remembered, so that a resumed suite (and selection's "all logged?") need not settle it again
            out_dir.mkdir(parents=True, exist_ok=True)
            skipped_marker(path).write_text("no object stayed in the workspace\n")
            continue
        rec = run_episode(client, spec, cfg_for(ep.kind), episode_id=ep.episode_id, cluster=ep.cluster)
        rec["wall_s"] = {"scene": t1 - t0, "episode": time.perf_counter() - t1}
        rec.update(extra or {})
        save_log(rec, path)
        if on_episode:
            on_episode(rec)
        yield rec
