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
from dataclasses import replace

import numpy as np

from sim.trial import PROTOCOLS

__all__ = ["trial_outcomes", "free_candidates", "measure_agreement", "summarise", "far_bodies", "compare_freeze",
           "ALL_DYNAMIC", "PHYSICS_SHORTCUTS", "apply_stops", "compare_shortcuts", "measure_shortcuts",
           "measure_freeze_agreement", "measure_approach_agreement"]


def trial_outcomes(scene, gripper, pose, target: int, rng: np.random.Generator, state: int, n: int = 25,
                   protocol=None) -> np.ndarray:
    """(n,) bool outcomes of the trials of ``protocol`` (default: the full one), in order."""
    from sim.trial import PROTOCOLS, label_grasp

    protocol = protocol or PROTOCOLS["full"]
    return np.array([label_grasp(scene, gripper, pose, target, rng, state, n_trials=1, protocol=protocol).successes == 1
                     for _ in range(n)], dtype=bool)


def summarise(outcomes: np.ndarray, early_stop: int = 5, n_trials: int = 25) -> dict:
    """``outcomes`` (G, 25) bool -> agreement of (early_stop k over n_trials) with the full 25."""
    full = outcomes.mean(axis=1)
    cheap, trials = apply_stops(outcomes[:, :n_trials], early_stop)
    unanimous = trials < n_trials
    return {"rule": f"{n_trials} trials, stop after {early_stop} unanimous" if early_stop else f"{n_trials} trials",
            "n_grasps": int(len(full)),
            "mean_abs_robustness_diff": round(float(np.abs(cheap - full).mean()), 4),
            "binary_agreement@0.5": round(float(((cheap >= 0.5) == (full >= 0.5)).mean()), 4),
            "stopped_early": round(float(unanimous.mean()), 4) if early_stop else 0.0,
            "mean_trials": round(float(trials.mean()), 2),
            "full_positive_rate@0.5": round(float((full >= 0.5).mean()), 4)}


def free_candidates(split: str, n_scenes: int, seed: int, grasps_per_object: int, n_objects: tuple[int, int],
                    object_set: str = "pybullet", mix: str = "paper"):
    """Yield ``(scene_index, scene, gripper, candidate, rng, state)`` for every collision-free
    sampled candidate of ``n_scenes`` fresh scenes from ``split``, scene by scene, drawn as the
    generator draws them (``object_set``, sampler ``mix``; ``candidate.sampler`` says the kind).

    ``rng`` is the scene's generator after sampling: the caller draws its trials from it, so a
    measurement is seeded by ``(seed, split, scene_index)`` alone. ``state`` is the settled scene
    (restored before each trial); it is freed when the next scene starts."""
    from sim.dataset import scene_seed
    from sim.grasps import Sampler, mix_shares, observe, sample_object_grasps
    from sim.gripper import Gripper
    from sim.objects import load_object_set
    from sim.scene import build_scene, generate_scene
    from sim.world import World

    oset = load_object_set(object_set)
    ids = oset.usable_ids(split)
    needs_view = Sampler.CEM_GAUSSIAN in mix_shares(mix)
    with World() as world:
        for si in range(n_scenes):
            s = scene_seed(seed, split, si)
            spec = generate_scene(s, ids, n_objects, object_set, world=world)
            scene = build_scene(spec, world, oset)
            cloud = scene.render() if needs_view else None
            observed = observe(cloud) if needs_view else None
            gripper = Gripper(world)
            rng = np.random.default_rng(s)
            cands = [c for i in range(len(spec.objects))
                     for c in sample_object_grasps(scene, gripper, i, grasps_per_object, rng, mix=mix, observed=observed,
                                                   cloud=cloud)]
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


#: the full protocol with every body dynamic: the reference for the far-object freeze.
ALL_DYNAMIC = replace(PROTOCOLS["full"], name="all dynamic", freeze_distance=float("inf"))

#: physics shortcuts measured against the full protocol on its own perturbation draws (no stopping
#: rule: that one is applied to the outcome sequences afterwards). The fast protocol keeps the
#: freeze; the faster lift was measured and rejected (binary agreement 98.2 % < 99 %, data/README.md)
#: and stays here so that the measurement shows why.
PHYSICS_SHORTCUTS = {
    "full": PROTOCOLS["full"],
    "freeze beyond 5 cm": replace(PROTOCOLS["full"], name="freeze beyond 5 cm",
                                  freeze_distance=PROTOCOLS["fast"].freeze_distance),
    "lift 0.75 m/s": replace(PROTOCOLS["full"], name="lift 0.75 m/s", lift_speed=0.75),
    "freeze beyond 5 cm + lift 0.75 m/s": replace(PROTOCOLS["full"], name="freeze beyond 5 cm + lift 0.75 m/s",
                                                  freeze_distance=PROTOCOLS["fast"].freeze_distance, lift_speed=0.75),
}


def fast_physics_key(protocols: dict = PHYSICS_SHORTCUTS) -> str:
    """The ``PHYSICS_SHORTCUTS`` entry whose trials are the fast protocol's."""
    fast = PROTOCOLS["fast"]
    for k, p in protocols.items():
        if (p.lift_speed, p.freeze_distance) == (fast.lift_speed, fast.freeze_distance):
            return k
    raise ValueError("protocols: none runs the fast protocol's physics")


def far_bodies(scene, pose, target: int) -> int:
    """How many bodies the full protocol makes static for a grasp at ``pose``."""
    from sim.trial import PROTOCOLS, frozen_bodies

    return len(frozen_bodies(scene, pose, target, PROTOCOLS["full"].freeze_distance))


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
    ``n_trials`` perturbation draws: with the far-object freeze (the full protocol) and with every
    body dynamic (``ALL_DYNAMIC``). ``progress(done, max_grasps)`` is called after each grasp."""
    import copy

    fro, dyn, secs, far, si, t0 = [], [], [], [], 0, time.time()
    for si, scene, gripper, c, rng, state in free_candidates(split, n_scenes, seed, grasps_per_object, n_objects):
        far.append(far_bodies(scene, c.pose, c.instance))
        twin = copy.deepcopy(rng)
        ta = time.perf_counter()
        fro.append(trial_outcomes(scene, gripper, c.pose, c.instance, rng, state, n=n_trials))
        tb = time.perf_counter()
        dyn.append(trial_outcomes(scene, gripper, c.pose, c.instance, twin, state, n=n_trials, protocol=ALL_DYNAMIC))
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


def apply_stops(outcomes: np.ndarray, early_stop: int, checkpoints=()) -> tuple[np.ndarray, np.ndarray]:
    """(G, T) bool outcome sequences -> (robustness, trials run) under ``label_grasp``'s stopping:
    after ``early_stop`` unanimous trials, then at each ``(n, lo, hi)`` when successes <= lo or >= hi."""
    g, t = outcomes.shape
    stops = {n: (lo, hi) for n, lo, hi in checkpoints if n <= t}
    if early_stop:
        stops[early_stop] = (0, early_stop)
    cum = np.cumsum(outcomes, axis=1)
    trials = np.full(g, t)
    open_ = np.ones(g, dtype=bool)
    for n in sorted(stops):
        if n >= t:
            continue
        lo, hi = stops[n]
        hit = open_ & ((cum[:, n - 1] <= lo) | (cum[:, n - 1] >= hi))
        trials[hit] = n
        open_ &= ~hit
    q = cum[np.arange(g), trials - 1] / trials
    return q, trials


def compare_shortcuts(outcomes: dict[str, np.ndarray], cpu: dict[str, float], samplers: np.ndarray,
                      early_stop: int = 5) -> dict:
    """``outcomes[name]`` (G, 25) bool for every ``PHYSICS_SHORTCUTS`` name on the same draws,
    ``cpu[name]`` CPU-seconds its trials took, ``samplers`` (G,) kind codes -> the agreement table.

    The reference is the full protocol's 25 trials. Rows: each physics shortcut alone (25 trials),
    the stopping rules on full physics (today's ``early_stop`` and the fast protocol's checkpoints
    after it), and everything combined (the fast protocol). ``trial_cost`` is CPU per grasp relative
    to 25 full trials; ``today`` divides by the full protocol with ``early_stop``."""
    from sim.grasps import Sampler

    full = outcomes["full"]
    q_ref = full.mean(axis=1)
    per_trial = {k: cpu[k] / outcomes[k].size for k in outcomes}

    def row(name, q, trials, physics, extra=None):
        r = {"rule": name, "binary_agreement@0.5": round(float(((q >= 0.5) == (q_ref >= 0.5)).mean()), 4),
             "mean_abs_robustness_diff": round(float(np.abs(q - q_ref).mean()), 4),
             "mean_robustness": round(float(q.mean()), 4), "mean_trials": round(float(trials.mean()), 2),
             "trial_cost": round(float(per_trial[physics] * trials.mean() / (per_trial["full"] * full.shape[1])), 4)}
        return {**r, **(extra or {})}

    n = full.shape[1]
    fast = PROTOCOLS["fast"]
    fk = fast_physics_key({k: PHYSICS_SHORTCUTS[k] for k in outcomes})
    stops = f"stop after {early_stop} unanimous + checkpoints {[list(c) for c in fast.checkpoints]}"
    rows = [row("full protocol (25 trials)", q_ref, np.full(len(q_ref), n), "full")]
    for k in outcomes:
        if k != "full":
            rows.append(row(f"{k} (25 trials)", outcomes[k].mean(axis=1), np.full(len(q_ref), n), k,
                            {"trial_outcome_agreement": round(float((outcomes[k] == full).mean()), 4)}))
    today_q, today_t = apply_stops(full, early_stop)
    rows.append(row(f"stop after {early_stop} unanimous (today)", today_q, today_t, "full"))
    today_cost = rows[-1]["trial_cost"]
    sq, st = apply_stops(full, early_stop, fast.checkpoints)
    rows.append(row(stops, sq, st, "full"))
    for k in outcomes:
        if k not in ("full", fk):
            kq, kt = apply_stops(outcomes[k], early_stop, fast.checkpoints)
            rows.append(row(f"{k} + {stops} (rejected)", kq, kt, k))
    cq, ct = apply_stops(outcomes[fk], early_stop, fast.checkpoints)
    rows.append(row(f"fast protocol: {fk} + {stops}", cq, ct, fk))
    for r in rows:
        r["trial_cost_vs_today"] = round(r["trial_cost"] / today_cost, 4)
    kinds = []
    for code in np.unique(samplers):
        m = samplers == code
        qa, ta = apply_stops(full[m], early_stop)
        kinds.append({"sampler": Sampler(int(code)).name.lower(), "n": int(m.sum()),
                      "full_positive_rate@0.5": round(float((q_ref[m] >= 0.5).mean()), 4),
                      "today_binary_agreement": round(float(((qa >= 0.5) == (q_ref[m] >= 0.5)).mean()), 4),
                      "today_mean_abs_diff": round(float(np.abs(qa - q_ref[m]).mean()), 4),
                      "fast_binary_agreement": round(float(((cq[m] >= 0.5) == (q_ref[m] >= 0.5)).mean()), 4),
                      "fast_mean_abs_diff": round(float(np.abs(cq[m] - q_ref[m]).mean()), 4),
                      "fast_mean_trials": round(float(ct[m].mean()), 2), "today_mean_trials": round(float(ta.mean()), 2)})
    return {"n_grasps": int(len(q_ref)), "fast_protocol": {**fast.__dict__, "checkpoints": [list(c) for c in fast.checkpoints]},
            "rows": rows, "by_sampler": kinds,
            "cpu_seconds": {k: round(v, 1) for k, v in cpu.items()}}


def measure_shortcuts(split: str = "test", n_scenes: int = 12, seed: int = 34567, object_set: str = "mixed",
                      mix: str = "v2", grasps_per_object: int = 20, max_grasps: int = 240, every: int = 1,
                      n_objects: tuple[int, int] = (1, 12), early_stop: int = 5,
                      progress: Callable[[int, int], None] | None = None) -> dict:
    """Every physics shortcut on the same 25 perturbation draws as the full protocol, for every
    ``every``-th collision-free candidate of fresh ``split`` scenes (objects that never enter
    training or validation), up to ``max_grasps``; then :func:`compare_shortcuts`."""
    import copy

    outs = {k: [] for k in PHYSICS_SHORTCUTS}
    cpu = dict.fromkeys(PHYSICS_SHORTCUTS, 0.0)
    samplers, si, t0, seen = [], 0, time.time(), 0
    for si, scene, gripper, c, rng, state in free_candidates(split, n_scenes, seed, grasps_per_object, n_objects,
                                                              object_set, mix):
        seen += 1
        if (seen - 1) % every:
            continue
        # The full protocol draws from the scene's generator itself, so the next grasp's draws
        # follow this one's as in a generator run; the shortcuts replay the same draws from copies.
        twins = {k: (rng if k == "full" else copy.deepcopy(rng)) for k in PHYSICS_SHORTCUTS}
        for k, proto in PHYSICS_SHORTCUTS.items():
            ta = time.process_time()
            outs[k].append(trial_outcomes(scene, gripper, c.pose, c.instance, twins[k], state, protocol=proto))
            cpu[k] += time.process_time() - ta
        samplers.append(int(c.sampler))
        if progress is not None:
            progress(len(samplers), max_grasps)
        if len(samplers) >= max_grasps:
            break
    else:
        si = n_scenes - 1
    if not samplers:
        raise ValueError("split: no collision-free candidates in the sampled scenes")
    arrays = {k: np.stack(v) for k, v in outs.items()}
    res = compare_shortcuts(arrays, cpu, np.asarray(samplers), early_stop)
    return {"split": split, "object_set": object_set, "mix": mix, "scenes": si + 1, "seed": seed,
            "n_objects": list(n_objects), "seconds": round(time.time() - t0, 1), **res,
            "outcomes": arrays, "samplers": np.asarray(samplers, dtype=np.int8)}



def measure_approach_agreement(split: str = "val", n_scenes: int = 10, seed: int = 45678, object_set: str = "household",
                               mix: str = "v2", grasps_per_object: int = 20, n_objects: tuple[int, int] = (1, 12),
                               progress: Callable[[int, int], None] | None = None) -> dict:
    """The dataset's collision label against the cell's. A label calls a grasp collision-free when
    the open hand placed at it intersects nothing (``label_grasp``); the replay cell counts a
    collision when the hand, from the pre-grasp pose, meets anything on its straight approach
    (``execute_grasp``: a contact point within Bullet's threshold stops it). For every candidate the
    label calls free, of ``n_scenes`` fresh scenes, run the cell's approach and count the ones it
    stops; per sampler kind too. ``cell_collision_force``: the ones the ``force`` approach rule
    stops (``sim.trial.APPROACH_STOPS``: only contacts that push)."""
    from sim.grasps import Sampler
    from sim.trial import approach_blocked

    free, hit, hit_force, kinds, t0 = 0, 0, 0, {}, time.time()
    for si, scene, gripper, c, rng, state in free_candidates(split, n_scenes, seed, grasps_per_object, n_objects,
                                                             object_set, mix):
        scene.world.restore_state(state)
        stopped = approach_blocked(gripper, c.pose)
        if stopped:  # the force rule stops a subset of what the contact rule stops
            scene.world.restore_state(state)
            hit_force += bool(approach_blocked(gripper, c.pose, "force"))
        free += 1
        hit += bool(stopped)
        k = kinds.setdefault(Sampler(c.sampler).name.lower(), [0, 0])
        k[0] += 1
        k[1] += bool(stopped)
        if progress is not None:
            progress(si + 1, n_scenes)
    return {"object_set": object_set, "split": split, "scenes": n_scenes, "seed": seed, "mix": mix,
            "label_free": free, "cell_collision": hit, "share": round(hit / max(free, 1), 4),
            "cell_collision_force": hit_force, "share_force": round(hit_force / max(free, 1), 4),
            "by_sampler": {k: {"label_free": v[0], "cell_collision": v[1], "share": round(v[1] / max(v[0], 1), 4)}
                           for k, v in sorted(kinds.items())}, "seconds": round(time.time() - t0, 1)}


if __name__ == "__main__":  # python -m sim.agreement OUT.json [n_scenes] [max_grasps]
    import sys

    res = measure_agreement(n_scenes=int(sys.argv[2]) if len(sys.argv) > 2 else 4,
                            max_grasps=int(sys.argv[3]) if len(sys.argv) > 3 else 200)
    np.save(sys.argv[1].replace(".json", ".npy"), res.pop("outcomes"))
    with open(sys.argv[1], "w") as f:
        json.dump(res, f, indent=1)
    print(json.dumps(res, indent=1))

