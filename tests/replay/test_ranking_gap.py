"""``bench.ranking_gap``: box fractions in the grasp frame, and the 2-fold logistic check."""
from __future__ import annotations

import numpy as np
import pytest

from model.metrics import roc_auc
from bench.ranking_gap import BOXES, inside_fraction, summarise, two_fold_auroc


def test_inside_fraction_counts_points_in_the_grasp_frame():
    crop = np.array([[0.0, 0.0, 0.0], [0.03, 0.0, 0.0], [0.0, 0.03, 0.0], [0.0, 0.0, 0.2]])
    # grasp 0 at the origin, identity; grasp 1 rotated 90 deg about z (its x axis along world y),
    # 25 mm above the origin so that the origin lies 25 mm down its approach axis
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = np.stack([np.eye(3), Rz])
    t = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.025]])
    f = inside_fraction(crop, R, t, BOXES["closing_region"])  # |x| <= 40 mm, |y| <= 10.5 mm, z in [-50, 0] mm
    # grasp 0: the origin and (30, 0, 0) mm are inside, (0, 30, 0) is 30 mm off in y, the far point out
    # grasp 1: in its frame (30, 0, 0) sits at y = -30 mm (out), (0, 30, 0) at x = 30 mm (in)
    assert f.tolist() == [pytest.approx(0.5), pytest.approx(0.5)]
    assert inside_fraction(crop, R[:1], t[:1] + [0.0, 0.0, 0.3], BOXES["closing_region"]).tolist() == [0.0]


def test_an_informative_extra_input_raises_the_two_fold_auroc_and_noise_does_not():
    rng = np.random.default_rng(0)
    n = 4000
    hidden = rng.standard_normal(n)
    seen = hidden + 1.5 * rng.standard_normal(n)   # what the model knows
    extra = hidden + 0.5 * rng.standard_normal(n)  # what it lacks
    y = (hidden > 0).astype(float)
    objects = np.arange(n) // 10
    base = two_fold_auroc(seen[:, None], y, objects)
    # one input: each fold's fit is monotone in it, so the refit ranks almost as the input does
    assert base == pytest.approx(roc_auc(y, seen), abs=1e-3) and 0.7 < base < 0.8
    assert two_fold_auroc(np.stack([seen, extra], 1), y, objects) > base + 0.1
    assert abs(two_fold_auroc(np.stack([seen, rng.standard_normal(n)], 1), y, objects) - base) < 0.01


def test_summary_compares_on_collision_free_grasps_by_family():
    rng = np.random.default_rng(1)
    n = 600
    rob = rng.uniform(size=n)
    coll = (rng.uniform(size=n) < 0.3).astype(float)
    rows = {"object": np.arange(n) // 20, "family": np.where(np.arange(n) < 300, "random_urdfs", "household"),
            "collision": coll, "robustness": rob,
            "q0": np.clip(rob + 0.3 * rng.standard_normal(n), 0.01, 0.99),
            "q1": np.clip(rob + 0.05 * rng.standard_normal(n), 0.01, 0.99),
            "light_box": rng.uniform(size=n), "closing_region": rng.uniform(size=n)}
    s = {r["family"]: r for r in summarise(rows)}
    assert set(s) == {"all", "random_urdfs", "household"}
    assert s["all"]["grasps"] == int((coll < 0.5).sum()) == s["random_urdfs"]["grasps"] + s["household"]["grasps"]
    for r in s.values():  # the sharper score ranks better, and adding it to the first lifts the refit
        assert r["auroc_q1"] > r["auroc_q0"] + 0.05 and r["auroc_q0+q1"] > r["auroc_q0_refit"] + 0.05
        assert abs(r["auroc_light_box"] - 0.5) < 0.12


def test_a_linear_probe_finds_what_a_pooled_feature_holds_and_the_model_missed():
    from bench.ranking_gap import probe_auroc

    rng = np.random.default_rng(2)

    def rows(n):
        rob = rng.uniform(size=n)
        h = rng.standard_normal((n, 16))
        h[:, 3] += 4 * (rob - 0.5)  # one feature carries the label
        return {"collision": (rng.uniform(size=n) < 0.2).astype(float), "robustness": rob,
                "q0": rng.uniform(size=n), "h0": h}

    r = probe_auroc(rows(3000), rows(3000), 0)
    assert r["features"] == 16 and r["train_grasps"] > 2000
    assert r["probe_auroc"] > 0.85 and abs(r["model_auroc"] - 0.5) < 0.05
    assert abs(r["probe_train_auroc"] - r["probe_auroc"]) < 0.03  # 16 features on 2,400 grasps: no overfit


def test_within_object_auroc_ignores_ranking_one_object_above_another():
    from bench.ranking_gap import within_object_auroc

    # object 0's grasps all score high, object 1's all low: pooled, that looks like skill (object 0
    # has more positives); within each object the score is backwards
    y = np.array([1, 1, 1, 0, 1, 0, 0, 0], float)
    s = np.array([0.80, 0.81, 0.82, 0.90, 0.10, 0.20, 0.21, 0.22])
    objects = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    assert roc_auc(y, s) == pytest.approx(9 / 16)  # the 0.8s over the 0.2s
    assert within_object_auroc(y, s, objects) == 0.0
    # equal to the pair-weighted mean of per-object AUROCs, ties half; single-class objects skipped
    rng = np.random.default_rng(3)
    objects = np.repeat(np.arange(5), 30)
    y = (rng.uniform(size=150) < 0.5).astype(float)
    y[objects == 4] = 1.0
    s = np.round(y + rng.standard_normal(150), 1)  # rounded: some ties
    num = den = 0.0
    for o in range(4):
        m = objects == o
        pos, neg = s[m][y[m] > 0.5], s[m][y[m] < 0.5]
        num += (pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()
        den += len(pos) * len(neg)
    assert within_object_auroc(y, s, objects) == pytest.approx(num / den)
