"""How far a cheaper labelling protocol is from the paper's full one (25 trials), measured.

For every collision-free candidate of some held-out scenes, all 25 trials of the full protocol are
run one at a time and their outcomes kept. ``label_grasp(..., n_trials=1)`` called 25 times with
the same generator draws exactly the perturbations one 25-trial call draws (each trial restores the
world first), so the same outcome sequence yields both the full label and what a cheaper rule
would have reported: early stopping after k unanimous trials uses the first k outcomes; fewer
trials use a prefix.
"""
from __future__ import annotations

import json
import time
from collections.abc import Callable
from contextlib import contextmanager

import numpy as np

__all__ = ["trial_outcomes", "free_candidates", "measure_agreement", "summarise", "all_dynamic", "far_bodies", "compare_freeze",
           "measure_freeze_agreement"]


def trial_outcomes(scene, gripper, pose, target: int, rng: np.random.Generator, state: int, n: int = 25) -> np.ndarray:
    """(n,) bool outcomes of the full protocol's trials, in order."""
    from sim.trial import label_grasp

    return np.array([label_grasp(scene, gripper, pose, target, rng, state, n_trials=1).successes == 1
                     for _ in range(n)], dtype=bool)


def summarise(outcomes: np.ndarray, early_stop: int = 5, n_trials: int = 25) -> dict:
    """``outcomes`` (G, 25) bool -> agreement of (early_stop k over n_trials) with the full 25."""
    full = outcomes.mean(axis=1)
    head = outcomes[:, :max(early_stop, 1)]
    unanimous = (head.all(axis=1) | (~head).all(axis=1)) if early_stop else np.zeros(len(full), dtype=bool)
    cheap_full = outcomes[:, :n_trials].mean(axis=1)
    cheap = np.where(unanimous, head.mean(axis=1), cheap_full)
    trials = np.where(unanimous, early_stop, n_trials)
    return {"rule": f"{n_trials} trials, stop after {early_stop} unanimous" if early_stop else f"{n_trials} trials",
            "n_grasps": int(len(full)),
            "mean_abs_robustness_diff": round(float(np.abs(cheap - full).mean()), 4),
            "binary_agreement@0.5": round(float(((cheap >= 0.5) == (full >= 0.5)).mean()), 4),
            "stopped_early": round(float(unanimous.mean()), 4) if early_stop else 0.0,
            "mean_trials": round(float(trials.mean()), 2),
            "full_positive_rate@0.5": round(float((full >= 0.5).mean()), 4)}


def free_candidates(split: str, n_scenes: int, seed: int, grasps_per_object: int, n_objects: tuple[int, int]):
    """Yield ``(scene_index, scene, gripper, candidate, rng, state)`` for every collision-free
    sampled candidate of ``n_scenes`` fresh scenes from ``split``, scene by scene.

    ``rng`` is the scene's generator after sampling: the caller draws its trials from it, so a
    measurement is seeded by ``(seed, split, scene_index)`` alone. ``state`` is the settled scene
    (restored before each trial); it is freed when the next scene starts."""
    from sim.dataset import scene_seed
    from sim.grasps import sample_object_grasps
    from sim.gripper import Gripper
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.world import World

    ids = load_object_set().usable_ids(split)
    with World() as world:
        for si in range(n_scenes):
            s = scene_seed(seed, split, si)
            spec = generate_scene(s, ids, n_objects, world=world)
            scene = build_scene(spec, world)
            gripper = Gripper(world)
            rng = np.random.default_rng(s)
            cands = [c for i in range(len(spec.objects)) for c in sample_object_grasps(scene, gripper, i, grasps_per_object, rng)]
            state = world.save_state()
            for c in cands:
                gripper.reset(c.pose)
                if not gripper.in_collision():
                    yield si, scene, gripper, c, rng, state
            world.p.removeState(state)


def measure_agreement(split: str = "test", n_scenes: int = 4, seed: int = 12345, grasps_per_object: int = 20,
                      max_grasps: int = 200, n_objects: tuple[int, int] = (1, 12)) -> dict:
    """Full-protocol outcome sequences for up to ``max_grasps`` collision-free candidates of
    ``n_scenes`` fresh scenes from ``split`` (disjoint from the train/val objects by default)."""
    rows, si, t0 = [], 0, time.time()
    for si, scene, gripper, c, rng, state in free_candidates(split, n_scenes, seed, grasps_per_object, n_objects):
        rows.append(trial_outcomes(scene, gripper, c.pose, c.instance, rng, state))
        if len(rows) >= max_grasps:
            break
    else:
        si = n_scenes - 1  # every scene was visited
    out = np.stack(rows) if rows else np.zeros((0, 25), dtype=bool)
    return {"split": split, "scenes": si + 1, "seconds": round(time.time() - t0, 1), "outcomes": out,
            "rules": [summarise(out, k, n) for k, n in ((5, 25), (0, 10), (5, 10), (3, 25))]}


@contextmanager
def all_dynamic():
    """Within the block, ``label_grasp`` makes no body static (the reference for the far-object freeze).

    It sets ``sim.trial.FREEZE_DISTANCE`` to infinity rather than taking an argument so that the
    label code, and the hash every shard records (``sim.dataset.LABEL_CODE``), stays the code that
    labelled the shards."""
    import sim.trial as trial

    old = trial.FREEZE_DISTANCE
    trial.FREEZE_DISTANCE = float("inf")
    try:
        yield
    finally:
        trial.FREEZE_DISTANCE = old


def far_bodies(scene, pose, target: int) -> int:
    """How many bodies ``label_grasp`` makes static for a grasp at ``pose`` (AABB gap > FREEZE_DISTANCE).

    It restates ``label_grasp``'s rule instead of calling a shared helper because moving that rule
    into a function would change ``sim/trial.py``, and with it the label-code hash of every shard;
    share it at the next change that relabels anyway."""
    from sim.trial import FREEZE_DISTANCE

    n = 0
    for i, b in enumerate(scene.bodies):
        lo, hi = b.aabb()
        gap = np.maximum(np.maximum(lo - pose.t, pose.t - hi), 0.0)
        n += i != target and float(np.linalg.norm(gap)) > FREEZE_DISTANCE
    return n


def compare_freeze(frozen: np.ndarray, dynamic: np.ndarray, seconds: np.ndarray, n_far: np.ndarray) -> dict:
    """(G, T) bool outcomes of the same perturbation draws with and without the freeze -> agreement.

    ``seconds`` (G, 2) is the wall time of each grasp's T trials (frozen, dynamic); ``n_far`` (G,)
    the number of bodies frozen."""
    qf, qd = frozen.mean(axis=1), dynamic.mean(axis=1)
    affected = n_far > 0
    return {"n_grasps": int(len(qf)), "trials_per_grasp": int(frozen.shape[1]),
            "grasps_with_frozen_bodies": round(float(affected.mean()), 4),
            "trial_outcome_agreement": round(float((frozen == dynamic).mean()), 4),
            "mean_abs_robustness_diff": round(float(np.abs(qf - qd).mean()), 4),
            "mean_abs_robustness_diff_affected": round(float(np.abs(qf - qd)[affected].mean()), 4) if affected.any() else None,
            "binary_agreement@0.5": round(float(((qf >= 0.5) == (qd >= 0.5)).mean()), 4),
            "mean_robustness_frozen": round(float(qf.mean()), 4), "mean_robustness_dynamic": round(float(qd.mean()), 4),
            "time_ratio_frozen_over_dynamic": round(float(seconds[:, 0].sum() / seconds[:, 1].sum()), 4)}


def measure_freeze_agreement(split: str = "test", n_scenes: int = 6, seed: int = 23456, grasps_per_object: int = 10,
                             max_grasps: int = 400, n_trials: int = 10, n_objects: tuple[int, int] = (6, 12),
                             progress: Callable[[int, int], None] | None = None) -> dict:
    """Label each collision-free candidate of ``n_scenes`` cluttered scenes twice with the same
    ``n_trials`` perturbation draws: with the far-object freeze (the shipped labels) and with every
    body dynamic (:func:`all_dynamic`). ``progress(done, max_grasps)`` is called after each grasp."""
    import copy

    fro, dyn, secs, far, si, t0 = [], [], [], [], 0, time.time()
    for si, scene, gripper, c, rng, state in free_candidates(split, n_scenes, seed, grasps_per_object, n_objects):
        far.append(far_bodies(scene, c.pose, c.instance))
        twin = copy.deepcopy(rng)
        ta = time.perf_counter()
        fro.append(trial_outcomes(scene, gripper, c.pose, c.instance, rng, state, n=n_trials))
        tb = time.perf_counter()
        with all_dynamic():
            dyn.append(trial_outcomes(scene, gripper, c.pose, c.instance, twin, state, n=n_trials))
        secs.append((tb - ta, time.perf_counter() - tb))
        if progress is not None:
            progress(len(fro), max_grasps)
        if len(fro) >= max_grasps:
            break
    else:
        si = n_scenes - 1
    if not fro:
        raise ValueError("split: no collision-free candidates in the sampled scenes")
    fro, dyn = np.stack(fro), np.stack(dyn)
    res = compare_freeze(fro, dyn, np.asarray(secs), np.asarray(far))
    return {"split": split, "scenes": si + 1, "n_objects": list(n_objects), "seconds": round(time.time() - t0, 1),
            **res, "outcomes_frozen": fro, "outcomes_dynamic": dyn}


if __name__ == "__main__":  # python -m sim.agreement OUT.json [n_scenes] [max_grasps]
    import sys

    res = measure_agreement(n_scenes=int(sys.argv[2]) if len(sys.argv) > 2 else 4,
                            max_grasps=int(sys.argv[3]) if len(sys.argv) > 3 else 200)
    np.save(sys.argv[1].replace(".json", ".npy"), res.pop("outcomes"))
    with open(sys.argv[1], "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))
