"""The shared back-projection (``planners.camera``): OpenCV pinhole, pixel (u, v) at image
coordinates (u, v), depth 0 / NaN / beyond range is no point. numpy only, no simulator."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from planners.camera import backproject, check_box, in_box, project, valid_depth

K = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 239.5], [0.0, 0.0, 1.0]])


def _pose(rng) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rng.normal(size=3)
    return T


def test_backproject_then_project_returns_each_pixel_and_its_depth():
    rng = np.random.default_rng(0)
    T = _pose(rng)
    depth = rng.uniform(0.3, 2.0, size=(48, 64))
    pts, valid = backproject(depth, K, T)
    assert valid.all() and pts.shape == (48 * 64, 3)
    uv, z = project(pts, K, T)
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.c_[u, v], atol=1e-9)  # integer pixel = image coordinate, no +0.5
    np.testing.assert_allclose(z, depth[v, u], rtol=1e-12)


def test_principal_point_lies_on_the_optical_axis_and_axes_are_opencv():
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.3)
    depth = np.zeros((480, 640))
    K2 = np.array([[500.0, 0, 300.0], [0, 500.0, 200.0], [0, 0, 1]])
    depth[200, 300] = 1.0  # the principal point
    depth[200, 400] = 1.0  # 100 px right of it
    depth[300, 300] = 2.0  # 100 px below it
    pts, valid = backproject(depth, K2, T)
    assert valid.sum() == 3
    # row-major order: (200, 300), (200, 400), (300, 300); x right, y down, z forward
    np.testing.assert_allclose(pts, [[0.1, 0.2, 1.3], [0.3, 0.2, 1.3], [0.1, 0.6, 2.3]], atol=1e-12)


def test_no_return_and_out_of_range_pixels_give_no_point():
    depth = np.full((4, 5), 1.0, np.float32)
    depth[0, 0], depth[1, 1], depth[2, 2], depth[3, 3], depth[0, 4] = 0.0, np.nan, np.inf, -1.0, 3.0
    ok = valid_depth(depth, max_range=2.0)
    assert ok.sum() == 20 - 5
    pts, valid = backproject(depth, K, np.eye(4), max_range=2.0)
    assert np.array_equal(valid, ok) and len(pts) == 15 and np.isfinite(pts).all()
    assert valid_depth(depth)[0, 4]  # no max_range: any finite positive depth


@pytest.mark.parametrize("kw, name", [
    ({"depth": np.ones(5)}, "depth"),
    ({"depth": np.ones((3, 3), np.int32)}, "depth"),
    ({"K": np.eye(2)}, "K"),
    ({"K": np.diag([-1.0, 1.0, 1.0])}, "K"),
    ({"T_world_camera": np.diag([1.0, 1.0, 2.0, 1.0])}, "T_world_camera"),
    ({"T_world_camera": np.diag([1.0, 1.0, -1.0, 1.0])}, "T_world_camera"),
    ({"max_range": 0.0}, "max_range"),
])
def test_bad_arguments_name_themselves(kw, name):
    args = {"depth": np.ones((3, 3)), "K": K, "T_world_camera": np.eye(4), **kw}
    with pytest.raises(ValueError, match=name):
        backproject(**args)


def test_workspace_box_is_closed_and_checked():
    box = (-1.0, -1.0, 0.0, 1.0, 1.0, 0.5)
    p = np.array([[1.0, 0.0, 0.5], [1.0001, 0.0, 0.1], [0.0, 0.0, -0.01]])
    assert in_box(p, box).tolist() == [True, False, False]
    for bad in ((0, 0, 0, 1, 1), (0, 0, 0, 0, 1, 1), (0, 0, np.nan, 1, 1, 1)):
        with pytest.raises(ValueError, match="workspace"):
            check_box(bad)


def test_module_is_numpy_only():
    """The service will import it for depth frames: it must not pull in the simulator or torch."""
    code = ("import sys, planners.camera; "
            "print([m for m in sys.modules if m.split('.')[0] in ('sim', 'pybullet', 'torch', 'open3d')])")
    r = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "[]", r.stdout + r.stderr
