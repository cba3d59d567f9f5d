"""CEM: the generic core on an analytic objective, and plan_cem on the real network."""
from __future__ import annotations

import numpy as np
import pytest

from model.evaluator import EncodedCrops
from model.pose import approach_angle, quat_to_matrix
from dataclasses import replace

from planners import CEMParams, cem_search, plan_cem
from planners.cem import robust_scores
from planners.seeds import perturb_rotations, top_down_frames

SMALL = CEMParams(iterations=3, samples=24, seeds_per_crop=48)


def geodesic(Ra, Rb):
    return np.arccos(np.clip((np.einsum("...ij,...ij->...", Ra, Rb) - 1) / 2, -1, 1))


@pytest.mark.parametrize("trial", [0, 1])
def test_cem_converges_to_a_known_optimum_and_beats_its_seeds(trial):
    rng = np.random.default_rng(trial)
    G, S = 3, 256
    t_star = rng.uniform(-0.03, 0.03, size=(G, 3))
    R_star = perturb_rotations(top_down_frames(rng.normal(size=(G, 3)), np.array([0, 0, 1.0])), 0.2, rng)

    def objective(R, t, g):  # peak 1 at (R*_g, t*_g); 1 cm and 0.3 rad length scales
        return np.exp(-(np.linalg.norm(t - t_star[g], axis=1) / 0.01) ** 2 - (geodesic(R, R_star[g]) / 0.3) ** 2)

    R0 = perturb_rotations(np.repeat(R_star[:, None], S, 1), np.deg2rad(25), rng)
    t0 = t_star[:, None] + rng.normal(scale=0.02, size=(G, S, 3))
    tr = cem_search(objective, R0, t0, params=CEMParams(), rng=np.random.default_rng(0))
    assert len(tr.score) == G * (S + 10 * 128)
    for g in range(G):
        mine = tr.group == g
        best = np.flatnonzero(mine)[tr.score[mine].argmax()]
        seed_best = tr.score[mine & (tr.round == -1)].max()
        assert seed_best < 0.8 and tr.score[best] > 0.99
        assert np.linalg.norm(tr.translations[best] - t_star[g]) < 1e-3
        assert np.degrees(geodesic(tr.rotations[best], R_star[g])) < 2.0
        # The final Gaussian mean sits at the optimum too, not just one lucky sample.
        assert np.linalg.norm(tr.mean[g, :3] - t_star[g]) < 2e-3
        # Later rounds are better on average than the first.
        assert tr.score[mine & (tr.round == 9)].mean() > tr.score[mine & (tr.round == 0)].mean() + 0.2


def test_cem_calls_the_objective_once_per_round_with_all_groups():
    calls = []

    def objective(R, t, g):
        calls.append(np.bincount(g, minlength=4))
        return -np.linalg.norm(t, axis=1)

    rng = np.random.default_rng(0)
    R0 = np.tile(np.eye(3), (4, 10, 1, 1))
    cem_search(objective, R0, rng.normal(size=(4, 10, 3)), params=CEMParams(iterations=5, samples=8), rng=rng)
    assert len(calls) == 6
    np.testing.assert_array_equal(calls[0], [10] * 4)
    for c in calls[1:]:
        np.testing.assert_array_equal(c, [8] * 4)


def test_early_stop_drops_only_the_stalled_crops_rounds():
    """Group 0 climbs a smooth peak; group 1 scores 0 everywhere (a crop with no admissible grasp).
    With patience 2 the flat group stops after two rounds, the climbing one keeps its exact path:
    the same candidates and scores as without the early stop, round for round."""
    rng = np.random.default_rng(3)
    t_star = np.array([0.01, -0.02, 0.0])

    def objective(R, t, g):
        return np.where(g == 0, np.exp(-(np.linalg.norm(t - t_star, axis=1) / 0.01) ** 2), 0.0)

    R0 = np.tile(np.eye(3), (2, 64, 1, 1))
    t0 = rng.normal(scale=0.02, size=(2, 64, 3))
    full = cem_search(objective, R0, t0, params=CEMParams(iterations=8, samples=32), rng=np.random.default_rng(0))
    early = cem_search(objective, R0, t0, params=CEMParams(iterations=8, samples=32, stop_patience=2),
                       rng=np.random.default_rng(0))
    flat = early.group == 1
    assert sorted(set(early.round[flat])) == [-1, 0, 1]  # seeds + 2 stalled rounds, then stopped
    assert flat.sum() == 64 + 2 * 32 and (full.group == 1).sum() == 64 + 8 * 32
    a, b = early.group == 0, full.group == 0
    np.testing.assert_array_equal(early.round[a], full.round[b])
    np.testing.assert_allclose(early.translations[a], full.translations[b])
    np.testing.assert_array_equal(early.score[a], full.score[b])
    assert early.score[a].max() > 0.95
    # min_gain: the climbing group stops too once its gains are smaller than that
    lazy = cem_search(objective, R0, t0, params=CEMParams(iterations=8, samples=32, stop_patience=1,
                                                             stop_min_gain=0.5), rng=np.random.default_rng(0))
    assert (lazy.group == 0).sum() < (full.group == 0).sum()


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"iterations": -1}, "iterations"),
        ({"iterations": 2.5}, "iterations"),
        ({"samples": 1}, "samples"),
        ({"samples": True}, "samples"),
        ({"elite_frac": 0.0}, "elite_frac"),
        ({"elite_frac": 1.5}, "elite_frac"),
        ({"seeds_per_crop": 0}, "seeds_per_crop"),
        ({"seed_noise_deg": -5}, "seed_noise_deg"),
        ({"seed_noise_deg": float("nan")}, "seed_noise_deg"),
        ({"stop_patience": -1}, "stop_patience"),
        ({"stop_patience": 1.5}, "stop_patience"),
        ({"stop_min_gain": -0.1}, "stop_min_gain"),
        ({"stop_min_gain": 1.0}, "stop_min_gain"),
        ({"reselect_top": -1}, "reselect_top"),
        ({"reselect_samples": 0}, "reselect_samples"),
        ({"reselect_sigma_m": -0.001}, "reselect_sigma_m"),
        ({"reselect_sigma_deg": float("inf")}, "reselect_sigma_deg"),
    ],
)
def test_cem_params_reject_bad_values(kwargs, name):
    with pytest.raises(ValueError, match=name):
        CEMParams(**kwargs)


def test_to_dict_lists_the_extensions_only_when_switched_on():
    # manifests and logs written before the early stop and the robust pick existed stay identical
    assert CEMParams().to_dict() == {"iterations": 10, "samples": 128, "elite_frac": 0.25, "seeds_per_crop": 256,
                                     "seed_noise_deg": 15.0}
    d = CEMParams(stop_patience=3, reselect_top=16).to_dict()
    assert d["stop_patience"] == 3 and d["reselect_top"] == 16 and "reselect_samples" not in d
    assert CEMParams(**d) == CEMParams(stop_patience=3, reselect_top=16)


def test_paper_budget():
    assert CEMParams().max_evaluations_per_crop == 1536


class CountingEvaluator:
    """Delegates to the real evaluator and records each score() call's crop indices."""

    def __init__(self, ev):
        self.ev, self.calls = ev, []
        self.crop_radius = ev.crop_radius

    def score(self, enc, R, t, crop=None):
        self.calls.append(np.asarray(crop))
        return self.ev.score(enc, R, t, crop=crop)


def test_plan_cem_one_batched_call_per_round_and_limits_hold(ev, enc):
    spy = CountingEvaluator(ev)
    res = plan_cem(spy, enc, params=SMALL, max_approach_deg=30.0, top_k=4, seed=0)
    assert len(spy.calls) == SMALL.iterations + 1  # seeds + each iteration
    assert all(set(np.unique(c)) == {0, 1} for c in spy.calls)  # both crops in every call
    assert res.evaluations == sum(len(c) for c in spy.calls) <= 2 * SMALL.max_evaluations_per_crop
    assert res.candidates == 2 * SMALL.max_evaluations_per_crop
    assert {"sample", "cem_seeds", "cem_iter_0", "cem_iter_2", "cem", "total"} <= set(res.timings)
    assert len(res.per_crop) == 2 and all(1 <= len(p) <= 4 for p in res.per_crop)
    assert len(res.grasps) == 4
    allg = res.grasps + [g for p in res.per_crop for g in p]
    for g in allg:
        assert np.degrees(approach_angle(g.matrix[:3, :3])[0]) <= 30.0 + 1e-4
        assert np.linalg.norm(g.position - enc.centers[g.crop]) <= ev.crop_radius + 1e-6
        np.testing.assert_allclose(quat_to_matrix(g.quaternion)[0], g.matrix[:3, :3], atol=1e-6)
        assert g.score == pytest.approx(g.quality * (1 - g.collision), rel=1e-5)
    s = [g.score for g in res.grasps]
    assert s == sorted(s, reverse=True)
    assert max(g.score for g in allg) == s[0]
    for k, p in enumerate(res.per_crop):
        assert all(g.crop == k for g in p)
    # The returned numbers are the network's numbers for those poses.
    g = res.grasps[0]
    again = ev.score(enc, g.matrix[None, :3, :3], g.position[None], crop=g.crop)
    assert again.score[0] == pytest.approx(g.score, rel=1e-5)


def test_robust_scores_prefer_a_broad_peak_to_a_spike():
    """Two candidates score 0.9 and 0.8 as they are; the first sits on a 1 mm wide spike, the
    second on a 5 cm wide plateau: under 2.5 mm pose noise the second keeps its score, the first
    loses most of it."""
    def score_poses(R, t, g):
        spike = 0.9 * np.exp(-(np.linalg.norm(t - [0.0, 0.0, 0.0], axis=1) / 0.001) ** 2)
        broad = 0.8 * np.exp(-(np.linalg.norm(t - [0.1, 0.0, 0.0], axis=1) / 0.05) ** 2)
        return np.maximum(spike, broad)

    R = np.tile(np.eye(3), (2, 1, 1))
    t = np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    s0 = score_poses(R, t, None)
    rob = robust_scores(score_poses, R, t, np.zeros(2, int), s0, CEMParams(reselect_samples=16),
                        np.random.default_rng(0))
    assert s0[0] > s0[1] and rob[1] > rob[0]
    assert rob[1] == pytest.approx(0.8, abs=0.01) and rob[0] < 0.3


def test_plan_cem_robust_pick_rescores_the_top_candidates(ev, enc):
    spy = CountingEvaluator(ev)
    plain = plan_cem(ev, enc, params=SMALL, top_k=5, seed=4)
    res = plan_cem(spy, enc, params=replace(SMALL, reselect_top=5, reselect_samples=4), top_k=3, seed=4)
    # one more scoring call after CEM: at most 5 candidates x 4 copies per crop
    assert len(spy.calls) == SMALL.iterations + 2 and 0 < len(spy.calls[-1]) <= 2 * 5 * 4
    assert res.evaluations == plain.evaluations + len(spy.calls[-1]) and "reselect" in res.timings
    # the same CEM run, so the picks are among each crop's plain top 5, re-ordered; the numbers
    # returned are still the network's for those poses
    top5 = {k: [g.position.tolist() for g in p] for k, p in enumerate(plain.per_crop)}
    assert len(res.grasps) == 3
    for g in res.grasps:
        assert g.position.tolist() in top5[g.crop]
        again = ev.score(enc, g.matrix[None, :3, :3], g.position[None], crop=g.crop)
        assert again.score[0] == pytest.approx(g.score, rel=1e-5)


def test_plan_cem_limits_relative_to_a_tilted_up(ev, scene):
    pts, _, true = scene
    Rw = quat_to_matrix([0.2, -0.3, 0.1, 0.9])[0]
    up = Rw @ [0, 0, 1]
    enc_t = ev.encode((pts @ Rw.T).astype(np.float32), (true @ Rw.T).astype(np.float32))
    res = plan_cem(ev, enc_t, up=up, params=SMALL, max_approach_deg=20.0, top_k=3, seed=2)
    assert res.grasps
    for g in res.grasps + [g for p in res.per_crop for g in p]:
        assert np.degrees(approach_angle(g.matrix[:3, :3], up)[0]) <= 20.0 + 1e-4
    # Against +z those grasps are tilted by the world rotation (~40 deg), so the limit really
    # used `up`, not a hard-coded z.
    assert min(np.degrees(approach_angle(g.matrix[:3, :3])[0]) for g in res.grasps) > 15.0


def test_same_seed_same_plan_other_seed_other_plan(ev, enc):
    a = plan_cem(ev, enc, params=SMALL, seed=7)
    b = plan_cem(ev, enc, params=SMALL, seed=7)
    c = plan_cem(ev, enc, params=SMALL, seed=8)
    da, db = a.to_dict(), b.to_dict()
    da.pop("timings"), db.pop("timings")
    assert da == db
    assert [g.position.tolist() for g in a.grasps] != [g.position.tolist() for g in c.grasps]


def test_no_crops_gives_an_empty_plan_with_a_reason(ev):
    empty = EncodedCrops(np.zeros((0, 3), np.float32), np.zeros((0, 1024, 3), np.float32), np.zeros(0, np.int64),
                         [], ev.name)
    res = plan_cem(ev, empty, params=SMALL)
    assert res.grasps == [] and res.per_crop == [] and res.evaluations == 0 and "0 crop" in res.reason
    assert res.to_dict()["reason"] == res.reason


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"up": (0, 0, 0)}, "up"),
        ({"max_approach_deg": -1.0}, "max_approach_deg"),
        ({"top_k": 0}, "top_k"),
        ({"params": {"iterations": 2}}, "params"),
        ({"seed": 1.5}, "seed"),
    ],
)
def test_plan_cem_bad_arguments(ev, enc, kwargs, name):
    with pytest.raises(ValueError, match=name):
        plan_cem(ev, enc, **kwargs)


def test_should_stop_abandons_a_plan_within_a_round_and_never_changes_a_finished_one(ev, enc):
    """The service's cancellation hook: a callable that raises stops plan_cem and rank_candidates
    after at most one more round of tests; one that never raises gives the same plan as none."""
    from planners import rank_candidates

    calls = []

    def stop_after(n):
        def f():
            calls.append(1)
            if len(calls) > n:
                raise TimeoutError("budget")
        return f

    with pytest.raises(TimeoutError):
        plan_cem(ev, enc, params=CEMParams(iterations=10, samples=16, seeds_per_crop=8), should_stop=stop_after(3))
    assert len(calls) == 4  # raised on the 4th check: the plan did not run its 10 rounds
    a = plan_cem(ev, enc, params=CEMParams(iterations=3, samples=16, seeds_per_crop=8), seed=2)
    b = plan_cem(ev, enc, params=CEMParams(iterations=3, samples=16, seeds_per_crop=8), seed=2, should_stop=lambda: None)
    da, db = a.to_dict(), b.to_dict()
    da.pop("timings"), db.pop("timings")
    assert da == db
    calls.clear()
    with pytest.raises(TimeoutError):
        rank_candidates(ev, enc, n_per_crop=8, should_stop=stop_after(0))
    assert len(calls) == 1
