"""Physics labels: a top-down box grasp is robust, a grasp in the air is not, collisions are 1/0."""
from __future__ import annotations

import numpy as np
import pytest

from sim.trial import Outcome, execute_grasp, label_grasp, run_trial

from tests.sim.conftest import top_down


def test_top_down_grasp_on_box_is_robust(box_scene):
    scene, gripper = box_scene
    state = scene.world.save_state()
    lab = label_grasp(scene, gripper, top_down(0.02), 0, np.random.default_rng(0), state, n_trials=6)
    assert lab.collision == 0 and lab.trials == 6
    assert lab.robustness >= 5 / 6


def test_grasp_in_the_air_is_not_robust(box_scene):
    scene, gripper = box_scene
    state = scene.world.save_state()
    res = run_trial(scene, gripper, top_down(0.30), target=0)
    assert res.outcome == Outcome.EMPTY and res.width < 0.001
    lab = label_grasp(scene, gripper, top_down(0.30), 0, np.random.default_rng(0), state, n_trials=4)
    assert (lab.collision, lab.successes, lab.trials) == (0, 0, 4)


def test_colliding_grasp_is_labelled_collision_without_trials(box_scene):
    scene, gripper = box_scene
    state = scene.world.save_state()
    # Shifted 4 cm sideways the open hand's left finger (x in [0.04, 0.066] of the TCP at
    # x = 0.04) stays clear, but the right finger (x in [-0.066, -0.04] + 0.04) sits inside the cube.
    lab = label_grasp(scene, gripper, top_down(0.02, x=0.04), 0, np.random.default_rng(0), state)
    assert (lab.collision, lab.successes, lab.trials, lab.robustness) == (1, 0, 0, 0.0)


def test_execute_grasp_lifts_the_box_and_reports_it(box_scene):
    scene, gripper = box_scene
    res = execute_grasp(scene, gripper, top_down(0.02), target=0)
    assert res.outcome == Outcome.SUCCESS and res.lifted == (0,)
    assert res.rise >= 0.15


def test_label_arguments_are_validated(box_scene):
    scene, gripper = box_scene
    state = scene.world.save_state()
    with pytest.raises(ValueError, match="n_trials"):
        label_grasp(scene, gripper, top_down(0.02), 0, np.random.default_rng(0), state, n_trials=0)
    with pytest.raises(ValueError, match="early_stop"):
        label_grasp(scene, gripper, top_down(0.02), 0, np.random.default_rng(0), state, n_trials=3, early_stop=4)


def test_approach_stop_force_passes_a_finger_grazing_a_side_that_contact_stops(box_scene):
    """The right finger's inner face passes ~0.5 mm outside the 5 cm cube's side (the hand placed
    there intersects nothing): Bullet reports a contact point across the gap, which stops the
    "contact" rule; nothing pushes, so "force" goes on and lifts. 2.5 mm further in the finger
    lands on the cube and both rules stop."""
    scene, gripper = box_scene
    state = scene.world.save_state()

    def outcome(x, rule):
        scene.world.restore_state(state)
        return execute_grasp(scene, gripper, top_down(0.02, x=x), target=0, approach_stop=rule).outcome

    gripper.reset(top_down(0.02, x=0.0135))
    assert not gripper.in_collision()
    assert outcome(0.0135, "contact") == Outcome.COLLISION
    assert outcome(0.0135, "force") == Outcome.SUCCESS
    for rule in ("contact", "force"):
        assert outcome(0.0, rule) == Outcome.SUCCESS
        assert outcome(0.016, rule) == Outcome.COLLISION
    with pytest.raises(ValueError, match="approach_stop"):
        outcome(0.0, "touch")
    with pytest.raises(ValueError, match="min_force"):
        gripper.move_linear(top_down(0.1), abort_on_contact=True, min_force=-1.0)
