"""The agreement measurement: one outcome sequence reproduces the full label, and the rules are
evaluated correctly on known sequences."""
from __future__ import annotations

import copy

import numpy as np

from sim.agreement import compare_freeze, far_bodies, summarise, trial_outcomes
from sim.trial import frozen_bodies, label_grasp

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


def test_freeze_rule_per_protocol():
    """A box 0.2 m from the grasp is static under the full protocol's 12 cm rule, dynamic with
    ALL_DYNAMIC; one 8 cm away is static only under the fast protocol's 5 cm."""
    from sim.agreement import ALL_DYNAMIC
    from sim.scene import ObjectSpec, SceneSpec, build_scene
    from sim.trial import PROTOCOLS, frozen_bodies
    from sim.world import CameraSpec
    from tests.sim.conftest import BOX

    far = ObjectSpec("cube_small", 1.0, (0.2, 0.0, 0.025), (0.0, 0.0, 0.0, 1.0))
    near = ObjectSpec("cube_small", 1.0, (0.0, 0.105, 0.025), (0.0, 0.0, 0.0, 1.0))
    scene = build_scene(SceneSpec(seed=0, object_set="pybullet", objects=(BOX, far, near), camera=CameraSpec()))
    try:
        pose = top_down(0.02)
        assert far_bodies(scene, pose, 0) == 1
        assert frozen_bodies(scene, pose, 0, PROTOCOLS["full"].freeze_distance) == [1]
        assert frozen_bodies(scene, pose, 0, PROTOCOLS["fast"].freeze_distance) == [1, 2]
        assert frozen_bodies(scene, pose, 0, ALL_DYNAMIC.freeze_distance) == []
    finally:
        scene.world.close()


def test_apply_stops_matches_label_grasp_rules():
    """The offline stopping rule reproduces what label_grasp reports for the same sequences."""
    from sim.agreement import apply_stops

    out = np.zeros((5, 25), dtype=bool)
    out[0] = True  # 5/5 -> stops at 5, q = 1
    out[1, [0, 2, 4, 6, 8, 10, 12, 14, 16, 18]] = True  # alternating start, 10 in all -> 25 trials, q 0.4
    out[2, :9] = True; out[2, 0] = False  # 8 of the first 10 after a mixed start -> stops at 10, q 0.8
    out[3, [1, 20]] = True  # 1 of 5, 1 of 10 -> stops at 10, q 0.1
    out[4, [0, 5, 9, 13, 17, 21]] = True  # 3 of 10 (open), 4 of 15 (open) -> 25 trials, q 6/25
    q, t = apply_stops(out, 5, ((10, 2, 8), (15, 3, 12)))
    assert t.tolist() == [5, 25, 10, 10, 25]
    assert np.allclose(q, [1.0, 0.4, 0.8, 0.1, 6 / 25])
    q0, t0 = apply_stops(out, 5)
    assert t0.tolist() == [5, 25, 25, 25, 25]


def test_label_grasp_checkpoints_stop_like_apply_stops(box_scene):
    """label_grasp with the fast protocol's checkpoints stops where apply_stops says, on the same draws."""
    from sim.agreement import apply_stops
    from sim.trial import PROTOCOLS

    scene, gripper = box_scene
    state = scene.world.save_state()
    fast = PROTOCOLS["fast"]
    from model.pose import Pose
    from tests.sim.conftest import TOP_DOWN

    seen = set()
    for y in (0.0, 0.03, 0.034, 0.037):  # pads from centred to a few mm on the cube's edge
        pose = Pose(TOP_DOWN, np.array([0.0, y, 0.045]))
        rng = np.random.default_rng(11)
        seq = trial_outcomes(scene, gripper, pose, 0, copy.deepcopy(rng), state, protocol=fast)
        lab = label_grasp(scene, gripper, pose, 0, rng, state, early_stop=5, protocol=fast)
        q, t = apply_stops(seq[None], 5, fast.checkpoints)
        assert lab.collision == 0
        assert (lab.trials, lab.successes) == (int(t[0]), int(round(q[0] * t[0])))
        seen.add(lab.trials)
    assert len(seen) >= 2, seen  # more than one stopping point was exercised


def test_compare_shortcuts_on_known_sequences():
    """Rows of the shortcut table on hand-made outcome sequences: a shortcut that flips one of
    four grasps across 0.5 agrees 75 %, costs are CPU per trial times trials run."""
    from sim.agreement import PHYSICS_SHORTCUTS, compare_shortcuts

    full = np.zeros((4, 25), dtype=bool)
    full[0] = True  # q 1
    full[1, :20] = True
    full[1, 1] = False  # q 19/25; 4 of the first 5, 9 of the first 10
    full[2, ::2] = True  # q 13/25
    freeze = full.copy()
    freeze[2, 0] = False  # q 12/25: crosses 0.5
    outs = {k: full.copy() for k in PHYSICS_SHORTCUTS}
    outs["freeze beyond 5 cm"] = freeze
    cpu = dict.fromkeys(PHYSICS_SHORTCUTS, 100.0)
    cpu["freeze beyond 5 cm"] = 50.0
    res = compare_shortcuts(outs, cpu, np.array([0, 0, 3, 8]))
    rows = {r["rule"]: r for r in res["rows"]}
    fz = rows["freeze beyond 5 cm (25 trials)"]
    assert fz["binary_agreement@0.5"] == 0.75 and fz["trial_cost"] == 0.5
    assert fz["mean_abs_robustness_diff"] == round(1 / 25 / 4, 4) and fz["trial_outcome_agreement"] == round(1 - 1 / 100, 4)
    fast = next(r for r in res["rows"] if r["rule"].startswith("fast protocol: freeze beyond 5 cm"))
    # 0: 5 of 5 -> stop at 5; 1: 9 of 10 -> stop at 10; 2: 2/5, 4/10, 7/15 -> all 25; 3: 0 of 5 -> 5
    assert fast["mean_trials"] == (5 + 10 + 25 + 5) / 4
    assert [k["sampler"] for k in res["by_sampler"]] == ["antipodal_free", "near_shallow", "cem_gaussian"]


def test_the_cells_approach_stops_some_grasps_the_label_calls_free():
    """One seeded household val scene: every candidate counted once, under its sampler kind; the
    cell's approach stops some the label calls collision-free (measured: 3 of 34), never more than
    it was given, and the same seed counts the same again."""
    from sim.agreement import measure_approach_agreement

    a = measure_approach_agreement("val", 1, 45678, "household", "v2")
    assert a["label_free"] == sum(v["label_free"] for v in a["by_sampler"].values()) > 10
    assert a["cell_collision"] == sum(v["cell_collision"] for v in a["by_sampler"].values())
    assert 0 < a["cell_collision"] < a["label_free"]
    assert 0 <= a["cell_collision_force"] <= a["cell_collision"]
    b = measure_approach_agreement("val", 1, 45678, "household", "v2")
    assert (b["label_free"], b["cell_collision"]) == (a["label_free"], a["cell_collision"])
