"""Crop centres from labels, explicit centres, and the planner's own plane removal + clustering."""
from __future__ import annotations

import numpy as np
import pytest

from model.pose import quat_to_matrix
from planners import find_crop_centers
from planners.crops import fit_table_plane


def test_labels_give_one_crop_per_instance_at_its_centroid(scene):
    pts, labels, true = scene
    cc = find_crop_centers(pts, labels=labels)
    assert cc.source == "labels" and cc.reason is None
    np.testing.assert_allclose(cc.centers, true, atol=2e-3)  # 1 mm point noise on 3,000 points
    np.testing.assert_array_equal(cc.sizes, [3000, 3000])


def test_clusters_find_both_objects_largest_first(scene):
    pts, _, true = scene
    cc = find_crop_centers(pts)
    assert cc.source == "clusters" and len(cc) == 2, cc.reason
    # Voxelised centroids of what lies above the table band: within 1 cm of the true ones.
    d = np.linalg.norm(cc.centers[:, None] - true[None], axis=2)
    assert d.min(1).max() < 0.01
    assert cc.sizes[0] >= cc.sizes[1]
    assert {"plane", "cluster", "total"} <= set(cc.timings)


def test_clusters_follow_a_tilted_up_vector(scene):
    pts, _, true = scene
    R = quat_to_matrix([0.3, -0.2, 0.1, 0.9])[0]
    cc = find_crop_centers(pts @ R.T, up=R @ [0, 0, 1])
    assert len(cc) == 2, cc.reason
    d = np.linalg.norm(cc.centers[:, None] - (true @ R.T)[None], axis=2)
    assert d.min(1).max() < 0.01


def test_wrong_up_finds_no_table(scene):
    # Scene turned on its side (table normal = +x) but planned with up = +z: the table is a wall,
    # no plane perpendicular to up holds enough points, and the result says so.
    pts, _, _ = scene
    R = np.array([[0, 0, 1.0], [0, 1, 0], [-1, 0, 0]])  # z -> x
    wrong = find_crop_centers(pts @ R.T)
    assert wrong.reason is not None and "no table plane" in wrong.reason
    right = find_crop_centers(pts @ R.T, up=R @ [0, 0, 1])
    assert len(right) == 2 and right.reason is None


def test_table_plane_fit_is_seeded_and_horizontal(scene):
    pts, labels, _ = scene
    a = fit_table_plane(pts.astype(np.float64), np.array([0, 0, 1.0]), np.random.default_rng(3))
    b = fit_table_plane(pts.astype(np.float64), np.array([0, 0, 1.0]), np.random.default_rng(3))
    assert a is not None and np.array_equal(a[2], b[2])
    n, d, inl = a
    assert n[2] > np.cos(np.deg2rad(1.0)) and abs(d) < 2e-3
    assert inl[labels == -1].mean() > 0.99 and inl[labels >= 0].mean() < 0.1


def test_explicit_centers_win_over_labels(scene):
    pts, labels, _ = scene
    cc = find_crop_centers(pts, labels=labels, centers=[[0.0, 0.0, 0.05]])
    assert cc.source == "explicit"
    np.testing.assert_allclose(cc.centers, [[0.0, 0.0, 0.05]])


def test_max_crops_keeps_the_largest_instances(scene):
    pts, labels, _ = scene
    labels = labels.copy()
    labels[:200] = 7  # a small third "instance" carved out of the table
    cc = find_crop_centers(pts, labels=labels, max_crops=2)
    np.testing.assert_array_equal(cc.sizes, [3000, 3000])
    assert "max_crops=2" in cc.reason


@pytest.mark.parametrize(
    "kwargs, why",
    [
        ({"table_only": True}, "no points above the table plane"),
        ({"labels_all_background": True}, "background"),
        ({"empty": True}, "empty"),
        ({"centers": np.zeros((0, 3))}, "empty"),
    ],
)
def test_nothing_found_is_an_empty_result_with_a_reason(scene, kwargs, why):
    pts, labels, _ = scene
    if kwargs.pop("table_only", False):
        cc = find_crop_centers(pts[labels == -1])
    elif kwargs.pop("labels_all_background", False):
        cc = find_crop_centers(pts, labels=np.full(len(pts), -1))
    elif kwargs.pop("empty", False):
        cc = find_crop_centers(np.zeros((0, 3)))
    else:
        cc = find_crop_centers(pts, **kwargs)
    assert cc.centers.shape == (0, 3) and why in cc.reason


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"up": (0, 0, 0)}, "up"),
        ({"labels": np.zeros(5, int)}, "labels"),
        ({"labels": np.full(18000, 0.5)}, "labels"),
        ({"max_crops": 0}, "max_crops"),
        ({"centers": np.zeros((17, 3))}, "centers"),
        ({"centers": [[0, 0, np.nan]]}, "centers"),
        ({"crop_radius": -0.1}, "crop_radius"),
    ],
)
def test_bad_arguments_raise_naming_the_argument(scene, kwargs, name):
    pts, _, _ = scene
    with pytest.raises(ValueError, match=name):
        find_crop_centers(pts, **kwargs)


def test_nan_points_rejected(scene):
    pts = scene[0].copy()
    pts[5, 1] = np.nan
    with pytest.raises(ValueError, match="points"):
        find_crop_centers(pts)
