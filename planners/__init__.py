"""Grasp planners on top of ``model.GraspEvaluator``: crop centres, antipodal seeds, CEM
refinement and candidate ranking (paper, "Grasp Planning Pipelines").

    cc = find_crop_centers(points, labels=None, centers=None, up=(0, 0, 1))
    enc = ev.encode(points, cc.centers)
    res = plan_cem(ev, enc, up=(0, 0, 1), params=CEMParams(), seed=0)        # or
    res = rank_candidates(ev, enc, rotations, translations, up=(0, 0, 1))
    res = plan_cloud(ev, points, labels=labels, method="cem")   # all of the above, timed

All poses are ``T_world_grasp`` (CONVENTIONS.md). Only ``planners.crops`` and ``planners.seeds``
use open3d, imported on first use.
"""
from __future__ import annotations

from planners.cem import CEMParams, CEMTrace, cem_search, plan_cem
from planners.crops import CropCenters, find_crop_centers
from planners.pipeline import plan_cloud
from planners.ranking import rank_candidates
from planners.result import Grasp, PlanResult
from planners.seeds import Seeds, sample_seeds

__all__ = [
    "CEMParams",
    "CEMTrace",
    "CropCenters",
    "Grasp",
    "PlanResult",
    "Seeds",
    "cem_search",
    "find_crop_centers",
    "plan_cem",
    "plan_cloud",
    "rank_candidates",
    "sample_seeds",
]
