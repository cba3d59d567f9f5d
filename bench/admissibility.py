"""What the planner's scene tests cost (issue 11): the admissibility test per 1,000 poses, and CEM
planning time at N_q crops with the tests + the image sampler on against the paper's planner.

Both variants plan on the same cloud (``bench.plan.bench_scene``: a table with N_q objects), with
the same evaluator, interleaved repeat by repeat so that a busy machine slows both alike:

* ``paper``: ``plan_cem`` without a scene (3-D normal-pair seeds, approach + radius limits only);
* ``admissible``: the observed scene built from the cloud (``observe_scene``, part of the timed
  work, as ``/encode`` does it) with the camera's ``VIEWPOINT``, image antipodal seeds, every
  scene test on (``unseen`` included).

Run: ``equigq bench admissibility`` (the CLI calls :func:`main`).
"""
from __future__ import annotations

import json
import platform
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "VIEWPOINT"]

#: m, world frame: a camera 1 m from the table centre, 20 deg off vertical (the paper's nominal view).
VIEWPOINT = (0.0, -0.342, 0.940)


def _test_cost(scene, n_poses: int, repeats: int, rng: np.random.Generator) -> dict:
    from planners import check_admissibility
    from planners.seeds import perturb_rotations, top_down_frames

    fg = scene.points[scene.height(scene.points) > 0.01]
    idx = rng.integers(0, len(fg), n_poses)
    yaw = rng.uniform(0, np.pi, n_poses)
    R = perturb_rotations(top_down_frames(np.c_[np.cos(yaw), np.sin(yaw), np.zeros(n_poses)], scene.up),
                          np.deg2rad(15), rng)
    t = fg[idx] - 0.02 * scene.up
    check_admissibility(R, t, scene)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        a = check_admissibility(R, t, scene)
        times.append(time.perf_counter() - t0)
    return {"poses": n_poses, "scene_points": int(len(scene.points)), "ms_per_1000_poses_p50":
            1e3 * float(np.median(times)) * 1000 / n_poses, "admissible_frac": float(a.ok.mean())}


def main(n_q: int = 5, repeats: int = 3, weights: str | None = None, config: str = "equigqnet", seed: int = 0,
         threads: int | None = None, out: str | None = None, quiet: bool = False) -> dict:
    import torch

    from bench.plan import bench_scene
    from model import GraspEvaluator
    from planners import CEMParams, observe_scene, plan_cem

    if threads:
        torch.set_num_threads(threads)
    say = (lambda *a: None) if quiet else print
    ev = GraspEvaluator.load(weights, config=None if weights else config, seed=seed)
    pts, labels, centers = bench_scene(n_q, seed)
    params = CEMParams()
    rng = np.random.default_rng(seed)
    scene = observe_scene(pts, labels, up=(0, 0, 1), viewpoint=VIEWPOINT)
    cost = _test_cost(scene, 1000, max(3, repeats), rng)
    say(f"admissibility test: {cost['ms_per_1000_poses_p50']:.1f} ms per 1,000 poses against "
        f"{cost['scene_points']} scene points")
    times: dict[str, list[float]] = {"paper": [], "admissible": []}
    evals: dict[str, int] = {}
    phases: dict[str, dict] = {}
    instances = np.arange(n_q)  # bench_scene labels objects 0..n_q-1 in centre order
    for r in range(repeats + 1):  # the first round warms up both, and is not counted
        for name in ("paper", "admissible"):
            t0 = time.perf_counter()
            enc = ev.encode(pts, centers)
            if name == "paper":
                res = plan_cem(ev, enc, params=params, seed=seed + r, sampler="normal_pairs")
            else:
                sc = observe_scene(pts, labels, up=(0, 0, 1), viewpoint=VIEWPOINT)
                res = plan_cem(ev, enc, scene=sc, instances=instances, params=params, seed=seed + r)
            dt = time.perf_counter() - t0
            if r:
                times[name].append(dt)
            evals[name] = res.evaluations
            phases[name] = {k: round(v, 4) for k, v in res.timings.items() if not k.startswith("cem_iter")}
            say(f"  round {r} {name}: {dt:.2f} s, {res.evaluations} network evaluations, dropped {res.dropped}")
    p50 = {k: float(np.median(v)) for k, v in times.items()}
    result = {
        "date": time.strftime("%Y-%m-%d"), "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "weights": ev.weights_id, "n_q": n_q,
        "scene_points": cost["scene_points"], "test_cost": cost, "plan_s": times, "plan_s_p50": p50,
        "evaluations": evals, "ratio_admissible_over_paper": p50["admissible"] / p50["paper"],
        "phases_last_round": phases,
    }
    say(f"N_q = {n_q}: paper planner {p50['paper']:.2f} s, with scene tests + image seeds {p50['admissible']:.2f} s "
        f"(x{result['ratio_admissible_over_paper']:.2f}); network evaluations {evals}; phases {phases}")
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(result, indent=1))
    return result
