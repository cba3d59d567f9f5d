"""Replay-harness helpers: a lifted object leaves the scene and the cloud; indices stay stable."""
from __future__ import annotations

import numpy as np

from sim.clutter import cluttered_scene, remaining, remove_lifted, remove_out_of_workspace
from sim.scene import build_scene
from sim.trial import Outcome, execute_grasp

from tests.sim.conftest import top_down


def test_lifted_box_is_removed_from_world_and_cloud(box_scene):
    scene, gripper = box_scene
    assert (scene.render().labels == 0).sum() > 50
    res = execute_grasp(scene, gripper, top_down(0.02), target=0)
    assert res.outcome == Outcome.SUCCESS
    assert remove_lifted(scene, res) == [0]
    assert remaining(scene) == []
    gripper.reset(top_down(0.5))
    after = scene.render()
    # the camera still sees the table (label -1), and nothing else
    assert len(after.points) > 0 and np.all(after.labels == -1)


def test_cluttered_scene_has_test_objects_inside_workspace():
    spec = cluttered_scene(seed=2, n_objects=5)
    assert 1 <= len(spec.objects) <= 5
    assert all(o.object_id.startswith("random_urdfs/") and int(o.object_id[-3:]) >= 850 or
               not o.object_id.startswith("random_urdfs/") for o in spec.objects)
    scene = build_scene(spec)
    try:
        assert remove_out_of_workspace(scene) == []
        assert remaining(scene) == list(range(len(spec.objects)))
        labels = np.unique(scene.render().labels)
        assert len(labels[labels >= 0]) >= 1
    finally:
        scene.world.close()
