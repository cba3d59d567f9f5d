"""Reusable equivariance check: ``f(X R^T) == f(X) R^T`` for vector features stored as rows."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from model.pose import random_rotations


def _as_list(y):
    return list(y) if isinstance(y, (list, tuple)) else [y]


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


def equivariance_error(f: Callable, X: torch.Tensor, n_rotations: int = 3, seed: int = 0) -> float:
    """Largest relative error ``|f(X R^T) - f(X) R^T| / |f(X) R^T|`` over random rotations and
    over every output tensor of ``f``. X (..., 3); outputs (..., 3)."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    with torch.no_grad():
        base = _as_list(f(X))
        for R in random_rotations(n_rotations, rng):
            Rt = torch.as_tensor(R, dtype=X.dtype).T
            rotated = _as_list(f(X @ Rt))
            for y, y_rot in zip(base, rotated):
                worst = max(worst, relative_error(y_rot, y @ Rt))
    return worst


def assert_equivariant(f: Callable, X: torch.Tensor, tol: float = 1e-4, **kw) -> float:
    err = equivariance_error(f, X, **kw)
    assert err < tol, f"equivariance error {err:.2e} >= {tol:.0e}"
    return err
