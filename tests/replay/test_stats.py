"""Cluster bootstrap SE against cases worked out by hand."""
from __future__ import annotations

import math

import numpy as np
import pytest

from clients.replay.stats import cluster_bootstrap_se, exact_cluster_bootstrap_se, ratio


def test_two_clusters_by_hand():
    # Clusters A = 1/2 and B = 2/2 successes/attempts. The 4 equally likely resamples give
    # AA 2/4, AB 3/4, BA 3/4, BB 4/4: mean 0.75, variance (0.0625 + 0 + 0 + 0.0625) / 4.
    succ, att = [1, 2], [2, 2]
    hand = math.sqrt(0.125 / 4)
    assert exact_cluster_bootstrap_se(succ, att) == pytest.approx(hand, abs=1e-12)
    # 20,000 resamples: the Monte Carlo SE of an SD estimate is ~SE / sqrt(2 n) ~ 0.5 %.
    assert cluster_bootstrap_se(succ, att, 20_000, seed=1) == pytest.approx(hand, rel=0.02)
    assert ratio(np.array(succ), np.array(att)) == 0.75


def test_unequal_cluster_sizes_weight_by_attempts():
    # Three clusters 0/1, 3/3, 1/4 (sizes differ: a resample is a ratio of sums, not a mean of
    # ratios). All 27 resamples enumerated by hand in the test's own loop, independent of the module.
    s, a = np.array([0, 3, 1.0]), np.array([1, 3, 4.0])
    vals = [s[[i, j, k]].sum() / a[[i, j, k]].sum() for i in range(3) for j in range(3) for k in range(3)]
    hand = float(np.std(vals))
    assert exact_cluster_bootstrap_se(s, a) == pytest.approx(hand, abs=1e-12)
    assert cluster_bootstrap_se(s, a, 20_000, seed=0) == pytest.approx(hand, rel=0.02)


def test_degenerate_cases():
    assert math.isnan(cluster_bootstrap_se([3], [4]))  # one cluster: no spread to estimate
    assert cluster_bootstrap_se([2, 4, 1], [2, 4, 1]) == 0.0  # every resample is 100 %
    # A cluster with no attempts (scene where nothing was tried) is allowed; resamples of only such
    # clusters carry no ratio and are dropped.
    assert np.isfinite(cluster_bootstrap_se([0, 1], [0, 2], 2000))
    with pytest.raises(ValueError, match="num, den"):
        cluster_bootstrap_se([1, 2], [1, 2, 3])
