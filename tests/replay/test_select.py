"""Checkpoint selection by the cell, end to end: real servers (one per candidate), real PyBullet
episodes on validation objects, the SDK between. Of two known checkpoints -- the shipped light
PointNetGPD and the same network with its output layer negated (it prefers the grasps it
believes worst) -- the cell suite must pick the first."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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
           "--scenes", "0", "--out", str(tmp_path / "sel"),
           # without the unseen test: with it, on two episodes, even the negated network's picks held
           "--no-viewpoint"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    res = json.loads((tmp_path / "sel" / "selection.json").read_text())
    scores = {c["checkpoint"]: c["score"] for c in res["candidates"]}
    assert res["selected"] == str(SHIPPED), scores
    assert scores[str(SHIPPED)] > scores[str(bad)]
    assert (run / "selected.pt").read_bytes() == SHIPPED.read_bytes()
    assert all(c["episodes"] == 2 for c in res["candidates"])
    # both are finalists (default 3): each played the second, seed-1 suite too
    assert res["selected_by"] == "combined_score" and all("final_score" in c for c in res["candidates"])
    # resumed: the logs are reused, no server is started, the answer is the same
    r2 = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r2.returncode == 0 and json.loads((tmp_path / "sel" / "selection.json").read_text())["candidates"] == \
        res["candidates"]


def test_suite_refuses_test_objects_and_candidates_come_in_step_order(tmp_path):
    with pytest.raises(ValueError, match="split"):
        SelectionSuite(split="test")
    with pytest.raises(ValueError, match="at least one episode"):
        SelectionSuite(n_objects=0, scenes=0)
    with pytest.raises(ValueError, match="settle"):
        SelectionSuite(settle="still")
    # the protocol's scenes (RESULTS V) unless told otherwise, in both settings
    assert {e.settle for e in SelectionSuite(n_objects=2, poses=1, scenes=1).episodes()} == {"rest"}
    assert {e.settle for e in SelectionSuite(n_objects=2, poses=1, scenes=1, settle="v1").episodes()} == {"v1"}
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


def _logs(successes: list[int], attempts: int = 2) -> list[dict]:
    return [{"kind": "isolated", "successes": s, "n_attempts": attempts} for s in successes]


def test_finalists_play_a_second_suite_and_the_best_mean_wins(tmp_path):
    """A lucky first round does not decide alone: candidate b leads round one by one success, but
    over both suites c is better; the non-finalist a never plays the second suite."""
    from clients.replay.select import select_checkpoint

    first = {"a": [0, 0, 1, 0], "b": [2, 2, 2, 1], "c": [2, 2, 1, 1]}
    second = {"b": [1, 0, 1, 0], "c": [2, 2, 2, 1]}
    played = []

    def play(ck, episodes, folder):
        rnd = "final" if "final-seed" in str(folder) else "first"
        played.append((ck.stem, rnd, len(episodes)))
        return _logs((second if rnd == "final" else first)[ck.stem])

    suite, final = SelectionSuite(n_objects=2, poses=2, scenes=0), SelectionSuite(n_objects=2, poses=2, scenes=0, seed=1)
    cands = [tmp_path / f"{n}.pt" for n in "abc"]
    res = select_checkpoint(cands, suite, tmp_path / "sel", play, finalists=2, final_suite=final)
    assert res["selected"] == str(cands[2]) and res["selected_by"] == "combined_score"
    rows = {Path(r["checkpoint"]).stem: r for r in res["candidates"]}
    assert rows["b"]["score"] == 7 / 8 > rows["c"]["score"] == 6 / 8
    assert rows["c"]["combined_score"] == (6 / 8 + 7 / 8) / 2 and rows["b"]["combined_score"] == (7 / 8 + 2 / 8) / 2
    assert "final_score" not in rows["a"] and ("a", "final", 4) not in played
    assert json.loads((tmp_path / "sel" / "selection.json").read_text())["selected"] == str(cands[2])
    # one round only: the first round's best
    assert select_checkpoint(cands, suite, tmp_path / "one", play)["selected"] == str(cands[1])
    with pytest.raises(ValueError, match="final_suite"):
        select_checkpoint(cands, suite, tmp_path / "x", play, finalists=2, final_suite=suite)
    with pytest.raises(ValueError, match="finalists"):
        select_checkpoint(cands, suite, tmp_path / "x", play, finalists=-1, final_suite=final)
