"""Antipodal top-down seed sampler."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from model.pose import approach_angle, check_rotations
from planners import sample_seeds
from planners.seeds import axis_angle_to_matrix, perturb_rotations


def crops_of(pts, centers, n=1024, r=0.1, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for c in centers:
        p = pts[np.linalg.norm(pts - c, axis=1) <= r]
        out.append(p[rng.choice(len(p), n, replace=len(p) < n)])
    return np.stack(out)


@pytest.fixture(scope="module")
def crops(scene):
    pts, _, true = scene
    return crops_of(pts, true), true


def test_axis_angle_matches_scipy():
    w = np.random.default_rng(0).normal(size=(50, 3))
    w[0] = 0.0
    w[1] = [1e-9, 0, 0]
    np.testing.assert_allclose(axis_angle_to_matrix(w), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)


def test_unperturbed_seeds_are_top_down_antipodal_pairs(crops):
    cp, centers = crops
    s = sample_seeds(cp, n=256, noise_deg=0.0, seed=1)
    assert s.rotations.shape == (2, 256, 3, 3) and s.reason is None
    R = s.rotations.reshape(-1, 3, 3)
    check_rotations(R)
    np.testing.assert_allclose(approach_angle(R), 0.0, atol=1e-6)
    np.testing.assert_allclose(R[:, 2, 0], 0.0, atol=1e-9)  # closing axis horizontal
    assert np.all(s.widths <= 0.08 + 1e-9) and np.all(s.widths > 0.004)
    assert np.all(np.linalg.norm(s.translations - centers[:, None], axis=2) <= 0.1)
    # The cylinder (crop 1) is 0.05 m across: antipodal pairs on its side span about that.
    assert abs(np.median(s.widths[1]) - 0.05) < 0.006
    # The box is 0.05 x 0.06: pairs across its faces, not along its 0.08 m height.
    assert 0.045 < np.median(s.widths[0]) < 0.075
    # TCPs lie inside the object's footprint, between the contacts.
    assert np.all(np.abs(s.translations[0, :, 0] - 0.10) <= 0.026 + 0.003)


def test_noise_is_15_deg_per_axis_in_the_local_frame(crops):
    cp, _ = crops
    a = sample_seeds(cp, n=256, noise_deg=0.0, seed=4)
    b = sample_seeds(cp, n=256, noise_deg=15.0, seed=4)
    np.testing.assert_array_equal(a.translations, b.translations)  # same pairs: same rng stream until the noise
    dR = np.einsum("...ji,...jk->...ik", a.rotations, b.rotations).reshape(-1, 3, 3)  # R_a^T R_b, local frame
    w = Rotation.from_matrix(dR).as_rotvec()
    np.testing.assert_allclose(w.std(0), np.deg2rad(15.0), rtol=0.1)
    np.testing.assert_allclose(w.mean(0), 0.0, atol=np.deg2rad(2.0))


def test_perturb_rotations_zero_noise_is_identity():
    R = Rotation.random(5, random_state=0).as_matrix()
    np.testing.assert_array_equal(perturb_rotations(R, 0.0, np.random.default_rng(0)), R)


def test_same_seed_same_seeds_and_other_seed_differs(crops):
    cp, _ = crops
    a, b, c = (sample_seeds(cp, n=64, seed=s) for s in (3, 3, 4))
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.translations, b.translations)
    assert not np.array_equal(a.translations, c.translations)


def test_flat_crop_falls_back_to_top_down_seeds_with_a_reason(scene):
    pts, labels, _ = scene
    table = crops_of(pts[labels == -1], [np.array([0.0, -0.15, 0.0])])
    s = sample_seeds(table, n=32)
    assert s.antipodal_pairs[0] == 0 and "crop(s) [0]" in s.reason
    assert np.all(np.isnan(s.widths)) and s.translations.shape == (1, 32, 3)
    check_rotations(s.rotations[0])


@pytest.mark.parametrize(
    "kwargs, name",
    [({"n": 0}, "n"), ({"noise_deg": -1}, "noise_deg"), ({"up": (0, 0, 0)}, "up"), ({"max_width": 0}, "max_width")],
)
def test_bad_arguments(crops, kwargs, name):
    with pytest.raises(ValueError, match=name):
        sample_seeds(crops[0], **kwargs)


def test_bad_crop_points():
    with pytest.raises(ValueError, match="crop_points"):
        sample_seeds(np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"crop_points\[0\]"):
        sample_seeds([np.full((4, 3), np.nan)])
