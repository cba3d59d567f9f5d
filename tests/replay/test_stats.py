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


def test_paired_difference_by_hand_and_smaller_than_unpaired():
    from clients.replay.stats import paired_difference

    # two clusters: a = (1/1, 0/1), b = (1/1, 1/1). The 4 equally likely resamples give
    # differences 0, -1, -0.5, -0.5: mean -0.5, population SD sqrt(0.125)
    d, se = paired_difference([1, 0], [1, 1], [1, 1], [1, 1])
    assert d == -0.5 and se == pytest.approx(0.125 ** 0.5, abs=0.01)
    d, se = paired_difference([3, 1, 2], [4, 4, 4], [3, 1, 2], [4, 4, 4])
    assert d == 0 and se == 0  # same outcomes: no difference in any resample
    # b = a + one success on every cluster, clusters very unequal: pairing removes the shared spread
    rng = np.random.default_rng(0)
    den = rng.integers(4, 6, size=30).astype(float)
    num_a = np.where(np.arange(30) < 15, 0, den - 1)
    num_b = num_a + 1
    d, se = paired_difference(num_b, den, num_a, den)
    unpaired = np.hypot(cluster_bootstrap_se(num_a, den), cluster_bootstrap_se(num_b, den))
    assert d == pytest.approx(30 / den.sum()) and se < 0.2 * unpaired
    with pytest.raises(ValueError, match="same clusters"):
        paired_difference([1, 0], [1, 1], [1], [1])
