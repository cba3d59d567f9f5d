"""CEM and ranking with the observed scene: what they return passes the scene tests; switched off,
they are the paper's planner exactly."""
from __future__ import annotations

import numpy as np

from planners import AdmissibilityParams, CEMParams, check_admissibility, observe_scene, plan_cem, rank_candidates

SMALL = CEMParams(iterations=2, samples=32, seeds_per_crop=32)
OFF = AdmissibilityParams(table=False, free_space=False)


def _scene(scene):
    pts, labels, _ = scene
    return observe_scene(pts, labels, up=(0, 0, 1))


def test_cem_returns_only_admissible_grasps_and_counts_the_rest(ev, enc, scene):
    sc = _scene(scene)
    assert sc.plane_source == "fitted"
    res = plan_cem(ev, enc, scene=sc, instances=np.array([0, 1]), params=SMALL, top_k=5, seed=0)
    assert res.grasps and all(res.per_crop)
    assert sc._clouds == {}  # the plan's KD-trees are not kept in the session
    R = np.stack([g.matrix[:3, :3] for g in res.grasps])
    t = np.stack([g.position for g in res.grasps])
    assert check_admissibility(R, t, sc).ok.all()
    assert sum(res.dropped.values()) + res.evaluations == res.candidates
    assert res.info["sampler"] == "image_antipodal" and min(res.info["admissible_seeds"]) > 0


def test_switched_off_it_is_the_papers_planner(ev, enc, scene):
    sc = _scene(scene)
    paper = plan_cem(ev, enc, params=SMALL, top_k=3, seed=4, sampler="normal_pairs")
    off = plan_cem(ev, enc, scene=sc, params=SMALL, top_k=3, seed=4, sampler="normal_pairs", admissibility=OFF)
    assert [g.score for g in off.grasps] == [g.score for g in paper.grasps]
    np.testing.assert_array_equal(np.stack([g.matrix for g in off.grasps]), np.stack([g.matrix for g in paper.grasps]))
    assert off.evaluations == paper.evaluations and not set(off.dropped) - {"tilt", "outside_crop"}


def test_ranking_drops_inadmissible_candidates_with_reasons(ev, enc, scene):
    sc = _scene(scene)
    box = enc.centers[0].astype(np.float64)
    R = np.tile(np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]]), (3, 1, 1))  # straight down, closing along x
    t = np.stack([box + [0, 0, 0.02],  # 2 cm below the 8 cm box's top: a grasp across its 5 cm side
                  box * [1, 1, 0] + [0, 0, -0.01],  # through the table
                  box + [0.0, 0.09, 0.0]])  # 9 cm beside the box: nothing between the fingers
    t[0, 2] = 0.08 - 0.02
    res = rank_candidates(ev, enc, R, t, scene=sc, crop=0)
    assert [g.index for g in res.grasps] == [0]
    assert res.dropped == {"table": 1, "empty": 1}
    off = rank_candidates(ev, enc, R, t, scene=sc, crop=0, admissibility=OFF)
    assert len(off.grasps) >= 2 and "table" not in off.dropped


def test_every_drop_reason_has_a_text_and_ranking_names_an_unseen_drop(ev):
    """A /plan with method rank once answered 500 (KeyError 'unseen') when the unseen test dropped a
    candidate: its reason texts missed one of REASONS. Now one function has them all."""
    import pytest

    from planners.admissibility import REASONS, reason_text
    from planners.scene import observe_scene
    from tests.planners.test_admissibility import LOW_EYE, TABLE, box_points, grasp, seen_from

    texts = {r: reason_text(r, max_approach_deg=45, crop_radius=0.1) for r in REASONS}
    assert len(set(texts.values())) == len(REASONS) and "45 deg" in texts["tilt"] and "0.1 m" in texts["outside_crop"]
    with pytest.raises(ValueError, match="^reason"):
        reason_text("wet", max_approach_deg=45, crop_radius=0.1)
    p, lab = seen_from(*box_points(), LOW_EYE)
    sc = observe_scene(p, lab, plane=TABLE, viewpoint=LOW_EYE)
    enc = ev.encode(p, np.array([[0.0, 0.0, 0.025]], np.float32))
    # closing along x puts a finger behind the -x face the camera could not see; along y is seen
    (Rx, t), (Ry, _) = grasp((1, 0, 0), (0, 0, 0.03)), grasp((0, 1, 0), (0, 0, 0.03))
    res = rank_candidates(ev, enc, np.concatenate([Rx, Ry]), np.concatenate([t, t]), scene=sc, crop=0)
    assert res.dropped == {"unseen": 1} and [g.index for g in res.grasps] == [1]
    assert "1 of 2 candidate(s) with a finger where the camera could not see dropped" in res.reason
