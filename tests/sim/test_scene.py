"""Scene specs re-create the same world: JSON round trip and bit-identical point clouds."""
from __future__ import annotations

import numpy as np
import pytest

from sim.objects import load_object_set
from sim.scene import SceneSpec, build_scene, generate_scene
from sim.world import World


@pytest.fixture(scope="module")
def spec():
    ids = load_object_set().usable_ids("train")
    return generate_scene(seed=7, object_ids=ids, n_objects=3)


def test_generate_scene_is_deterministic_in_seed(spec):
    ids = load_object_set().usable_ids("train")
    again = generate_scene(seed=7, object_ids=ids, n_objects=3)
    assert again == spec
    other = generate_scene(seed=8, object_ids=ids, n_objects=3)
    assert other != spec


def test_spec_json_round_trip_is_exact(spec):
    back = SceneSpec.from_json(spec.to_json())
    assert back == spec
    assert len(spec.objects) >= 1
    for o in spec.objects:
        assert o.position[2] > -0.01  # settled on (not through) the table
        assert abs(np.linalg.norm(o.quaternion) - 1) < 1e-6


def test_spec_recreates_same_point_cloud_bit_for_bit(spec):
    spec2 = SceneSpec.from_json(spec.to_json())
    with World() as w1, World() as w2:
        c1 = build_scene(spec, w1).render()
        c2 = build_scene(spec2, w2).render()
    assert len(c1.points) > 100
    assert c1.points.dtype == np.float32
    assert c1.points.tobytes() == c2.points.tobytes()
    assert np.array_equal(c1.labels, c2.labels)
    # labels are object indices of the spec, or -1 for the table
    assert set(np.unique(c1.labels)) <= set(range(-1, len(spec.objects)))


def test_cloud_lies_on_objects_in_world_frame(spec):
    with World() as w:
        scene = build_scene(spec, w)
        cloud = scene.render()
        for i, body in enumerate(scene.bodies):
            pts = cloud.points[cloud.labels == i]
            if len(pts) == 0:
                continue
            lo, hi = body.aabb()
            # every labelled point lies inside its body's AABB (within a pixel's depth error)
            assert np.all(pts >= lo - 0.004) and np.all(pts <= hi + 0.004)
        assert cloud.points[:, 2].min() > -0.005  # nothing below the table top


def test_scene_drift_is_zero_at_rest_and_measures_a_fall():
    """A 5 cm cube stored at its resting height stays put; stored 2 cm higher it falls onto the
    table within the approach's 0.25 s, and the drift says how far."""
    from sim.scene import ObjectSpec, scene_drift
    from sim.world import CameraSpec

    rest = SceneSpec(0, "pybullet", (ObjectSpec("cube_small", 1.0, (0.0, 0.0, 0.025), (0.0, 0.0, 0.0, 1.0)),), CameraSpec())
    high = SceneSpec(0, "pybullet", (ObjectSpec("cube_small", 1.0, (0.0, 0.0, 0.045), (0.0, 0.0, 0.0, 1.0)),), CameraSpec())
    assert scene_drift(rest)[0] < 1e-4
    assert 0.015 < scene_drift(high)[0] < 0.025
    with pytest.raises(ValueError, match="seconds"):
        scene_drift(rest, 0.0)


def test_settle_rest_stores_a_rolling_can_where_it_stays():
    """A coffee-mate bottle dropped on its side keeps rocking from where the v1 settle stores it
    (several mm in the approach's 0.25 s); ``settle="rest"`` makes the same drop, damps it and
    checks it, and the stored pose then stays put."""
    from clients.replay.suite import isolated_episodes
    from sim.scene import REST_TOL, scene_drift

    (e,) = [e for e in isolated_episodes(20, 5, 0, "household", "test")
            if e.episode_id == "isolated-household_packed_coffee_mate_french_vanilla-000"]
    v1 = generate_scene(e.seed, list(e.object_ids), n_objects=1, object_set="household")
    rest = generate_scene(e.seed, list(e.object_ids), n_objects=1, object_set="household", settle="rest")
    assert scene_drift(v1)[0] > 0.002
    assert scene_drift(rest)[0] <= REST_TOL
    assert rest.camera == v1.camera and [o.object_id for o in rest.objects] == [o.object_id for o in v1.objects]
    with pytest.raises(ValueError, match="settle"):
        generate_scene(e.seed, list(e.object_ids), n_objects=1, object_set="household", settle="still")
