"""Cloud in, grasps out: crop centres -> encode -> CEM or ranking, with every phase timed.

This is the whole planning request of the paper's pipelines in one call (what the service's
``/plan`` does for a cloud it has not encoded yet, and what the benchmark times).
"""
from __future__ import annotations

import time
from typing import Literal

import numpy as np

from planners.admissibility import AdmissibilityParams
from planners.cem import CEMParams, plan_cem
from planners.crops import find_crop_centers
from planners.ranking import rank_candidates
from planners.result import PlanResult
from planners.scene import observe_scene
from planners.seeds import SAMPLERS

__all__ = ["plan_cloud"]


def plan_cloud(
    ev,
    points,
    *,
    labels=None,
    centers=None,
    method: Literal["cem", "rank"] = "cem",
    rotations=None,
    translations=None,
    up=(0.0, 0.0, 1.0),
    params: CEMParams = CEMParams(),
    max_approach_deg: float = 45.0,
    max_crops: int = 16,
    top_k: int | None = 5,
    seed: int | None = 0,
    plane=None,
    admissibility: AdmissibilityParams = AdmissibilityParams(),
    sampler: str = SAMPLERS[0],
    viewpoint=None,
) -> PlanResult:
    """Plan on a raw cloud.

    points (N, 3) world frame; labels/centers as in :func:`find_crop_centers`; method "cem"
    (:func:`plan_cem` with ``params``) or "rank" (:func:`rank_candidates` on ``rotations``,
    ``translations`` (M, 3, 3), (M, 3), or on our own seeds when both are None).
    plane: optional support plane [nx, ny, nz, d] (else fitted, ``planners.scene``); admissibility,
    sampler: as in :func:`plan_cem`; viewpoint: optional camera position (world frame) for the
    ``unseen`` test (``planners.scene``). No crop found -> an empty PlanResult whose reason says why.
    Timings add "crop", "scene" and "encode" to the planner's own, and "total" covers everything.
    """
    t_start = time.perf_counter()
    if method not in ("cem", "rank"):
        raise ValueError(f"method: expected 'cem' or 'rank', got {method!r}")
    cc = find_crop_centers(points, labels=labels, centers=centers, up=up, crop_radius=ev.crop_radius,
                           max_crops=max_crops, seed=seed)
    t_crop = time.perf_counter() - t_start
    if len(cc) == 0:
        return PlanResult(reason=cc.reason, timings={"crop": t_crop, "total": time.perf_counter() - t_start})
    t0 = time.perf_counter()
    scene = observe_scene(points, labels, up=up, plane=plane, seed=seed, viewpoint=viewpoint)
    t_scene = time.perf_counter() - t0
    t0 = time.perf_counter()
    enc = ev.encode(np.asarray(points, dtype=np.float32), cc.centers, plane=scene.plane)
    t_enc = time.perf_counter() - t0
    common = dict(scene=scene, up=up, max_approach_deg=max_approach_deg, seed=seed, admissibility=admissibility,
                  sampler=sampler, instances=cc.instances)
    if method == "cem":
        res = plan_cem(ev, enc, params=params, top_k=5 if top_k is None else top_k, **common)
    else:
        res = rank_candidates(ev, enc, rotations, translations, top_k=top_k, n_per_crop=params.seeds_per_crop,
                              noise_deg=params.seed_noise_deg, **common)
    res.timings = {"crop": t_crop, "scene": t_scene, "encode": t_enc,
                   **{k: v for k, v in res.timings.items() if k != "total"}, "total": time.perf_counter() - t_start}
    notes = [r for r in (cc.reason, res.reason) if r]
    res.reason = "; ".join(notes) or None
    return res
