"""Shared fixtures for sim tests: a box on the table with the hand loaded (no mocks: real physics)."""
from __future__ import annotations

import numpy as np
import pytest

from model.pose import Pose
from sim.gripper import Gripper
from sim.scene import ObjectSpec, SceneSpec, build_scene
from sim.world import CameraSpec

#: cube_small.urdf is a 5 cm cube (a "named" test object); 0.025 m is its resting centre height.
BOX = ObjectSpec("cube_small", 1.0, (0.0, 0.0, 0.025), (0.0, 0.0, 0.0, 1.0))
TOP_DOWN = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # x = world x, z = world -z


@pytest.fixture()
def box_scene():
    spec = SceneSpec(seed=0, object_set="pybullet", objects=(BOX,), camera=CameraSpec())
    scene = build_scene(spec)
    gripper = Gripper(scene.world)
    yield scene, gripper
    scene.world.close()


def top_down(z: float, x: float = 0.0) -> Pose:
    return Pose(TOP_DOWN, np.array([x, 0.0, z]))
