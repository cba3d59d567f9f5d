"""GSR, DR and their cluster-bootstrap standard errors (paper: 20,000 resamples; objects are the
clusters in the isolated setting, scenes in the cluttered one).

Both rates are ratios of sums (GSR = successes / attempts, DR = removed / initial objects), so a
resample draws whole clusters with replacement and recomputes the ratio of the resampled sums;
the standard error is the standard deviation of those ratios. Resampling attempts one by one
would pretend that two grasps on the same object are independent, which they are not.
"""
from __future__ import annotations

import itertools
import math

import numpy as np

__all__ = ["ratio", "cluster_bootstrap_se", "exact_cluster_bootstrap_se", "paired_difference", "N_RESAMPLES"]

N_RESAMPLES = 20_000


def ratio(num: np.ndarray, den: np.ndarray) -> float:
    d = float(np.sum(den))
    return float(np.sum(num)) / d if d > 0 else float("nan")


def cluster_bootstrap_se(num, den, n_resamples: int = N_RESAMPLES, seed: int | None = 0) -> float:
    """SE of ``sum(num) / sum(den)`` under resampling of clusters (one entry of ``num``/``den`` per
    cluster, e.g. successes and attempts per object). Resamples whose denominator is 0 are
    dropped (a scene with no attempt carries no GSR information). NaN with fewer than 2 clusters."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    if num.shape != den.shape or num.ndim != 1:
        raise ValueError(f"num, den: expected two (K,) arrays, got {num.shape} and {den.shape}")
    if n_resamples < 2:
        raise ValueError(f"n_resamples: expected >= 2, got {n_resamples}")
    k = len(num)
    if k < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    # Chunked: 20,000 x K indices at once would be large for thousands of clusters.
    ratios = []
    for start in range(0, n_resamples, 2000):
        idx = rng.integers(0, k, size=(min(2000, n_resamples - start), k))
        n, d = num[idx].sum(axis=1), den[idx].sum(axis=1)
        ok = d > 0
        ratios.append(n[ok] / d[ok])
    r = np.concatenate(ratios)
    return float(np.std(r, ddof=1)) if len(r) > 1 else float("nan")


def exact_cluster_bootstrap_se(num, den) -> float:
    """The bootstrap SE with every one of the K^K equally likely resamples enumerated (the limit the
    Monte Carlo estimate converges to; population standard deviation). For K <= 7: a check."""
    num, den = np.asarray(num, dtype=np.float64), np.asarray(den, dtype=np.float64)
    k = len(num)
    if not 2 <= k <= 7:
        raise ValueError(f"num: exact enumeration needs 2..7 clusters, got {k}")
    vals = []
    for idx in itertools.product(range(k), repeat=k):
        d = den[list(idx)].sum()
        if d > 0:
            vals.append(num[list(idx)].sum() / d)
    v = np.asarray(vals)
    return float(math.sqrt(np.mean((v - v.mean()) ** 2)))


def paired_difference(num_a, den_a, num_b, den_b, n_resamples: int = N_RESAMPLES,
                      seed: int | None = 0) -> tuple[float, float]:
    """``GSR_a - GSR_b`` and its paired cluster-bootstrap SE: the same K clusters (objects or
    scenes, in the same order) were played by both evaluators, so one resample draws cluster
    indices once and recomputes both ratios on them -- the scene-to-scene variation both share
    cancels, which an SE from two independent bootstraps would count twice. Resamples where either
    denominator is 0 are dropped."""
    arrs = [np.asarray(x, dtype=np.float64) for x in (num_a, den_a, num_b, den_b)]
    if len({a.shape for a in arrs}) != 1 or arrs[0].ndim != 1:
        raise ValueError(f"num_a, den_a, num_b, den_b: expected four (K,) arrays for the same clusters, "
                         f"got {[a.shape for a in arrs]}")
    if n_resamples < 2:
        raise ValueError(f"n_resamples: expected >= 2, got {n_resamples}")
    na, da, nb, db = arrs
    diff = ratio(na, da) - ratio(nb, db)
    k = len(na)
    if k < 2:
        return diff, float("nan")
    rng = np.random.default_rng(seed)
    out = []
    for start in range(0, n_resamples, 2000):
        idx = rng.integers(0, k, size=(min(2000, n_resamples - start), k))
        sa, sb = da[idx].sum(1), db[idx].sum(1)
        ok = (sa > 0) & (sb > 0)
        out.append(na[idx].sum(1)[ok] / sa[ok] - nb[idx].sum(1)[ok] / sb[ok])
    r = np.concatenate(out)
    return diff, (float(np.std(r, ddof=1)) if len(r) > 1 else float("nan"))
