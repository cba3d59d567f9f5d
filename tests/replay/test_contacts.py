"""``clients.replay.contacts``: a finger put onto an object's top is found to hit it at the grasp
pose, with the observed points the grown fingers count (real PyBullet scene, no server)."""
from __future__ import annotations

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from clients.replay.contacts import hand_contacts, margin_counts, margin_markdown


@pytest.fixture(scope="module")
def finger_on_top_log():
    from clients.replay.episode import _Cell, cloud_digest
    from sim.clutter import isolated_scene
    from sim.objects import load_object_set

    oid = load_object_set("pybullet").usable_ids("test")[0]
    spec = isolated_scene(oid, seed=3)
    cell = _Cell(spec)
    lo, hi = (np.asarray(v) for v in cell.scene.bodies[0].aabb())
    digest = cloud_digest(*cell.observe())
    cell.close()
    centre = (lo + hi) / 2
    # top-down, closing along world x; TCP 53 mm off the centre in +x: the -x finger
    # (x in [-66.4, -40] mm of the TCP) comes down on the middle of the object, 1 cm below its top
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [centre[0] + 0.053, centre[1], hi[2] - 0.01]
    attempt = {"index": 0, "grasp": T.astype(np.float32), "outcome": "collision", "cloud_sha256": digest,
               "encode": {"request": {"plane": [0, 0, 1, 0]}}}
    return {"episode": "isolated-test", "spec": spec.to_dict(), "config": {"kind": "isolated", "plane": [0, 0, 1, 0]},
            "attempts": [attempt]}


def test_a_finger_on_the_object_is_a_contact_at_the_grasp_pose(finger_on_top_log):
    (row,) = hand_contacts([finger_on_top_log])
    assert row["at_grasp"] and row["stopped_mm"] is not None and row["stopped_mm"] > 5.0
    assert set(row["hits"]) <= {"left_finger/object", "right_finger/object"} and row["hits"]
    assert row["seen_mm"] < 6.0  # the camera saw the top the finger came down on
    # the approach stops on the first contact point Bullet reports: within its contact threshold
    assert row["gap_mm"] is not None and -2.0 < row["gap_mm"] <= 1.0, row["gap_mm"]
    # a random_urdfs object renders its collision mesh: the point hit lies on what the camera saw
    assert row["visual_mm"] is not None and 0.0 <= row["visual_mm"] < 0.5, row["visual_mm"]
    # going on, the finger comes down on the object 1 cm deep: it pushes, so the force rule stops too
    assert row["force_n"] > 1.0 and row["moved_mm"] is not None and row["then"] in ("success", "slipped", "empty")
    counts = margin_counts([finger_on_top_log], [0.0, 0.004])
    assert counts["collision"].shape == (1, 2) and counts["collision"][0, 0] > 2  # inside the finger already
    assert counts["collision"][0, 1] >= counts["collision"][0, 0]
    assert margin_markdown(counts, [0.0, 0.004]).splitlines()[-1] == "| collision (1) | 100 % | 100 % |"


def test_bad_margins_name_the_option(tmp_path):
    res = CliRunner().invoke(app, ["replay", "contacts", str(tmp_path), "--margins", "0,20"])
    assert res.exit_code != 0 and "--margins" in res.output


@pytest.mark.parametrize("command", [["check"], ["resend", "--url", "http://127.0.0.1:1"], ["label"], ["contacts"],
                                     ["figure"], ["view"]])
def test_a_missing_log_is_a_usage_error_naming_it(tmp_path, monkeypatch, command):
    monkeypatch.chdir(tmp_path)  # a short relative path: the error box would wrap a long one
    res = CliRunner().invoke(app, ["replay", command[0], "cluttered-0003.msgpack", *command[1:]])
    assert res.exit_code == 2, res.output
    text = " ".join(res.output.replace("│", " ").split())
    assert "does not exist" in text and "cluttered-0003.msgpack" in text
    assert res.exception is None or isinstance(res.exception, SystemExit)
