"""Grasp planners on top of ``model.GraspEvaluator``: crop centres, antipodal seeds, CEM
refinement and candidate ranking (paper, "Grasp Planning Pipelines").

    cc = find_crop_centers(points, labels=None, centers=None, up=(0, 0, 1))
    scene = observe_scene(points, labels, up=(0, 0, 1), plane=None)    # voxel copy + support plane
    enc = ev.encode(points, cc.centers, plane=scene.plane)   # the plane: models that leave the table out
    res = plan_cem(ev, enc, scene=scene, instances=cc.instances, params=CEMParams(), seed=0)   # or
    res = rank_candidates(ev, enc, rotations, translations, scene=scene)
    res = plan_cloud(ev, points, labels=labels, method="cem")   # all of the above, timed

Admissibility (``planners.admissibility``: table, observed points in the hand, empty closing
region) is on by default; ``AdmissibilityParams(table=False, free_space=False)`` gives the paper's
planner. The hand's geometry is ``planners.hand``.

All poses are ``T_world_grasp`` (CONVENTIONS.md). Only ``planners.crops`` and ``planners.seeds``
use open3d, imported on first use.
"""
from __future__ import annotations

from planners.admissibility import REASONS, AdmissibilityParams, check_admissibility
from planners.cem import CEMParams, CEMTrace, cem_search, plan_cem
from planners.crops import CropCenters, find_crop_centers
from planners.pipeline import plan_cloud
from planners.ranking import rank_candidates
from planners.result import Grasp, PlanResult
from planners.scene import ObservedScene, observe_scene
from planners.seeds import SAMPLERS, Seeds, draw_seeds, sample_seeds

__all__ = [
    "AdmissibilityParams",
    "ObservedScene",
    "REASONS",
    "SAMPLERS",
    "check_admissibility",
    "draw_seeds",
    "observe_scene",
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
