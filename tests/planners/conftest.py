"""Synthetic tabletop clouds with known objects, shared by the planner tests."""
from __future__ import annotations

import numpy as np
import pytest


def box_surface(center, size, n, rng) -> np.ndarray:
    """(n, 3) points uniformly on the 5 visible faces (no bottom) of an axis-aligned box."""
    sx, sy, sz = size
    areas = np.array([sx * sy, sx * sz, sx * sz, sy * sz, sy * sz])
    face = rng.choice(5, size=n, p=areas / areas.sum())
    u = rng.uniform(-0.5, 0.5, size=(n, 2))
    p = np.zeros((n, 3))
    top, xn, xp, yn, yp = (face == i for i in range(5))
    p[top] = np.c_[u[top, 0] * sx, u[top, 1] * sy, np.full(top.sum(), sz / 2)]
    p[xn] = np.c_[u[xn, 0] * sx, np.full(xn.sum(), -sy / 2), u[xn, 1] * sz]
    p[xp] = np.c_[u[xp, 0] * sx, np.full(xp.sum(), sy / 2), u[xp, 1] * sz]
    p[yn] = np.c_[np.full(yn.sum(), -sx / 2), u[yn, 0] * sy, u[yn, 1] * sz]
    p[yp] = np.c_[np.full(yp.sum(), sx / 2), u[yp, 0] * sy, u[yp, 1] * sz]
    return p + np.asarray(center)


def cylinder_surface(center, radius, height, n, rng) -> np.ndarray:
    """(n, 3) points on the side and top of an upright cylinder (centre = its middle)."""
    n_top = int(n * radius / (radius + 2 * height))
    a = rng.uniform(0, 2 * np.pi, size=n - n_top)
    side = np.c_[radius * np.cos(a), radius * np.sin(a), rng.uniform(-height / 2, height / 2, size=n - n_top)]
    r = radius * np.sqrt(rng.uniform(0, 1, size=n_top))
    b = rng.uniform(0, 2 * np.pi, size=n_top)
    top = np.c_[r * np.cos(b), r * np.sin(b), np.full(n_top, height / 2)]
    return np.r_[side, top] + np.asarray(center)


def tabletop_scene(seed: int = 0, noise: float = 0.001):
    """Table z = 0 (0.5 m square) + a box and a cylinder.

    Returns (points (N, 3) float32, labels (N,) int: -1 table, 0 box, 1 cylinder,
    true centroids (2, 3) of the object points)."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-0.25, 0.25, size=(12000, 2)), np.zeros(12000)]
    box = box_surface((0.10, 0.0, 0.04), (0.05, 0.06, 0.08), 3000, rng)
    cyl = cylinder_surface((-0.10, 0.05, 0.05), 0.025, 0.10, 3000, rng)
    pts = np.r_[table, box, cyl] + rng.normal(scale=noise, size=(18000, 3))
    labels = np.r_[np.full(12000, -1), np.zeros(3000, int), np.ones(3000, int)]
    return pts.astype(np.float32), labels, np.stack([box.mean(0), cyl.mean(0)])


@pytest.fixture(scope="session")
def scene():
    return tabletop_scene()


@pytest.fixture(scope="session")
def ev():
    """The real EquiGQNet evaluator (shipped weights when present, else seeded random init)."""
    from model import GraspEvaluator

    return GraspEvaluator.load(None, config="equigqnet", seed=0)


@pytest.fixture(scope="session")
def enc(ev, scene):
    pts, _, true = scene
    return ev.encode(pts, true.astype(np.float32))
