"""Data v2's sampler mix: the paper's ratios kept per object, near-miss and CEM-shaped kinds (real
pybullet, real labels)."""
from __future__ import annotations

import numpy as np
import pytest

from model.pose import Pose, check_rotations
from sim.grasps import (DEEP_EXTRA, FRICTION_CONE, MIXES, NEAR_MISS, ROTATION_BEYOND, SHALLOW_DEPTH, SIDEWAYS_SHIFT,
                        TABLE_HEIGHT, Sampler, _antipodal_free, apportion, cem_first_iteration, table_gap,
                        near_misses, observe, sample_object_grasps)
from sim.gripper import Gripper
from sim.scene import ObjectSpec, SceneSpec, build_scene
from sim.trial import label_grasp
from sim.world import CameraSpec

from .conftest import TOP_DOWN


def _cube(x: float, y: float, scale: float = 1.0) -> ObjectSpec:
    return ObjectSpec("cube_small", scale, (x, y, 0.025 * scale), (0.0, 0.0, 0.0, 1.0))


@pytest.fixture()
def scene_of():
    built = []

    def make(*objects):
        scene = build_scene(SceneSpec(seed=0, object_set="pybullet", objects=objects, camera=CameraSpec()))
        built.append(scene)
        return scene, Gripper(scene.world)

    yield make
    for s in built:
        s.world.close()


def test_grasp_shifted_3cm_beside_a_box_is_a_failure(scene_of):
    # a 3 cm cube, the size of most random_urdfs objects; on the 5 cm cube a 3 cm shift along y
    # still pinches a 5 mm strip of the edge and lifts it most of the time (which is why near
    # misses are labelled, not assumed negative)
    scene, gripper = scene_of(_cube(0.0, 0.0, 0.6))
    state = scene.world.save_state()
    base = Pose(TOP_DOWN, np.array([0.0, 0.0, 0.008]))
    ok = label_grasp(scene, gripper, base, 0, np.random.default_rng(0), state, n_trials=25)
    assert ok.collision == 0 and ok.robustness >= 0.8, ok
    beside = Pose(base.R, base.t + 0.03 * base.R[:, 1])  # pads clear of the cube: they close on nothing
    lab = label_grasp(scene, gripper, beside, 0, np.random.default_rng(1), state, n_trials=25)
    assert lab.collision == 0 and lab.trials == 25 and lab.robustness <= 0.1, lab
    onto = Pose(base.R, base.t + 0.03 * base.R[:, 0])  # a finger inside the cube
    lab = label_grasp(scene, gripper, onto, 0, np.random.default_rng(2), state, n_trials=25)
    assert lab.collision == 1 and lab.robustness == 0.0


def test_near_miss_kinds_are_offset_from_their_base_as_defined(box_scene):
    scene, gripper = box_scene
    rng = np.random.default_rng(0)
    free, centres, normals = _antipodal_free(scene, gripper, 0, 12, rng, 24)
    assert len(free) == 12
    Rb = np.stack([p.R for p in free])
    tb = np.stack([p.t for p in free])
    for kind in NEAR_MISS:
        poses, b = near_misses(kind, free, centres, normals, 60, rng, scene, gripper)
        assert len(poses) == 60 and b.min() >= 0 and b.max() < 12, kind
        R = np.stack([p.R for p in poses])
        t = np.stack([p.t for p in poses])
        check_rotations(R)
        z, c = Rb[b][:, :, 2], centres[b]
        if kind != Sampler.NEAR_ROTATED:
            assert np.allclose(R, Rb[b]), kind  # translated only
        if kind in (Sampler.NEAR_SHALLOW, Sampler.NEAR_DEEP):
            depth = np.einsum("ij,ij->i", t - c, z)
            if kind == Sampler.NEAR_SHALLOW:
                lo, hi = SHALLOW_DEPTH
            else:  # deeper than the base by DEEP_EXTRA
                base = np.einsum("ij,ij->i", tb[b] - c, z)
                depth, (lo, hi) = depth - base, DEEP_EXTRA
            assert np.all((depth >= lo - 1e-9) & (depth <= hi + 1e-9)), kind
            assert np.allclose(t - c, np.einsum("ij,ij->i", t - c, z)[:, None] * z, atol=1e-9)  # along z only
        elif kind == Sampler.NEAR_SIDEWAYS:
            d = t - tb[b]
            assert np.allclose(np.einsum("ij,ij->i", d, z), 0.0, atol=1e-9)
            assert np.all((np.linalg.norm(d, axis=1) >= SIDEWAYS_SHIFT[0] - 1e-9)
                          & (np.linalg.norm(d, axis=1) <= SIDEWAYS_SHIFT[1] + 1e-9))
        elif kind == Sampler.NEAR_TABLE:
            assert np.allclose(t[:, :2], tb[b][:, :2])  # moved vertically only
            gap = table_gap(scene, gripper, poses)
            assert np.all((gap >= TABLE_HEIGHT[0] - 1e-4) & (gap <= TABLE_HEIGHT[1] + 1e-4)), gap
            for p, h in zip(poses, gap):
                if h < 0:  # into the table: the collision label (robustness 0) follows
                    gripper.reset(p)
                    assert gripper.in_collision(bodies=[scene.table])
        else:
            inward = -normals[b]
            ang = np.arccos(np.clip(np.einsum("ij,ij->i", R[:, :, 0], inward), -1, 1))
            assert np.all(ang > FRICTION_CONE + ROTATION_BEYOND[0] - 1e-9)
            assert np.all(ang < FRICTION_CONE + ROTATION_BEYOND[1] + 1e-9)
            # the smallest turn: the new closing axis stays in the plane of the normal and the old one
            xb = Rb[b][:, :, 0]
            assert np.allclose(np.einsum("ij,ij->i", R[:, :, 0], np.cross(inward, xb)), 0.0, atol=1e-9)
            turned = np.arccos(np.clip(np.einsum("ij,ij->i", R[:, :, 0], xb), -1, 1))
            base_ang = np.arccos(np.clip(np.einsum("ij,ij->i", xb, inward), -1, 1))
            assert np.allclose(turned, ang - base_ang, atol=1e-6)
            # the contact centre stays between the fingers, no deeper than the base's, backed off
            # to the first free depth when there is one
            local = np.einsum("mji,mj->mi", R, c - t)
            assert np.allclose(local[:, :2], 0.0, atol=1e-9)
            depth, base_depth = -local[:, 2], np.einsum("ij,ij->i", tb[b] - c, z)
            assert np.all((depth <= base_depth + 1e-9) & (depth >= np.minimum(base_depth, 0.005) - 1e-9))
            for p, d, d0 in zip(poses, depth, base_depth):
                if d < d0 - 1e-9:  # it backed off, so it stopped at a free depth
                    gripper.reset(p)
                    assert not gripper.in_collision()
    gripper.reset(Pose(np.eye(3), np.array([0.0, 0.0, 5.0])))


def test_cem_shaped_grasps_spread_like_the_first_iteration_gaussian(box_scene):
    scene, _ = box_scene
    cloud = scene.render()
    observed = observe(cloud)
    centre = cloud.points[cloud.labels == 0].mean(0)
    shape = cem_first_iteration(observed, centre, 0, 50, np.random.default_rng(0), n_draws=2000)
    assert len(shape.seed_translations) == 256 and shape.admissible.sum() >= 64
    # seeds are top-down (approach within the 15 deg per-axis noise of -up)
    tilt = np.degrees(np.arccos(-shape.seed_rotations[:, 2, 2]))
    assert np.median(tilt) < 30
    # no network: the elites are the first quarter of the seeds ranked by admissibility, and what
    # CEM draws spreads like them
    el = np.argsort(~shape.admissible, kind="stable")[:64]
    t_el = shape.seed_translations[el]
    t = shape.drawn_translations
    assert len(t) == 2000
    check_rotations(shape.drawn_rotations)
    assert np.all(np.abs(t.mean(0) - t_el.mean(0)) < 4 * t_el.std(0) / np.sqrt(len(t)) + 1e-4)
    assert np.allclose(t.std(0), t_el.std(0), rtol=0.1, atol=2e-5)
    # the same in the rotation part, before Gram-Schmidt normalises it: the drawn first columns'
    # mean direction is the elites'
    r1 = shape.drawn_rotations[:, :, 0].mean(0)
    r1_el = shape.seed_rotations[el][:, :, 0].mean(0)
    assert np.linalg.norm(r1 - r1_el) < 0.15
    # returned: the first 50 the planner would score (approach within 45 deg of -up, inside r_c)
    assert len(shape.samples) == 50 and shape.scored.sum() >= 50
    first = np.flatnonzero(shape.scored)[:50]
    assert all(np.allclose(p.t, shape.drawn_translations[i]) for p, i in zip(shape.samples, first))
    R = np.stack([p.R for p in shape.samples])
    assert np.all(np.degrees(np.arccos(np.clip(-R[:, 2, 2], -1, 1))) <= 45 + 1e-6)
    assert np.all(np.linalg.norm(np.stack([p.t for p in shape.samples]) - centre, axis=1) <= 0.1 + 1e-6)


def test_v2_mix_yields_its_shares(scene_of):
    scene, gripper = scene_of(_cube(0.0, 0.0), _cube(0.12, 0.05))
    for inst in (0, 1):
        cands = sample_object_grasps(scene, gripper, inst, 100, np.random.default_rng(inst), mix="v2")
        counts = np.bincount([c.sampler for c in cands], minlength=len(Sampler))
        want = apportion(100, MIXES["v2"])
        assert counts.tolist() == [want.get(s, 0) for s in Sampler]
        assert counts.tolist() == [40, 15, 15, 4, 4, 5, 3, 4, 10, 0]  # planner picks: equigq data onpolicy only
        assert all(c.instance == inst for c in cands)


def test_paper_mix_keeps_50_25_25_where_few_collision_free_grasps_exist(scene_of):
    # cube hemmed in: 1 cm gaps along x, a 3 cm gap on one side along y
    scene, gripper = scene_of(_cube(0, 0), _cube(0.06, 0), _cube(-0.06, 0), _cube(0, 0.08))
    cands = sample_object_grasps(scene, gripper, 0, 40, np.random.default_rng(0))
    free, anyp, app = np.bincount([c.sampler for c in cands], minlength=3)[:3].tolist()
    assert 0 < free < 20, free  # fewer than the 20 asked for
    total = free + anyp + app
    assert abs(free - total / 2) <= 1 and abs(anyp - total / 4) <= 1 and abs(app - total / 4) <= 1


def test_apportion_keeps_the_paper_counts_and_sums():
    paper = MIXES["paper"]
    for n in (1, 2, 4, 10, 16, 20, 100):
        c = apportion(n, paper)
        assert sum(c.values()) == n
        if n % 4 in (0, 2):
            assert (c[Sampler.ANTIPODAL_FREE], c[Sampler.ANTIPODAL_ANY]) == (n // 2, n // 4)
    for name, shares in MIXES.items():
        assert abs(sum(shares.values()) - 1.0) < 1e-9, name
        assert sum(apportion(97, shares).values()) == 97


def test_cem_constants_mirror_the_planner():
    from planners.cem import CEMParams
    from planners.crops import MIN_CLUSTER_POINTS
    from sim.grasps import CEM_CROP_RADIUS, CEM_MIN_POINTS, CEM_SEEDS

    assert CEM_MIN_POINTS == MIN_CLUSTER_POINTS and CEM_SEEDS == CEMParams().seeds_per_crop
    assert CEM_CROP_RADIUS == 0.1  # r_c, CONVENTIONS.md
