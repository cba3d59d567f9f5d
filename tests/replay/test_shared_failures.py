"""``bench.shared_failures``: the observed top of each object in a labelled cloud, and its bins."""
from __future__ import annotations

import numpy as np
import pytest

from bench.shared_failures import TOP_BINS, observed_tops, top_bin


def test_observed_tops_take_each_labels_highest_point_and_leave_the_table_out():
    pts = np.array([[0, 0, 0.0], [0.1, 0, 0.5], [0, 0, 0.012], [0, 0.1, 0.019], [0, 0, 0.061]])
    lab = np.array([-1, -1, 0, 0, 3])
    assert observed_tops(pts, lab) == {0: pytest.approx(0.019), 3: pytest.approx(0.061)}
    with pytest.raises(ValueError, match="points, labels"):
        observed_tops(pts[:, :2], lab)
    with pytest.raises(ValueError, match="points, labels"):
        observed_tops(pts, lab[:-1])


def test_top_bins_split_flat_low_and_the_rest_at_their_edges():
    assert TOP_BINS[:3] == (0.0, 0.025, 0.04)
    assert top_bin(0.0) == "< 25 mm" and top_bin(0.0249) == "< 25 mm"
    assert top_bin(0.025) == "25-40 mm" and top_bin(0.0399) == "25-40 mm"
    assert top_bin(0.04) == ">= 40 mm" and top_bin(0.3) == ">= 40 mm"
    with pytest.raises(ValueError, match="top"):
        top_bin(float("nan"))
    with pytest.raises(ValueError, match="outside the bins"):
        top_bin(-0.001)


def test_the_grasped_object_is_the_label_with_most_points_between_the_pads():
    from bench.shared_failures import grasped_label

    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.1]  # approach along +z: the pads sweep z in [0.05, 0.1] here
    pts = np.array([[0.0, 0.0, 0.08], [0.01, 0.0, 0.07], [0.02, 0.0, 0.06],  # object 2, between the pads
                    [0.0, 0.0, 0.09], [0.3, 0.0, 0.08], [0.0, 0.0, 0.2], [0.0, 0.0, 0.075]])
    lab = np.array([2, 2, 2, 1, 1, 1, -1])
    assert grasped_label(pts, lab, T) == 2
    assert grasped_label(pts[3:], lab[3:], T) == 1  # one point of 1 inside; the table's point never counts
    assert grasped_label(pts[4:], lab[4:], T) is None


def test_pick_summary_pools_label_robustness_by_cluster_and_pairs_on_shared_episodes():
    from bench.shared_failures import pick_summary

    def row(ep, cluster, rob, cell="success", collision=0):
        return {"episode": ep, "cluster": cluster, "label_robustness": rob, "cell": cell, "label_collision": collision}

    a = [row("e1", "o1", 1.0), row("e2", "o1", 0.6), row("e3", "o2", 0.2, "empty"), row("e4", "o3", 0.0, "collision", 1)]
    b = [row("e1", "o1", 1.0), row("e2", "o1", 0.8), row("e3", "o2", 0.6), row("e4", "o3", 0.4)]
    ra, rb = pick_summary({"a": a, "b": b})
    assert ra["picks"] == 4 and ra["robustness"] == pytest.approx(0.45) and ra["cell_gsr"] == pytest.approx(0.5)
    assert ra["label_collisions"] == 1 and "minus_first" not in ra
    assert rb["robustness"] == pytest.approx(0.7)
    assert rb["minus_first"] == pytest.approx(0.25) and 0 < rb["minus_first_se"] < 0.25
    # an episode only one model played is left out of the paired difference
    (_, rc) = pick_summary({"a": a, "c": b[:3] + [row("e9", "o3", 1.0)]})
    assert rc["minus_first"] == pytest.approx((1.0 + 0.8 + 0.6) / 3 - (1.0 + 0.6 + 0.2) / 3)
    with pytest.raises(ValueError, match="rows_by_model"):
        pick_summary({})


def test_label_picks_keeps_the_asked_outcomes_and_logs_progress(monkeypatch, caplog):
    import logging

    import clients.replay.label as L

    def fake_label_attempts(log, **kw):  # the physics is tested in test_episode; here the bookkeeping
        return [{"episode": log["episode"], "attempt": i, "outcome": a["outcome"], "target": 0, "net_q": 0.8,
                 "nominal": True, "label_collision": False, "successes": 20, "trials": 25, "label_q": 0.8}
                for i, a in enumerate(log["attempts"])]

    monkeypatch.setattr(L, "label_attempts", fake_label_attempts)
    spec = {"objects": [{"object_id": "mug"}, {"object_id": "can"}]}
    logs = [{"kind": "cluttered", "episode": "c0", "spec": spec, "attempts": [{"outcome": "success"}, {"outcome": "slipped"}]},
            {"kind": "isolated", "episode": "i0", "spec": spec, "attempts": [{"outcome": "success"}]},
            {"kind": "selection", "episode": "s0", "spec": spec, "attempts": [{"outcome": "slipped"}]}]
    with caplog.at_level(logging.INFO, logger="clients.replay.label"):
        rows = L.label_picks(logs, {"slipped"})
    assert [(r["episode"], r["attempt"], r["cell"]) for r in rows] == [("c0", 1, "slipped")]
    assert rows[0]["cluster"] == "c0" and rows[0]["object"] == "mug" and rows[0]["label_robustness"] == 0.8
    assert len(caplog.records) == 1 and "1/1 episodes, 2/2 attempts" in caplog.records[0].getMessage()
    assert "ETA 0 s" in caplog.records[0].getMessage()
    rows = L.label_picks(logs, {"all"})
    assert [(r["episode"], r["kind"]) for r in rows] == [("c0", "cluttered"), ("c0", "cluttered"), ("i0", "isolated")]
    assert rows[2]["cluster"] == "mug"
