"""``bench.pool_coverage``: the K-th distance and the share of kept points inside the box."""
from __future__ import annotations

import numpy as np
import pytest

from bench.pool_coverage import pool_coverage


def test_points_along_the_closing_axis_favour_the_hand_metric():
    # identity grasp at the origin, points at the closing-region centre's height (z = -25 mm):
    # 8 on the closing axis (x = +-10, 20, 30, 45 mm: all inside the box, |x| <= 55 mm) and 8 across
    # it (y = +-20, 26, 32, 35 mm: only +-20 inside, |y| <= 25 mm)
    xs, ys = np.array([0.01, 0.02, 0.03, 0.045]), np.array([0.02, 0.026, 0.032, 0.035])
    line = lambda v, axis: np.concatenate([np.insert(np.zeros((4, 2)), axis, s * v, 1) for s in (1, -1)])  # noqa: E731
    pts = np.concatenate([line(xs, 0), line(ys, 1)])
    pts[:, 2] = -0.025
    pts, eye, zero = pts[None].astype(np.float32), np.eye(3)[None], np.zeros((1, 3))
    box = (0.055, 0.025, -0.07, 0.01)
    r = pool_coverage(pts, eye, zero, 8, box)
    # "sphere": x 10, 20 and y 20, 26 mm (both sides): y 26 is outside; "hand": x 10, 20, 30 and y 20
    assert r["kth_distance"][0] == pytest.approx(0.026)
    assert r["in_box_sphere"][0] == pytest.approx(0.75) and r["in_box_hand"][0] == pytest.approx(1.0)
    r = pool_coverage(pts, eye, zero, 10, box)  # sphere adds x 30; hand adds x 45 before y 26
    assert r["kth_distance"][0] == pytest.approx(0.030)
    assert r["in_box_sphere"][0] == pytest.approx(0.8) and r["in_box_hand"][0] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="k: expected 1 to 16"):
        pool_coverage(pts, eye, zero, 17, box)
