"""Checkpoint selection by the cell, end to end: real servers (one per candidate), real PyBullet
episodes on validation objects, the SDK between. Of two known checkpoints -- the shipped light
PointNetGPD and the same network with its output layer negated (it prefers the grasps it
believes worst) -- the cell suite must pick the first."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from clients.replay.select import SelectionSuite, candidate_checkpoints, cell_score
from tests.service.helpers import ROOT

SHIPPED = ROOT / "model" / "weights" / "pointnetgpd_light.pt"


def _negated(src, dst):
    ck = torch.load(src, weights_only=False)
    last = [k for k in ck["state_dict"] if k.startswith("head.mlp.")][-2:]  # final Linear: weight, bias
    for k in last:
        ck["state_dict"][k] = -ck["state_dict"][k]
    torch.save(ck, dst)
    return dst


def test_cell_suite_picks_the_better_of_two_known_checkpoints(tmp_path):
    bad = _negated(SHIPPED, tmp_path / "negated.pt")
    run = tmp_path / "run"
    run.mkdir()
    cmd = [sys.executable, "-c", "from cli import app; app()", "replay", "select", str(run),
           "--candidate", str(bad), "--candidate", str(SHIPPED), "--n-objects", "2", "--poses", "1",
           "--scenes", "0", "--out", str(tmp_path / "sel")]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads((tmp_path / "sel" / "selection.json").read_text())
    scores = {c["checkpoint"]: c["score"] for c in res["candidates"]}
    assert res["selected"] == str(SHIPPED), scores
    assert scores[str(SHIPPED)] > scores[str(bad)]
    assert (run / "selected.pt").read_bytes() == SHIPPED.read_bytes()
    assert all(c["episodes"] == 2 for c in res["candidates"])
    # resumed: the logs are reused, no server is started, the answer is the same
    r2 = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0 and json.loads((tmp_path / "sel" / "selection.json").read_text())["candidates"] == \
        res["candidates"]


def test_suite_refuses_test_objects_and_candidates_come_in_step_order(tmp_path):
    with pytest.raises(ValueError, match="split"):
        SelectionSuite(split="test")
    with pytest.raises(ValueError, match="at least one episode"):
        SelectionSuite(n_objects=0, scenes=0)
    (tmp_path / "candidates").mkdir()
    for s in (120, 40, 1000):
        (tmp_path / "candidates" / f"step-{s:07d}.pt").write_bytes(b"")
    assert [p.stem for p in candidate_checkpoints(tmp_path)] == ["step-0000040", "step-0000120", "step-0001000"]
    with pytest.raises(ValueError, match="no candidates"):
        candidate_checkpoints(tmp_path / "empty")


def test_cell_score_counts_a_refusal_as_a_failure():
    logs = [{"kind": "isolated", "successes": 1, "n_attempts": 1}, {"kind": "isolated", "successes": 0, "n_attempts": 0},
            {"kind": "cluttered", "successes": 3, "n_attempts": 4}]
    s = cell_score(logs)
    assert s["by_setting"]["isolated"] == {"successes": 1, "attempts": 2, "gsr": 0.5}
    assert s["score"] == pytest.approx((0.5 + 0.75) / 2)
