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

import numpy as np

__all__ = ["trial_outcomes", "measure_agreement", "summarise"]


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


def measure_agreement(split: str = "test", n_scenes: int = 4, seed: int = 12345, grasps_per_object: int = 20,
                      max_grasps: int = 200, n_objects: tuple[int, int] = (1, 12)) -> dict:
    """Full-protocol outcome sequences for up to ``max_grasps`` collision-free candidates of
    ``n_scenes`` fresh scenes from ``split`` (disjoint from the train/val objects by default)."""
    from sim.dataset import scene_seed
    from sim.grasps import sample_object_grasps
    from sim.gripper import Gripper
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.world import World

    ids = load_object_set().usable_ids(split)
    rows, t0 = [], time.time()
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
                if gripper.in_collision():
                    continue
                rows.append(trial_outcomes(scene, gripper, c.pose, c.instance, rng, state))
                if len(rows) >= max_grasps:
                    break
            world.p.removeState(state)
            if len(rows) >= max_grasps:
                break
    out = np.stack(rows) if rows else np.zeros((0, 25), dtype=bool)
    return {"split": split, "scenes": si + 1, "seconds": round(time.time() - t0, 1), "outcomes": out,
            "rules": [summarise(out, k, n) for k, n in ((5, 25), (0, 10), (5, 10), (3, 25))]}


if __name__ == "__main__":  # python -m sim.agreement OUT.json [n_scenes] [max_grasps]
    import sys

    res = measure_agreement(n_scenes=int(sys.argv[2]) if len(sys.argv) > 2 else 4,
                            max_grasps=int(sys.argv[3]) if len(sys.argv) > 3 else 200)
    np.save(sys.argv[1].replace(".json", ".npy"), res.pop("outcomes"))
    with open(sys.argv[1], "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))
