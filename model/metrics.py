"""Validation metrics of the paper's Table III (numpy only).

Ground-truth robustness is binarised at 0.5 (``y = q_gt >= 0.5``). Accuracy additionally
thresholds the predicted score at 0.5; AP and AUROC use the continuous score. Definitions follow
scikit-learn so that numbers are comparable with the paper's:

* ``average_precision``: ``sum_n (R_n - R_{n-1}) P_n`` over the distinct score thresholds
  (step-wise, no interpolation), as ``sklearn.metrics.average_precision_score``;
* ``roc_auc``: trapezoidal area under the ROC curve over distinct thresholds, which equals the
  Mann-Whitney probability ``P(s+ > s-) + 0.5 P(s+ = s-)``, as ``sklearn.metrics.roc_auc_score``.

Both are undefined (NaN) when only one class is present.
"""
from __future__ import annotations

import numpy as np

__all__ = ["binarize", "accuracy", "average_precision", "roc_auc", "collision_accuracy", "table_iii", "TABLE_KEYS"]

#: the columns of :func:`table_iii`, in print order.
TABLE_KEYS = ("acc", "ap", "auroc", "coll_acc", "n", "pos_rate")


def _as_1d(name: str, a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: contains NaN or inf")
    return a


def binarize(q_gt, threshold: float = 0.5) -> np.ndarray:
    """Robustness in [0, 1] -> bool labels ``q >= threshold`` (robustness exactly 0.5 is positive)."""
    return _as_1d("q_gt", q_gt) >= threshold


def _pair(y, s) -> tuple[np.ndarray, np.ndarray]:
    y = _as_1d("y", y) > 0.5
    s = _as_1d("score", s)
    if len(y) != len(s):
        raise ValueError(f"score: expected {len(y)} values (one per label), got {len(s)}")
    return y, s


def accuracy(y, score, threshold: float = 0.5) -> float:
    """Fraction of ``(score >= threshold) == y``."""
    y, s = _pair(y, score)
    return float(np.mean((s >= threshold) == y)) if len(y) else float("nan")


def _curve(y: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative true / false positives at every distinct threshold, highest score first
    (ties form one step, as in sklearn's ``_binary_clf_curve``)."""
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each run of equal scores
    tps = np.cumsum(y)[last].astype(np.float64)
    fps = (last + 1) - tps
    return tps, fps


def average_precision(y, score) -> float:
    y, s = _pair(y, score)
    n_pos = y.sum()
    if n_pos == 0 or n_pos == len(y):
        return float("nan")
    tps, fps = _curve(y, s)
    precision = tps / (tps + fps)
    recall = tps / n_pos
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def roc_auc(y, score) -> float:
    y, s = _pair(y, score)
    n_pos, n_neg = y.sum(), (~y).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    tps, fps = _curve(y, s)
    tpr = np.r_[0.0, tps / n_pos]
    fpr = np.r_[0.0, fps / n_neg]
    return float(np.trapezoid(tpr, fpr))


def collision_accuracy(c_gt, c_pred, threshold: float = 0.5) -> float:
    """Fraction of grasps whose collision probability thresholded at 0.5 matches the label."""
    return accuracy(_as_1d("c_gt", c_gt) > 0.5, c_pred, threshold)


def table_iii(q_pred, q_gt, c_pred=None, c_gt=None) -> dict:
    """Acc./AP/AUROC of the predicted robustness ``q_pred`` against ``q_gt`` binarised at 0.5,
    plus collision accuracy when both collision arrays are given. Fractions in [0, 1]."""
    y = binarize(q_gt)
    out = {"acc": accuracy(y, q_pred), "ap": average_precision(y, q_pred), "auroc": roc_auc(y, q_pred),
           "coll_acc": float("nan"), "n": int(len(y)), "pos_rate": float(y.mean()) if len(y) else float("nan")}
    if c_pred is not None and c_gt is not None:
        out["coll_acc"] = collision_accuracy(c_gt, c_pred)
    return out
