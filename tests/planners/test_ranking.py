"""Candidate ranking on the real network."""
from __future__ import annotations

import numpy as np
import pytest

from model.pose import approach_angle, random_rotations
from planners import plan_cloud, rank_candidates


@pytest.fixture(scope="module")
def candidates(enc):
    """200 candidates: random orientations (about 30 % within 45 deg of top-down), TCPs around
    both crops, a few of them beyond r_c."""
    rng = np.random.default_rng(5)
    R = random_rotations(200, rng)
    t = enc.centers[rng.integers(0, 2, 200)] + rng.normal(scale=0.04, size=(200, 3))
    return R, t


def admissible_mask(R, t, centers, r_c, max_deg=45.0):
    crop = np.linalg.norm(t[:, None] - centers[None], axis=2).argmin(1)
    ok = np.degrees(approach_angle(R)) <= max_deg
    ok &= np.linalg.norm(t - centers[crop], axis=1) <= r_c
    return ok, crop


def test_ranking_is_the_admissible_candidates_sorted_by_score(ev, enc, candidates):
    R, t = candidates
    ok, crop = admissible_mask(R, t, enc.centers, ev.crop_radius)
    assert 20 < ok.sum() < 200 and (np.degrees(approach_angle(R)) > 45).sum() > 20  # both kinds present
    res = rank_candidates(ev, enc, R, t)
    idx = [g.index for g in res.grasps]
    assert sorted(idx) == list(np.flatnonzero(ok))  # a permutation of the admissible ones
    ref = ev.score(enc, R[ok], t[ok], crop=crop[ok])
    by_index = dict(zip(np.flatnonzero(ok), ref.score))
    scores = [g.score for g in res.grasps]
    assert scores == sorted(scores, reverse=True)
    np.testing.assert_allclose(scores, [by_index[i] for i in idx], rtol=1e-5)
    for g in res.grasps:
        np.testing.assert_allclose(g.matrix[:3, :3], R[g.index], atol=1e-6)
        np.testing.assert_allclose(g.position, t[g.index], atol=1e-6)
        assert g.crop == crop[g.index]
    assert res.evaluations == ok.sum() and res.candidates == 200
    assert "tilt limit" in res.reason


def test_top_k_is_a_prefix_and_per_crop_lists_agree(ev, enc, candidates):
    R, t = candidates
    full = rank_candidates(ev, enc, R, t)
    top = rank_candidates(ev, enc, R, t, top_k=7)
    assert [g.index for g in top.grasps] == [g.index for g in full.grasps][:7]
    for k in range(2):
        want = [g.index for g in full.grasps if g.crop == k][:7]
        assert [g.index for g in top.per_crop[k]] == want


def test_tighter_tilt_limit_drops_more(ev, enc, candidates):
    R, t = candidates
    res = rank_candidates(ev, enc, R, t, max_approach_deg=20.0)
    ok, _ = admissible_mask(R, t, enc.centers, ev.crop_radius, 20.0)
    assert sorted(g.index for g in res.grasps) == list(np.flatnonzero(ok))


def test_explicit_crop_index(ev, enc, candidates):
    R, t = candidates
    res = rank_candidates(ev, enc, R, t, crop=1)
    assert res.grasps and all(g.crop == 1 for g in res.grasps)
    with pytest.raises(ValueError, match="crop"):
        rank_candidates(ev, enc, R, t, crop=2)
    with pytest.raises(ValueError, match="crop"):
        rank_candidates(ev, enc, R, t, crop=np.zeros(3, int))


def test_default_generator_is_the_seed_sampler(ev, enc):
    res = rank_candidates(ev, enc, top_k=5, n_per_crop=32, seed=1)
    assert res.candidates == 64 and len(res.grasps) == 5 and res.evaluations <= 64
    assert all(np.degrees(approach_angle(g.matrix[:3, :3])[0]) <= 45 + 1e-4 for g in res.grasps)
    assert all(g.width is None or 0 < g.width <= 0.08 for g in res.grasps)


def test_no_admissible_candidate_is_an_empty_result(ev, enc):
    R = np.tile(np.eye(3), (4, 1, 1))  # approach +z = straight up: 180 deg from -up
    res = rank_candidates(ev, enc, R, np.tile(enc.centers[:1], (4, 1)))
    assert res.grasps == [] and res.evaluations == 0 and "no admissible candidate" in res.reason


@pytest.mark.parametrize(
    "args, kwargs, name",
    [
        ((np.zeros((3, 3, 3)), np.zeros((3, 3))), {}, "rotations"),
        ((np.tile(np.eye(3), (3, 1, 1)), np.zeros((2, 3))), {}, "translations"),
        ((np.tile(np.eye(3), (2, 1, 1)), None), {}, "rotations, translations"),
        ((None, None), {"top_k": 0}, "top_k"),
        ((None, None), {"crop": 0}, "crop"),
    ],
)
def test_bad_arguments(ev, enc, args, kwargs, name):
    with pytest.raises(ValueError, match=name):
        rank_candidates(ev, enc, *args, **kwargs)


def test_plan_cloud_times_every_phase_and_handles_an_empty_scene(ev, scene):
    from planners import CEMParams

    pts, labels, _ = scene
    res = plan_cloud(ev, pts, labels=labels, params=CEMParams(iterations=1, samples=8, seeds_per_crop=16))
    assert {"crop", "encode", "sample", "cem", "total"} <= set(res.timings) and len(res.per_crop) == 2
    assert res.timings["total"] >= res.timings["encode"] + res.timings["cem"]
    empty = plan_cloud(ev, pts[labels == -1])
    assert empty.grasps == [] and "no points above the table plane" in empty.reason
