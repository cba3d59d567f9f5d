"""Candidate ranking: score externally generated grasps (any generator, e.g. GraspGen's 1,024
per object in the paper), drop those over the tilt limit, return best first by q * (1 - c).

Candidates whose TCP lies farther than r_c from their crop centre are dropped too: the crop holds
no geometry there, so the network's number would be an extrapolation, and CEM applies the same
limit. Without candidates, our own seed sampler generates them. With the observed scene, the scene tests
of ``planners.admissibility`` drop candidates a robot cannot execute (table, observed points in
the hand, nothing between the fingers).
"""
from __future__ import annotations

import time

import numpy as np

from model.pose import check_rotations, check_translations
from planners.admissibility import AdmissibilityParams, count_reasons, pose_masks, reason_text
from planners.cem import _check_common, _check_seed, draw_admissible_seeds, estimate_widths, top_per_crop
from planners.result import PlanResult, grasps_from_arrays
from planners.seeds import SAMPLERS

__all__ = ["rank_candidates", "resolve_crops"]


def resolve_crops(crop, translations: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """crop: None (nearest centre to each TCP), an int, or (M,) ints -> (M,) int64 crop indices."""
    K, M = len(centers), len(translations)
    if crop is None:
        d = np.linalg.norm(translations[:, None, :] - centers[None, :, :], axis=2)  # (M, K)
        return d.argmin(1)
    if isinstance(crop, bool):
        raise ValueError(f"crop: expected None, an int or (M,) ints, got {crop!r}")
    if isinstance(crop, (int, np.integer)):
        if not 0 <= crop < K:
            raise ValueError(f"crop: index {crop} out of range for {K} crop(s)")
        return np.full(M, int(crop), dtype=np.int64)
    a = np.asarray(crop)
    if a.shape != (M,) or a.dtype.kind not in "iu":
        raise ValueError(f"crop: expected ({M},) integer indices (one per candidate), got shape {a.shape} dtype {a.dtype}")
    bad = np.flatnonzero((a < 0) | (a >= K))
    if bad.size:
        raise ValueError(f"crop[{int(bad[0])}]: index {int(a[bad[0]])} out of range for {K} crop(s)")
    return a.astype(np.int64)


def rank_candidates(
    ev,
    enc,
    rotations=None,
    translations=None,
    *,
    scene=None,
    crop=None,
    up=(0.0, 0.0, 1.0),
    max_approach_deg: float = 45.0,
    top_k: int | None = None,
    seed: int | None = 0,
    n_per_crop: int = 256,
    noise_deg: float = 15.0,
    admissibility: AdmissibilityParams = AdmissibilityParams(),
    sampler: str = SAMPLERS[0],
    instances: np.ndarray | None = None,
    should_stop=None,
) -> PlanResult:
    """Score and sort candidates.

    rotations (M, 3, 3), translations (M, 3): ``T_world_grasp`` candidates, world frame, or both
    None to draw ``n_per_crop`` seeds per crop from ``sampler`` (``noise_deg`` perturbation,
    ``seed``; admissible ones kept first, as in CEM). crop: None (nearest crop centre), an int, or
    (M,) crop indices. Admissible = approach within ``max_approach_deg`` of -up, TCP within r_c of
    its crop centre, and the scene tests of ``admissibility`` when a ``scene`` is given; only those
    are scored, in one ``ev.score`` call, and returned best first (all of them when ``top_k`` is
    None). ``PlanResult.dropped`` counts the others by first failing test. ``Grasp.index`` is the
    candidate's row in the input. Timings: "sample", "admissibility", "score", "total".
    """
    t_start = time.perf_counter()
    u = _check_common(up, max_approach_deg, top_k, allow_none_top_k=True)
    _check_seed(seed)
    if not isinstance(admissibility, AdmissibilityParams):
        raise ValueError(f"admissibility: expected AdmissibilityParams, got {type(admissibility).__name__}")
    K = len(enc)
    timings: dict[str, float] = {}
    if (rotations is None) != (translations is None):
        raise ValueError("rotations, translations: give both or neither (neither = use the seed sampler)")
    centers = np.asarray(enc.centers, dtype=np.float64)
    crop_points = np.asarray(enc.points, dtype=np.float64) + centers[:, None, :] if K else None
    r_c = float(ev.crop_radius)
    scene_tests = admissibility.applies(scene)

    def masks_of(R, t, g):
        if should_stop is not None:  # see plan_cem
            should_stop()
        return pose_masks(R, t, g, centers, up=u, max_approach_deg=max_approach_deg, crop_radius=r_c, scene=scene,
                          params=admissibility)

    info: dict = {"admissibility": admissibility.to_dict() if scene_tests else None,
                  "plane_source": None if scene is None else scene.plane_source}
    if rotations is None:
        if crop is not None:
            raise ValueError("crop: only meaningful with given candidates (seeds are drawn per crop)")
        if K == 0:
            return PlanResult(reason="no crops to plan on (0 crop centres)", timings={"total": time.perf_counter() - t_start})
        t0 = time.perf_counter()
        rng = np.random.default_rng(seed)
        sd, n_adm, seed_tests = draw_admissible_seeds(
            sampler, n_per_crop, masks_of, scene_tests=scene_tests, crop_points=crop_points, centers=centers,
            scene=scene, crop_radius=r_c, instances=instances, up=u, noise_deg=noise_deg, rng=rng,
            clearance=admissibility.clearance)
        R = sd.rotations.reshape(-1, 3, 3)
        t = sd.translations.reshape(-1, 3)
        cidx = np.repeat(np.arange(K), n_per_crop)
        timings["sample"] = time.perf_counter() - t0
        reasons = [sd.reason] if sd.reason else []
        info.update(sampler=sampler, antipodal_pairs=[int(v) for v in sd.antipodal_pairs],
                    admissible_seeds=[int(v) for v in n_adm])
    else:
        if np.size(rotations) == 0 and np.size(translations) == 0:
            return PlanResult(per_crop=[[] for _ in range(K)], reason="no candidates given",
                              timings={"total": time.perf_counter() - t_start})
        R = check_rotations(rotations, "rotations").astype(np.float64)
        t = check_translations(translations, "translations", count=len(R)).astype(np.float64)
        if K == 0:
            return PlanResult(candidates=len(R), reason="no crops to score against (0 crop centres)",
                              timings={"total": time.perf_counter() - t_start})
        cidx = resolve_crops(crop, t, centers)
        reasons = []
        seed_tests = None
    M = len(R)
    t0 = time.perf_counter()
    m = seed_tests if seed_tests is not None else masks_of(R, t, cidx)  # the seeds were tested when drawn
    if scene is not None:
        scene.release()
    timings["admissibility"] = time.perf_counter() - t0
    ok = m["ok"]
    dropped = {k: v for k, v in count_reasons(m).items() if v}
    for r, v in dropped.items():
        what = reason_text(r, max_approach_deg=max_approach_deg, crop_radius=ev.crop_radius, params=admissibility)
        reasons.append(f"{v} of {M} candidate(s) {what} dropped")
    keep = np.flatnonzero(ok)
    if keep.size == 0:
        timings["total"] = time.perf_counter() - t_start
        return PlanResult(per_crop=[[] for _ in range(K)], candidates=M, timings=timings,
                          reason="no admissible candidate: " + "; ".join(reasons), dropped=dropped, info=info)
    t0 = time.perf_counter()
    out = ev.score(enc, R[keep].astype(np.float32), t[keep].astype(np.float32), crop=cidx[keep])
    timings["score"] = time.perf_counter() - t0
    order = np.argsort(-np.asarray(out.score), kind="stable")
    sel = order if top_k is None else order[:top_k]
    picks = top_per_crop(np.asarray(out.score, dtype=np.float64), cidx[keep], K, top_k)
    # Widths only for what is returned: the overall list and each crop's list share most rows.
    need = np.unique(np.concatenate([sel, *picks]))
    widths = np.full(len(keep), np.nan)
    width_pts = [scene.points] * K if scene is not None else crop_points
    widths[need] = estimate_widths(R[keep][need], t[keep][need], width_pts, cidx[keep][need])

    def build(ix: np.ndarray):
        return grasps_from_arrays(R[keep][ix], t[keep][ix], out.quality[ix], out.collision[ix], out.score[ix],
                                  cidx[keep][ix], widths[ix], keep[ix])

    timings["total"] = time.perf_counter() - t_start
    return PlanResult(build(sel), [build(p) for p in picks], int(keep.size), M, timings, "; ".join(reasons) or None,
                      dropped, info)
