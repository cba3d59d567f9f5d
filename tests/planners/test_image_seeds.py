"""The single-view antipodal sampler (planners/image_seeds.py) against the 3-D normal-pair one."""
from __future__ import annotations

import numpy as np
import pytest

from planners.image_seeds import DEPTH_RANGE, sample_image_seeds
from planners.scene import observe_scene
from planners.seeds import draw_seeds, sample_seeds

TABLE = [0.0, 0.0, 1.0, 0.0]


def seen_box(size=(0.04, 0.06, 0.05), center=(0.0, 0.0), tilt_deg=20.0, spacing=0.0035, label=0):
    """What a camera tilted ``tilt_deg`` off vertical, looking along +x, sees of a box on the table:
    the top face and the face turned towards it (-x); the far faces are hidden."""
    sx, sy, sz = size
    g = lambda a, b: np.arange(a, b + 1e-9, spacing)
    X, Y = np.meshgrid(g(-sx / 2, sx / 2), g(-sy / 2, sy / 2))
    top = np.c_[X.ravel(), Y.ravel(), np.full(X.size, sz)]
    view = np.array([np.sin(np.deg2rad(tilt_deg)), 0.0, -np.cos(np.deg2rad(tilt_deg))])
    faces = [top]
    for normal, pts in (((-1, 0, 0), None), ((1, 0, 0), None), ((0, -1, 0), None), ((0, 1, 0), None)):
        if np.dot(normal, view) >= -1e-9:  # facing away from the camera, or grazing: not seen
            continue
        a, b = np.meshgrid(g(-sy / 2, sy / 2) if normal[0] else g(-sx / 2, sx / 2), g(0, sz))
        if normal[0]:
            faces.append(np.c_[np.full(a.size, normal[0] * sx / 2), a.ravel(), b.ravel()])
        else:
            faces.append(np.c_[a.ravel(), np.full(a.size, normal[1] * sy / 2), b.ravel()])
    p = np.vstack(faces) + [center[0], center[1], 0.0]
    return p.astype(np.float32), np.full(len(p), label)


def test_finds_pairs_on_a_box_seen_20_deg_off_vertical_where_normal_pairs_find_none():
    pts, lab = seen_box()
    assert len(np.unique(np.round(pts[:, 0], 4))) > 3  # top + the near side only
    old = sample_seeds([pts], n=64, seed=0)
    assert old.antipodal_pairs[0] == 0 and old.reason is not None
    scene = observe_scene(pts, lab, plane=TABLE)
    new = sample_image_seeds(scene, np.array([[0.0, 0.0, 0.03]]), crop_radius=0.1, n=64, noise_deg=0.0, seed=0)
    assert new.antipodal_pairs[0] > 50 and new.reason is None
    # closing across one of the box's two widths (4 or 6 cm), approach straight down
    x = new.rotations[0, :, :, 0]
    assert np.all(np.abs(x[:, 2]) < 1e-9)
    across = np.maximum(np.abs(x[:, 0]), np.abs(x[:, 1]))
    # within the friction cone of a box face (atan 0.5 = 26.6 deg), plus the few degrees by which
    # a smoothed outline normal turns at the box's corners and the 3 mm pixel grid quantises the line
    assert np.all(across > np.cos(np.deg2rad(32)))
    assert np.all((new.widths[0] > 0.03) & (new.widths[0] < 0.074))
    np.testing.assert_allclose(new.rotations[0, :, :, 2], np.tile([0, 0, -1.0], (64, 1)), atol=1e-9)


def test_seed_depth_is_drawn_below_the_top_like_the_dataset():
    pts, lab = seen_box(size=(0.04, 0.06, 0.08))
    scene = observe_scene(pts, lab, plane=TABLE)
    sd = sample_image_seeds(scene, np.array([[0.0, 0.0, 0.04]]), crop_radius=0.1, n=256, noise_deg=0.0, seed=1)
    depth = 0.08 - sd.translations[0, :, 2]
    assert depth.min() >= DEPTH_RANGE[0] - 0.004 and depth.max() <= DEPTH_RANGE[1] + 0.004
    assert np.ptp(depth) > 0.02  # drawn over the range, not fixed
    # TCPs lie inside the box's footprint (between the contacts), not on its edge
    assert np.all(np.abs(sd.translations[0, :, 0]) <= 0.021) and np.all(np.abs(sd.translations[0, :, 1]) <= 0.031)


def test_flat_objects_keep_the_fingertips_above_the_table():
    pts, lab = seen_box(size=(0.03, 0.05, 0.015))
    scene = observe_scene(pts, lab, plane=TABLE)
    sd = sample_image_seeds(scene, np.array([[0.0, 0.0, 0.01]]), crop_radius=0.1, n=128, noise_deg=0.0, seed=2,
                            clearance=0.005)
    assert sd.antipodal_pairs[0] > 0
    assert sd.translations[0, :, 2].min() >= 0.005 + 0.002 - 1e-9


def test_pairs_stay_within_one_instance():
    a, la = seen_box(size=(0.03, 0.03, 0.05), center=(-0.016, 0.0), label=3)
    b, lb = seen_box(size=(0.03, 0.03, 0.05), center=(0.016, 0.0), label=4)
    pts, lab = np.vstack([a, b]), np.r_[la, lb]
    scene = observe_scene(pts, lab, plane=TABLE)
    centres = np.array([[-0.016, 0.0, 0.03], [0.016, 0.0, 0.03]])
    sd = sample_image_seeds(scene, centres, crop_radius=0.1, instances=np.array([3, 4]), n=128, noise_deg=0.0, seed=3)
    assert (sd.antipodal_pairs > 0).all()
    # every seed of crop k has its TCP over its own box (the two touch: 2 mm gap)
    assert np.all(sd.translations[0, :, 0] < -0.0005) and np.all(sd.translations[1, :, 0] > 0.0005)
    assert np.all(sd.widths <= 0.045)  # at most one box's diagonal (0.042), never both boxes (0.062)


def test_a_crop_without_pairs_still_gets_seeds_and_says_so():
    pts, lab = seen_box(size=(0.15, 0.15, 0.03))  # wider than the hand on every side
    scene = observe_scene(pts, lab, plane=TABLE)
    sd = sample_image_seeds(scene, np.array([[0.0, 0.0, 0.02]]), crop_radius=0.1, n=32, seed=4)
    assert sd.antipodal_pairs[0] == 0 and sd.rotations.shape == (1, 32, 3, 3)
    assert "crop 0" in sd.reason and "opening" in sd.reason
    assert np.all(np.isfinite(sd.translations))


def test_draw_seeds_selects_the_sampler_and_rejects_unknown_names():
    pts, lab = seen_box()
    scene = observe_scene(pts, lab, plane=TABLE)
    c = np.array([[0.0, 0.0, 0.03]])
    rng = np.random.default_rng(0)
    img = draw_seeds("image_antipodal", crop_points=[pts], centers=c, scene=scene, n=16, rng=rng)
    old = draw_seeds("normal_pairs", crop_points=[pts], centers=c, scene=scene, n=16, rng=rng)
    assert img.antipodal_pairs[0] > 0 and old.antipodal_pairs[0] == 0
    with pytest.raises(ValueError, match="sampler"):
        draw_seeds("magic", crop_points=[pts], centers=c, n=16, rng=rng)


def test_same_seed_same_seeds():
    pts, lab = seen_box()
    scene = observe_scene(pts, lab, plane=TABLE)
    c = np.array([[0.0, 0.0, 0.03]])
    a = sample_image_seeds(scene, c, crop_radius=0.1, n=32, seed=7)
    b = sample_image_seeds(scene, c, crop_radius=0.1, n=32, seed=7)
    np.testing.assert_array_equal(a.rotations, b.rotations)
    np.testing.assert_array_equal(a.translations, b.translations)
