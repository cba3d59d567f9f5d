"""Table III metrics against values computed by hand (and equal to scikit-learn's on these inputs:
the first case is the example of sklearn's own documentation for both AP and AUROC)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from model.metrics import accuracy, average_precision, binarize, collision_accuracy, roc_auc, table_iii


def test_sklearn_documentation_example():
    y = [0, 0, 1, 1]
    s = [0.1, 0.4, 0.35, 0.8]
    assert average_precision(y, s) == pytest.approx(0.8333333333333333, abs=1e-12)
    assert roc_auc(y, s) == pytest.approx(0.75, abs=1e-12)


def test_ties_form_one_threshold():
    # positives 0.5, 0.9, 0.5; negatives 0.5, 0.1.
    # AUROC (Mann-Whitney, ties 1/2): (0.5 + 1 + 1 + 1 + 0.5 + 1) / 6 = 5/6.
    # AP: thresholds 0.9 (P=1, R=1/3), 0.5 (P=3/4, R=1), 0.1 (P=3/5, R=1): 1/3 + 2/3 * 3/4 = 5/6.
    y = [1, 0, 1, 0, 1]
    s = [0.5, 0.5, 0.9, 0.1, 0.5]
    assert roc_auc(y, s) == pytest.approx(5 / 6, abs=1e-12)
    assert average_precision(y, s) == pytest.approx(5 / 6, abs=1e-12)


def test_auroc_equals_pairwise_probability_on_random_scores():
    rng = np.random.default_rng(0)
    y = rng.uniform(size=300) < 0.3
    s = np.round(rng.uniform(size=300) + 0.3 * y, 2)  # rounding makes many ties
    pos, neg = s[y], s[~y]
    ref = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (len(pos) * len(neg))
    assert roc_auc(y, s) == pytest.approx(ref, abs=1e-12)
    # AP of a perfect ranking is 1, of a reversed one the sklearn step sum.
    assert average_precision(y, y.astype(float)) == pytest.approx(1.0)


def test_table_iii_binarises_ground_truth_at_half():
    q_gt = np.array([0.0, 0.2, 0.5, 0.52, 1.0, 0.49])  # 0.5 counts as positive
    q_pred = np.array([0.1, 0.6, 0.7, 0.4, 0.9, 0.2])
    assert binarize(q_gt).tolist() == [False, False, True, True, True, False]
    assert accuracy(binarize(q_gt), q_pred) == pytest.approx(4 / 6)  # wrong: 0.6 (neg), 0.4 (pos)
    c_gt = np.array([1, 0, 0, 0, 0, 1])
    c_pred = np.array([0.9, 0.6, 0.1, 0.2, 0.3, 0.4])
    assert collision_accuracy(c_gt, c_pred) == pytest.approx(4 / 6)
    t = table_iii(q_pred, q_gt, c_pred, c_gt)
    # positives 0.7, 0.4, 0.9 vs negatives 0.1, 0.6, 0.2: 8 of 9 pairs ranked right.
    assert t["auroc"] == pytest.approx(8 / 9)
    # ranking 0.9+ 0.7+ 0.6- 0.4+ ...: AP = (1/3)(1) + (1/3)(1) + (1/3)(3/4)
    assert t["ap"] == pytest.approx(1 / 3 + 1 / 3 + 1 / 4)
    assert t["acc"] == pytest.approx(4 / 6) and t["coll_acc"] == pytest.approx(4 / 6)
    assert t["n"] == 6 and t["pos_rate"] == pytest.approx(0.5)


def test_single_class_is_undefined_and_bad_input_is_refused():
    assert math.isnan(roc_auc([1, 1], [0.2, 0.3]))
    assert math.isnan(average_precision([0, 0], [0.2, 0.3]))
    with pytest.raises(ValueError, match="score"):
        roc_auc([0, 1], [0.5])
    with pytest.raises(ValueError, match="NaN"):
        accuracy([0, 1], [0.5, float("nan")])


def test_supplementary_metrics_hand_computed():
    from cli.evaluate import supplementary_metrics

    q_gt = np.array([1.0, 0.0, 0.6, 0.0, 0.0])
    c_gt = np.array([0, 0, 0, 1, 1])
    q = np.array([0.3, 0.4, 0.9, 0.95, 0.2])
    c = np.array([0.1, 0.1, 0.2, 0.9, 0.5])
    m = supplementary_metrics(q, q_gt, c, c_gt)
    assert m["n_free"] == 3
    # collision-free: positives q = 0.3, 0.9; negative 0.4 -> 1 of 2 pairs ordered
    assert m["auroc_free"] == 0.5
    # q(1-c) = .27, .36, .72, .095, .1: positives .27, .72 against .36, .095, .1 -> 5 of 6 pairs
    assert abs(m["auroc_score"] - 5 / 6) < 1e-12
    # AP on the free subset: ranks .9 (pos), .4 (neg), .3 (pos) -> (1 + 2/3) / 2
    assert abs(m["ap_free"] - (1 + 2 / 3) / 2) < 1e-12
