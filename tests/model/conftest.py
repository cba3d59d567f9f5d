import numpy as np
import pytest
import torch


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def shape_cloud(n: int, rng: np.random.Generator) -> np.ndarray:
    """A mug-like test surface (cylinder wall + bottom), ~0.08 m tall, centred at the origin."""
    u = rng.uniform(size=n)
    th = rng.uniform(0, 2 * np.pi, n)
    wall = u < 0.8
    r = np.where(wall, 0.04, rng.uniform(0, 0.04, n) ** 0.5 * 0.2)
    z = np.where(wall, rng.uniform(-0.04, 0.04, n), -0.04)
    pts = np.stack([r * np.cos(th), r * np.sin(th), z], 1)
    pts[:, 0] += 0.01 * np.sin(3 * th)  # break the cylinder's symmetry
    return pts.astype(np.float32)


@pytest.fixture
def cloud():
    return shape_cloud(6000, np.random.default_rng(1))
