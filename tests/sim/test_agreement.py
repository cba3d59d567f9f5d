"""The agreement measurement: one outcome sequence reproduces the full label, and the rules are
evaluated correctly on known sequences."""
from __future__ import annotations

import copy

import numpy as np

from sim.agreement import all_dynamic, compare_freeze, far_bodies, summarise, trial_outcomes
from sim.trial import label_grasp

from tests.sim.conftest import top_down


def test_one_trial_calls_reproduce_the_full_label(box_scene):
    scene, gripper = box_scene
    state = scene.world.save_state()
    # Near the box edge: some perturbed trials fail, so the comparison is not trivially all-ones.
    pose = top_down(0.045, x=0.0)
    rng = np.random.default_rng(4)
    seq = trial_outcomes(scene, gripper, pose, 0, copy.deepcopy(rng), state, n=6)
    lab = label_grasp(scene, gripper, pose, 0, rng, state, n_trials=6)
    assert seq.sum() == lab.successes and lab.trials == 6


def test_summarise_known_sequences():
    out = np.zeros((4, 25), dtype=bool)
    out[0] = True  # q = 1, stops early at 5/5 -> 1
    out[1, :5] = True  # q = 0.2 but 5/5 first: early stop says 1.0 (the rule's error case)
    out[2, ::2] = True  # q = 13/25, first five mixed -> full label
    s = summarise(out, early_stop=5, n_trials=25)
    assert s["stopped_early"] == 0.75  # rows 0, 1, 3
    assert s["mean_trials"] == (5 + 5 + 25 + 5) / 4
    assert s["mean_abs_robustness_diff"] == round(0.8 / 4, 4)
    assert s["binary_agreement@0.5"] == 0.75
    s = summarise(out, early_stop=0, n_trials=10)  # a plain 10-trial prefix
    assert s["stopped_early"] == 0.0 and s["mean_trials"] == 10
    assert s["mean_abs_robustness_diff"] == round((0.0 + 0.3 + abs(5 / 10 - 13 / 25) + 0.0) / 4, 4)


def test_compare_freeze_known_sequences():
    frozen = np.zeros((3, 4), dtype=bool)
    dynamic = np.zeros((3, 4), dtype=bool)
    frozen[0] = dynamic[0] = True  # identical, q = 1
    frozen[1, :3] = True  # q 0.75 frozen ...
    dynamic[1, :1] = True  # ... 0.25 dynamic: a binary flip
    frozen[2, 0] = True  # 0.25 vs 0: no flip
    seconds = np.array([[1.0, 2.0], [1.0, 2.0], [2.0, 3.0]])
    s = compare_freeze(frozen, dynamic, seconds, np.array([0, 2, 1]))
    assert s["trial_outcome_agreement"] == round(9 / 12, 4)
    assert s["mean_abs_robustness_diff"] == round((0 + 0.5 + 0.25) / 3, 4)
    assert s["mean_abs_robustness_diff_affected"] == round((0.5 + 0.25) / 2, 4)
    assert s["binary_agreement@0.5"] == round(2 / 3, 4)
    assert s["grasps_with_frozen_bodies"] == round(2 / 3, 4)
    assert s["time_ratio_frozen_over_dynamic"] == round(4 / 7, 4)


def test_all_dynamic_freezes_nothing_and_restores():
    """A box 0.2 m from the grasp counts as frozen with the shipped rule, not under all_dynamic
    (label_grasp reads the same module setting), and the setting comes back afterwards."""
    import sim.trial as trial
    from sim.scene import ObjectSpec, SceneSpec, build_scene
    from sim.world import CameraSpec
    from tests.sim.conftest import BOX

    far = ObjectSpec("cube_small", 1.0, (0.2, 0.0, 0.025), (0.0, 0.0, 0.0, 1.0))
    scene = build_scene(SceneSpec(seed=0, object_set="pybullet", objects=(BOX, far), camera=CameraSpec()))
    try:
        pose = top_down(0.02)
        assert far_bodies(scene, pose, 0) == 1
        before = trial.FREEZE_DISTANCE
        with all_dynamic():
            assert far_bodies(scene, pose, 0) == 0
        assert trial.FREEZE_DISTANCE == before
    finally:
        scene.world.close()
