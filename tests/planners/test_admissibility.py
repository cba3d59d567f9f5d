"""Scene tests of planners/admissibility.py on hand-built scenes with known answers."""
from __future__ import annotations

import numpy as np
import pytest

from planners import hand
from planners.admissibility import AdmissibilityParams, check_admissibility, count_reasons, pose_masks
from planners.scene import observe_scene
from planners.seeds import top_down_frames

UP = np.array([0.0, 0.0, 1.0])
TABLE = [0.0, 0.0, 1.0, 0.0]


def box_points(size=(0.04, 0.06, 0.05), center=(0.0, 0.0), spacing=0.003, label=0) -> tuple[np.ndarray, np.ndarray]:
    """Points on the five faces of a box standing on z = 0 (the bottom is on the table)."""
    sx, sy, sz = size
    g = lambda a, b: np.arange(a, b + 1e-9, spacing)
    X, Y = np.meshgrid(g(-sx / 2, sx / 2), g(-sy / 2, sy / 2))
    top = np.c_[X.ravel(), Y.ravel(), np.full(X.size, sz)]
    Y2, Z = np.meshgrid(g(-sy / 2, sy / 2), g(0, sz))
    sides_x = [np.c_[np.full(Y2.size, s * sx / 2), Y2.ravel(), Z.ravel()] for s in (-1, 1)]
    X2, Z2 = np.meshgrid(g(-sx / 2, sx / 2), g(0, sz))
    sides_y = [np.c_[X2.ravel(), np.full(X2.size, s * sy / 2), Z2.ravel()] for s in (-1, 1)]
    p = np.vstack([top, *sides_x, *sides_y]) + [center[0], center[1], 0.0]
    return p.astype(np.float32), np.full(len(p), label)


def grasp(x_dir=(1.0, 0.0, 0.0), tcp=(0.0, 0.0, 0.03)) -> tuple[np.ndarray, np.ndarray]:
    R = top_down_frames(np.asarray([x_dir], dtype=np.float64), UP)
    return R, np.asarray([tcp], dtype=np.float64)


@pytest.fixture(scope="module")
def box_scene():
    p, lab = box_points()
    return observe_scene(p, lab, plane=TABLE)


def test_a_good_grasp_across_the_box_is_admissible(box_scene):
    R, t = grasp((1, 0, 0), (0, 0, 0.03))  # closing across the 4 cm side, fingertips 3 cm up, 2 cm deep
    a = check_admissibility(R, t, box_scene)
    assert a.ok[0], (a.table, a.collision_points, a.empty, a.hand_points, a.closing_points)
    assert a.hand_points[0] == 0 and a.closing_points[0] > 50


def test_a_pose_through_the_table_is_rejected(box_scene):
    R, t = grasp((1, 0, 0), (0, 0, 0.002))  # fingertips 2 mm above the table: under the 5 mm clearance
    a = check_admissibility(R, t, box_scene)
    assert a.table[0]
    R, t = grasp((1, 0, 0), (0, 0, -0.01))  # into the table
    assert check_admissibility(R, t, box_scene).table[0]
    # the same low pose with the table test off is not rejected for the table
    assert not check_admissibility(R, t, box_scene, AdmissibilityParams(table=False)).table[0]


def test_the_palm_and_a_tilted_finger_count_for_the_table(box_scene):
    # 30 deg tilt about the approach-perpendicular y axis swings a fingertip corner 0.066 * sin 30 = 33 mm down
    th = np.deg2rad(30)
    Ry = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    R, t = grasp((1, 0, 0), (0, 0, 0.02))
    a = check_admissibility(R @ Ry, t, box_scene, AdmissibilityParams(free_space=False))
    assert a.table[0]
    assert not check_admissibility(R, t, box_scene, AdmissibilityParams(free_space=False)).table[0]


def test_table_clearance_is_the_lowest_hand_corner_for_any_orientation(box_scene):
    """Corner heights n . (t + R c) - d against an explicit loop, for random (non-symmetric) rotations."""
    from model.pose import random_rotations

    rng = np.random.default_rng(11)
    R = random_rotations(200, rng).astype(np.float64)
    t = np.c_[rng.uniform(-0.3, 0.3, (200, 2)), rng.uniform(0.0, 0.3, 200)]
    corners = np.concatenate([hand.box_corners(a, b) for a, b in hand.swept_boxes()])
    low = np.array([min(float(t[i, 2] + (R[i] @ c)[2]) for c in corners) for i in range(200)])
    a = check_admissibility(R, t, box_scene, AdmissibilityParams(free_space=False))
    np.testing.assert_array_equal(a.table, low < 0.005)
    assert 20 < a.table.sum() < 180


def test_a_pose_whose_finger_contains_a_point_is_rejected(box_scene):
    # closing across the 6 cm side with the hand shifted 3 cm: one finger lands on the box top
    R, t = grasp((0, 1, 0), (0, 0.03, 0.03))
    a = check_admissibility(R, t, box_scene)
    assert a.collision_points[0] and a.hand_points[0] > AdmissibilityParams().max_hand_points
    # one or two stray points inside a finger are tolerated (sensor speckle), three are not; they
    # lie 12 mm apart along the finger, so they stay three points in the hand test's 6 mm cloud
    R, t = grasp((1, 0, 0), (0.3, 0.0, 0.03))
    along = np.array([[0.053, 0.0, -0.005 - 0.012 * i] for i in range(3)])
    for n_pts, rejected in ((1, False), (2, False), (3, True)):
        stray = t[0] + along[:n_pts] @ R[0].T
        pts = np.vstack([box_points()[0], stray,
                         # something to close on, so only the finger test can fail
                         box_points(size=(0.02, 0.02, 0.06), center=(0.3, 0.0))[0]])
        sc = observe_scene(pts, plane=TABLE, voxel=0.0)
        assert check_admissibility(R, t, sc).collision_points[0] == rejected, n_pts


def test_a_finger_grazing_a_surface_is_rejected_by_the_margin():
    # a 76 mm box in the 80 mm opening: 2 mm between each pad and the box, a graze in the cell
    p, lab = box_points(size=(0.076, 0.03, 0.05))
    sc = observe_scene(p, lab, plane=TABLE)
    R, t = grasp((1, 0, 0), (0, 0, 0.03))
    grazing = check_admissibility(R, t, sc)
    assert grazing.collision_points[0] and grazing.hand_points[0] > 2
    bare = check_admissibility(R, t, sc, AdmissibilityParams(finger_margin=0.0))
    assert bare.ok[0] and bare.hand_points[0] == 0
    # a 66 mm box (7 mm a side) passes with the default margin
    p, lab = box_points(size=(0.066, 0.03, 0.05))
    assert check_admissibility(R, t, observe_scene(p, lab, plane=TABLE)).ok[0]


def test_the_approach_path_counts(box_scene):
    # a small patch 2 cm behind the palm's back: hit on the way in from the pre-grasp, not at the grasp
    R, t = grasp((1, 0, 0), (0.3, 0.0, 0.03))
    patch = np.array([[0.012 * i, 0.0, hand.PALM_BOX[0][2] - 0.02] for i in range(-2, 3)])
    behind = t[0] + patch @ R[0].T
    pts = np.vstack([box_points(size=(0.02, 0.02, 0.06), center=(0.3, 0.0))[0], behind])
    sc = observe_scene(pts, plane=TABLE, voxel=0.0)
    assert check_admissibility(R, t, sc).collision_points[0]
    assert not check_admissibility(R, t, sc, AdmissibilityParams(pre_grasp=0.0)).collision_points[0]


def test_an_empty_closing_region_is_rejected(box_scene):
    R, t = grasp((1, 0, 0), (0.15, 0.0, 0.03))  # 15 cm beside the box: nothing between the fingers
    a = check_admissibility(R, t, box_scene)
    assert a.empty[0] and a.closing_points[0] == 0 and not a.collision_points[0]
    # fingertips only skimming the top (5 mm deep into the pads... of which min_depth = 10 mm is needed)
    R, t = grasp((1, 0, 0), (0, 0, 0.046))
    assert check_admissibility(R, t, box_scene).empty[0]
    assert not check_admissibility(R, t, box_scene, AdmissibilityParams(min_depth=0.0)).empty[0]


def test_a_grasp_spanning_two_objects_is_rejected():
    a_pts, a_lab = box_points(size=(0.02, 0.02, 0.04), center=(-0.015, 0.0), label=1)
    b_pts, b_lab = box_points(size=(0.02, 0.02, 0.04), center=(0.015, 0.0), label=2)
    sc = observe_scene(np.vstack([a_pts, b_pts]), np.r_[a_lab, b_lab], plane=TABLE)
    R, t = grasp((1, 0, 0), (0, 0, 0.02))  # between the two, closing across both
    adm = check_admissibility(R, t, sc)
    assert adm.two_objects[0]
    # unlabelled, the same cloud is one object to the test
    assert not check_admissibility(R, t, observe_scene(np.vstack([a_pts, b_pts]), plane=TABLE)).two_objects[0]


def test_switches_turn_each_test_off(box_scene):
    R = np.concatenate([grasp((1, 0, 0), (0, 0, -0.01))[0], grasp((0, 1, 0), (0, 0.03, 0.03))[0],
                        grasp((1, 0, 0), (0.15, 0, 0.03))[0]])
    t = np.array([[0, 0, -0.01], [0, 0.03, 0.03], [0.15, 0, 0.03]])
    on = check_admissibility(R, t, box_scene)
    assert on.table[0] and on.collision_points[1] and on.empty[2] and not on.ok.any()
    no_table = check_admissibility(R, t, box_scene, AdmissibilityParams(table=False))
    assert not no_table.table.any() and no_table.collision_points[1] and no_table.empty[2]
    no_free = check_admissibility(R, t, box_scene, AdmissibilityParams(free_space=False))
    assert no_free.table[0] and not (no_free.collision_points.any() or no_free.empty.any())
    off = check_admissibility(R, t, box_scene, AdmissibilityParams(table=False, free_space=False))
    assert off.ok.all()
    assert check_admissibility(R, t, None).ok.all()  # no scene: nothing to test against


def test_reasons_are_counted_by_first_failure(box_scene):
    R = np.concatenate([grasp((1, 0, 0), (0, 0, -0.01))[0], grasp((1, 0, 0), (0.5, 0, 0.03))[0],
                        grasp((1, 0, 0), (0, 0, 0.03))[0]])
    t = np.array([[0, 0, -0.01], [0.5, 0, 0.03], [0, 0, 0.03]])
    m = pose_masks(R, t, np.zeros(3, int), np.zeros((1, 3)), up=UP, max_approach_deg=45, crop_radius=0.1,
                   scene=box_scene)
    assert m["ok"].tolist() == [False, False, True]
    c = count_reasons(m)
    assert c["table"] == 1 and c["outside_crop"] == 1 and sum(c.values()) == 2


@pytest.mark.parametrize("kw, name", [({"clearance": -0.001}, "clearance"), ({"max_hand_points": -1}, "max_hand_points"),
                                      ({"finger_margin": 0.02}, "finger_margin"), ({"finger_margin": -0.001}, "finger_margin"),
                                      ({"min_closing_points": 2.5}, "min_closing_points"), ({"table": 1}, "table"),
                                      ({"min_depth": 0.2}, "min_depth"), ({"pre_grasp": float("nan")}, "pre_grasp")])
def test_bad_parameters_name_the_argument(kw, name):
    with pytest.raises(ValueError, match=name):
        AdmissibilityParams(**kw)


def test_cost_per_thousand_poses_is_small(box_scene):
    """The test must stay cheap next to a network pass (bench/RESULTS.md has the measured figure)."""
    import time

    rng = np.random.default_rng(0)
    yaw = rng.uniform(0, np.pi, 1000)
    R = top_down_frames(np.c_[np.cos(yaw), np.sin(yaw), np.zeros(1000)], UP)
    t = np.c_[rng.normal(0, 0.01, (1000, 2)), rng.uniform(0.01, 0.05, 1000)]
    check_admissibility(R, t, box_scene)
    t0 = time.perf_counter()
    a = check_admissibility(R, t, box_scene)
    dt = time.perf_counter() - t0
    assert len(box_scene.points) > 500 and a.ok.any() and (~a.ok).any()
    assert dt < 2.0, f"{dt:.2f} s for 1,000 poses against {len(box_scene.points)} points"


def test_hand_geometry_matches_conventions():
    assert hand.MAX_OPENING == 0.08 and hand.FINGER_DEPTH == 0.05 and hand.PRE_GRASP_DISTANCE == 0.05
    (l_lo, l_hi), (r_lo, r_hi) = hand.finger_boxes()
    assert l_lo[0] == pytest.approx(0.04) and r_hi[0] == pytest.approx(-0.04)  # pads at +-opening/2
    lo, hi = hand.closing_region()
    assert lo[2] == pytest.approx(-0.05) and hi[2] == 0.0 and hi[0] == pytest.approx(0.04)
    # the palm sits behind the fingers' roots
    assert hand.PALM_BOX[1][2] < 0 and hand.PALM_BOX[1][2] > -hand.FINGER_LENGTH


@pytest.mark.parametrize("margin", [0.0, AdmissibilityParams().finger_margin])
def test_the_culled_test_counts_what_a_brute_force_test_counts(margin):
    """KD-tree culling must not lose a point: compare with transforming every point for every pose."""
    from planners.admissibility import _swept, grown_fingers

    rng = np.random.default_rng(5)
    p1, l1 = box_points(size=(0.05, 0.03, 0.07), center=(0.0, 0.0), label=1)
    p2, l2 = box_points(size=(0.03, 0.03, 0.04), center=(0.05, 0.02), label=2)
    scene = observe_scene(np.vstack([p1, p2]), np.r_[l1, l2], plane=TABLE)
    M = 600
    yaw = rng.uniform(0, np.pi, M)
    from planners.seeds import perturb_rotations

    R = perturb_rotations(top_down_frames(np.c_[np.cos(yaw), np.sin(yaw), np.zeros(M)], UP), np.deg2rad(20), rng)
    t = np.c_[rng.uniform(-0.04, 0.08, (M, 2)), rng.uniform(0.01, 0.08, M)]
    params = AdmissibilityParams(finger_margin=margin)
    a = check_admissibility(R, t, scene, params)
    lo, hi = grown_fingers(*_swept(params.pre_grasp)[:2], params.finger_margin)
    fine, _, _ = scene.cloud(params.clearance)
    coarse, _, _ = scene.cloud(params.clearance, coarse=True)
    c_lo, c_hi = hand.closing_region()
    c_hi = c_hi.copy()
    c_hi[2] = -params.min_depth
    for i in range(M):
        g = (coarse.astype(np.float64) - t[i]) @ R[i]
        in_hand = np.zeros(len(g), bool)
        for b in range(len(lo)):
            in_hand |= np.all((g >= lo[b] - 1e-6) & (g <= hi[b] + 1e-6), axis=1)
        gf = (fine.astype(np.float64) - t[i]) @ R[i]
        in_close = np.all((gf >= c_lo - 1e-6) & (gf <= c_hi + 1e-6), axis=1)
        # float32 inside the test: a point exactly on a face may fall either way. A test runs only
        # for poses that passed the earlier ones (-1: not run; the pose failed before it).
        if a.table[i]:
            assert a.hand_points[i] == -1 and a.closing_points[i] == -1
            continue
        assert abs(a.hand_points[i] - in_hand.sum()) <= 1, i
        if a.collision_points[i]:
            assert a.closing_points[i] == -1
            continue
        assert abs(a.closing_points[i] - in_close.sum()) <= 1, i
    assert (a.hand_points > 0).sum() > 30 and (a.closing_points > 0).sum() > 30  # the poses exercise both


# -- unseen: the fingers stay in space the camera saw --------------------------------------------------

def seen_from(points: np.ndarray, labels: np.ndarray, eye, size=(0.04, 0.06, 0.05)) -> tuple[np.ndarray, np.ndarray]:
    """The faces of ``box_points`` a camera at ``eye`` sees (outward normal towards it): one view."""
    sx, sy, sz = size
    n = np.zeros_like(points)
    n[np.isclose(points[:, 2], sz)] = (0, 0, 1)
    for axis, half in ((0, sx / 2), (1, sy / 2)):
        for s in (-1, 1):
            face = np.isclose(points[:, axis], s * half) & ~np.isclose(points[:, 2], sz)
            n[face] = 0
            n[face, axis] = s
    keep = np.einsum("ij,ij->i", n, np.asarray(eye) - points) > 0
    return points[keep], labels[keep]


LOW_EYE = (0.5, 0.0, 0.15)  # low, on the box's +x side: it hides the space behind the -x face


def test_range_image_says_what_lies_behind_a_surface():
    from planners.scene import range_image

    g = np.arange(-0.1, 0.1, 0.003)
    X, Y = np.meshgrid(g, g)
    floor = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]
    img = range_image(floor, (0.0, 0.0, 1.0), 0.003)
    q = np.array([[0.0, 0.0, -0.02], [0.05, 0.02, -0.01], [0.0, 0.0, 0.02], [0.0, 0.0, -0.002], [0.5, 0.5, -0.02]])
    # 2 cm and 1 cm below the floor: hidden; above it, or within the 3 mm tolerance: seen;
    # outside what the camera saw (no return there): nothing says it is hidden
    assert img.occluded(q, 0.003).tolist() == [True, True, False, False, False]


def test_a_finger_behind_the_box_as_the_camera_saw_it_is_rejected():
    p, lab = seen_from(*box_points(), LOW_EYE)
    sc = observe_scene(p, lab, plane=TABLE, viewpoint=LOW_EYE)
    # closing along x: one finger goes down behind the -x face, which the camera could not see
    R, t = grasp((1, 0, 0), (0, 0, 0.03))
    a = check_admissibility(R, t, sc)
    assert a.unseen[0] and a.unseen_fraction[0] > 0.2 and not a.collision_points[0]
    # closing along y, beside the 6 cm faces: both fingers in space the camera's rays crossed
    R, t = grasp((0, 1, 0), (0, 0, 0.03))
    a = check_admissibility(R, t, sc)
    assert a.ok[0] and a.unseen_fraction[0] == 0.0, (a.unseen_fraction, a.first_failure())
    # the same x-closing grasp seen from straight above: nothing hides the fingers
    eye = (0.0, 0.0, 0.8)
    p2, lab2 = seen_from(*box_points(), eye)
    R, t = grasp((1, 0, 0), (0, 0, 0.03))
    assert check_admissibility(R, t, observe_scene(p2, lab2, plane=TABLE, viewpoint=eye)).ok[0]


def test_unseen_switches_and_needs_a_viewpoint():
    p, lab = seen_from(*box_points(), LOW_EYE)
    R, t = grasp((1, 0, 0), (0, 0, 0.03))
    with_eye = observe_scene(p, lab, plane=TABLE, viewpoint=LOW_EYE)
    assert not check_admissibility(R, t, with_eye, AdmissibilityParams(unseen=False)).unseen[0]
    assert check_admissibility(R, t, with_eye, AdmissibilityParams(max_unseen_fraction=0.99)).ok[0]
    no_eye = check_admissibility(R, t, observe_scene(p, lab, plane=TABLE))
    assert no_eye.ok[0] and no_eye.unseen_fraction[0] == -1.0  # not run: the scene cannot tell
    m = pose_masks(R, t, np.zeros(1, int), np.zeros((1, 3)), up=UP, max_approach_deg=45, crop_radius=0.1,
                   scene=with_eye)
    assert count_reasons(m)["unseen"] == 1 and not m["ok"][0]


def test_unseen_approach_tests_the_fingers_along_the_whole_approach():
    """A shelf at 10 cm seen from above hides the space under it. A horizontal grasp whose fingers
    end just beside the shelf is seen at the grasp, but its 5 cm approach runs under it: only
    ``unseen_approach`` rejects it, as unseen (at the grasp only, the pose goes on to the next test)."""
    g = np.arange(-0.1, 0.0, 0.003)
    X, Y = np.meshgrid(g, np.arange(-0.1, 0.1, 0.003))
    shelf = np.c_[X.ravel(), Y.ravel(), np.full(X.size, 0.10)]
    sc = observe_scene(shelf, np.zeros(len(shelf), int), plane=TABLE, viewpoint=(0.0, 0.0, 0.8))
    # approach +x (hand z), closing along y (hand x), TCP 6 cm beyond the shelf's edge
    R = np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    assert np.isclose(np.linalg.det(R[0]), 1.0)
    t = np.array([[0.06, 0.0, 0.05]])
    at_grasp = check_admissibility(R, t, sc)
    swept = check_admissibility(R, t, sc, AdmissibilityParams(unseen_approach=True))
    assert at_grasp.unseen_fraction[0] == 0.0 and at_grasp.first_failure() == ["empty"]  # nothing to close on
    # the finger's sweep reaches 5.2 cm under the shelf of its 10.4 cm: about half its samples
    assert 0.4 < swept.unseen_fraction[0] < 0.6 and swept.first_failure() == ["unseen"]
    # moved 6 cm further from the shelf, the sweep stays in the open: both pass the test
    t2 = t + [0.06, 0.0, 0.0]
    assert check_admissibility(R, t2, sc, AdmissibilityParams(unseen_approach=True)).unseen_fraction[0] == 0.0


def test_unseen_dilation_keeps_the_fingers_off_a_silhouette_seen_edge_on():
    """A 7 cm box on a table seen from straight above: its sides are edge-on, only the top and the
    table are observed. Fingers 5 mm outside the sides (past the 4 mm margin) look into seen space;
    with the surfaces grown by one pixel (about a voxel) they lie behind the top's range and are
    unseen. 10 mm outside, one pixel does not reach them."""
    from planners.scene import dilate_occluders

    eye = (0.0, 0.0, 0.8)
    g = np.arange(-0.15, 0.15, 0.003)
    X, Y = np.meshgrid(g, g)
    floor = np.c_[X.ravel(), Y.ravel(), np.zeros(X.size)]

    def scene(half_x):
        size = (2 * half_x, 0.06, 0.05)
        p, lab = seen_from(*box_points(size=size), eye, size=size)
        fl = floor[~((np.abs(floor[:, 0]) <= half_x) & (np.abs(floor[:, 1]) <= 0.03))]
        return observe_scene(np.vstack([p, fl]), np.r_[lab, np.full(len(fl), -1)], plane=TABLE, viewpoint=eye)

    R, t = grasp((1, 0, 0), (0.0, 0.0, 0.012))  # fingertips 12 mm above the table, pads at x = +-40 mm
    near, far = scene(0.035), scene(0.030)
    assert check_admissibility(R, t, near).ok[0] and check_admissibility(R, t, far).ok[0]
    grown = check_admissibility(R, t, near, AdmissibilityParams(unseen_dilation_px=1))
    assert grown.first_failure() == ["unseen"] and 0.05 < grown.unseen_fraction[0] < 0.3
    assert check_admissibility(R, t, far, AdmissibilityParams(unseen_dilation_px=1)).ok[0]
    # the filter itself: a lone return spreads to its 3 x 3 block at its own range, and no further
    img = near.range_image()
    one = type(img)(img.origin, img.R, img.f, img.c, np.full((7, 7), np.inf, np.float32))
    one.ranges[3, 3] = 0.5
    d = dilate_occluders(one, 1).ranges
    assert np.all(d[2:5, 2:5] == 0.5) and np.isinf(d).sum() == 49 - 9
    assert dilate_occluders(one, 0) is one
    with pytest.raises(ValueError, match="pixels"):
        dilate_occluders(one, -1)


@pytest.mark.parametrize("kw, name", [({"max_unseen_fraction": 1.5}, "max_unseen_fraction"),
                                      ({"max_unseen_fraction": float("nan")}, "max_unseen_fraction"),
                                      ({"unseen": "yes"}, "unseen"),
                                      ({"unseen_dilation_px": -1}, "unseen_dilation_px"),
                                      ({"unseen_dilation_px": 1.5}, "unseen_dilation_px")])
def test_bad_unseen_parameters_name_the_argument(kw, name):
    with pytest.raises(ValueError, match=name):
        AdmissibilityParams(**kw)


def test_a_bad_viewpoint_names_the_argument():
    with pytest.raises(ValueError, match="viewpoint"):
        observe_scene(box_points()[0], viewpoint=(0.0, float("inf"), 1.0))
    with pytest.raises(ValueError, match="viewpoint"):
        observe_scene(box_points()[0], viewpoint=(0.0, 1.0))
