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
