"""Candidate samplers: frames, the 50/25/25 mixture, and fingers that straddle the object."""
from __future__ import annotations

import numpy as np

from model.pose import check_rotations
from sim.grasps import Sampler, sample_object_grasps
from sim.gripper import MAX_OPENING


def test_mixture_and_frames(box_scene):
    scene, gripper = box_scene
    cands = sample_object_grasps(scene, gripper, 0, 20, np.random.default_rng(0))
    counts = np.bincount([c.sampler for c in cands], minlength=3)
    assert counts.tolist() == [10, 5, 5]
    R = np.stack([c.pose.R for c in cands])
    check_rotations(R)
    assert np.allclose(np.cross(R[:, :, 2], R[:, :, 0]), R[:, :, 1], atol=1e-9)  # y = z x x


def test_collision_free_antipodal_grasps_straddle_the_object(box_scene):
    scene, gripper = box_scene
    box = scene.bodies[0]
    cands = [c for c in sample_object_grasps(scene, gripper, 0, 16, np.random.default_rng(1))
             if c.sampler == Sampler.ANTIPODAL_FREE]
    assert len(cands) == 8
    state = scene.world.save_state()
    for c in cands:
        scene.world.restore_state(state)
        gripper.reset(c.pose)
        assert not gripper.in_collision()
        width = gripper.close()
        # the fingers stop on the cube (5 cm, a few mm of contact margin), touching it on both sides
        assert 0.045 < width < MAX_OPENING - 0.01, width
        for j in gripper.fingers:
            assert scene.world.p.getContactPoints(gripper.body.uid, box.uid, j, -1), "a finger missed the box"
