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

from clients.replay.select import SelectionSuite, candidate_checkpoints, cell_score, pick_difference, pick_score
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
    # ranked by the picks' labels instead, on the same logs (no server): the negated network's picks
    # are not more robust than the shipped ones, and every finalist's rounds are labelled
    r3 = subprocess.run(cmd + ["--rank", "picks", "--label-trials", "3", "--no-copy"], cwd=ROOT, capture_output=True,
                        text=True, timeout=300)
    assert r3.returncode == 0, r3.stdout + r3.stderr
    res3 = json.loads((tmp_path / "sel" / "selection.json").read_text())
    picks = {c["checkpoint"]: c["combined_pick_score"] for c in res3["candidates"]}
    assert res3["selected_by"] == "combined_pick_score" and res3["selected"] == str(SHIPPED), picks
    assert picks[str(SHIPPED)] >= picks[str(bad)] and (tmp_path / "sel" / "final-seed1" / "negated" / "pick-labels.json").exists()
    # `replay paired --picks` over the same labelled folders and both rounds (labels cached, none made):
    # the shipped minus the negated network, the negative of the selection's negated-minus-selected
    sel = tmp_path / "sel"
    rounds = lambda n: f"{n}={sel / n}+{sel / 'final-seed1' / n}"  # noqa: E731
    pcmd = [sys.executable, "-c", "from cli import app; app()", "replay", "paired", "--picks", "--label-trials", "3",
            rounds("pointnetgpd_light"), rounds("negated"), "--json", str(tmp_path / "pp.json")]
    r4 = subprocess.run(pcmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r4.returncode == 0, r4.stdout + r4.stderr
    neg = next(c for c in res3["candidates"] if c["checkpoint"] == str(bad))
    pp = json.loads((tmp_path / "pp.json").read_text())["negated"]
    assert pp["rounds"] == 2 and pp["diff"] == pytest.approx(-neg["pick_minus_selected"])
    assert pp["se"] == pytest.approx(neg["pick_minus_selected_se"], rel=0.2) and pp["not_below"]
    assert pp["pick_score"] == pytest.approx(picks[str(SHIPPED)]) and pp["other_pick_score"] == pytest.approx(picks[str(bad)])
    one_round = subprocess.run(pcmd[:-3] + [f"negated={sel / 'negated'}"], cwd=ROOT, capture_output=True, text=True,
                               timeout=120)
    assert one_round.returncode == 2 and "rounds" in one_round.stdout + one_round.stderr
    bad_flag = subprocess.run(cmd + ["--rank", "auroc"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert bad_flag.returncode == 2 and "--rank" in bad_flag.stdout + bad_flag.stderr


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


def _pick_logs(kind: str, n: int, attempts: int = 1) -> list[dict]:
    return [{"kind": kind, "episode": f"{kind}-{i}", "n_attempts": attempts,
             "spec": {"objects": [{"object_id": f"o{i // 2}"}]}} for i in range(n)]


def _picks(logs: list[dict], rho: list[float]) -> list[dict]:
    return [{"episode": lg["episode"], "label_robustness": r} for lg, r in zip(logs, rho) if r is not None]


def test_pick_score_replaces_each_success_by_its_label_and_still_counts_a_refusal():
    iso, clu = _pick_logs("isolated", 4), _pick_logs("cluttered", 2, attempts=2)
    iso[3]["n_attempts"] = 0  # declined: no pick, one failed episode-attempt
    rows = _picks(iso, [1.0, 0.5, 0.25, None]) + [{"episode": "cluttered-0", "label_robustness": 0.5},
                                                   {"episode": "cluttered-0", "label_robustness": 1.0},
                                                   {"episode": "cluttered-1", "label_robustness": 0.0}]
    s = pick_score(iso + clu, rows)
    assert s["by_setting"]["isolated"] == {"label_robustness": 1.75, "attempts": 4, "rate": 1.75 / 4}
    assert s["by_setting"]["cluttered"]["rate"] == 1.5 / 4
    assert s["score"] == pytest.approx((1.75 / 4 + 1.5 / 4) / 2)
    with pytest.raises(ValueError, match="rows"):
        pick_score(iso, rows)  # cluttered labels without their logs
    # paired: b is a less 0.25 on each of the 3 isolated picks, equal in clutter: a - b = 0.75 / 4 / 2
    # settings; the objects differ (o0: 0.25 per attempt, o1: 0.125) and clutter adds no variance
    d, se = pick_difference((iso + clu, rows), (iso + clu, [dict(r, label_robustness=r["label_robustness"] - 0.25)
                                                           if r["episode"].startswith("isolated") else r for r in rows]))
    assert d == pytest.approx(0.75 / 4 / 2) and 0.0 < se < 0.1
    with pytest.raises(ValueError, match="same suite"):
        pick_difference((iso, _picks(iso, [1, 1, 1, None])), (iso[:2], _picks(iso[:2], [1, 1])))


def test_rank_picks_lets_the_finalists_labels_decide_and_pairs_them_with_the_winner(tmp_path):
    """Both rounds' cell successes favour b (3 + 3 of 4 against c's 2 + 3), but b's successes are
    fragile picks (label 0.3) and c's robust ones (0.9): by pick score c wins, is paired against
    b, and the non-finalist a is never labelled."""
    from clients.replay.select import select_checkpoint

    cell = {"a": [0, 0, 0, 0], "b": [1, 1, 1, 0], "c": [1, 1, 0, 0]}
    rho = {"a": 0.0, "b": 0.3, "c": 0.9}
    labelled = []

    def play(ck, episodes, folder):
        logs = _pick_logs("isolated", 4)
        for lg, s in zip(logs, cell[ck.stem]):
            lg["successes"] = s
        if "final-seed" in str(folder) and ck.stem == "c":
            logs[2]["successes"] = 1
        return logs

    def label(logs, folder):
        labelled.append(folder.name)
        return _picks(logs, [rho[folder.name]] * len(logs))

    suite, final = SelectionSuite(n_objects=2, poses=2, scenes=0), SelectionSuite(n_objects=2, poses=2, scenes=0, seed=1)
    cands = [tmp_path / f"{n}.pt" for n in "abc"]
    res = select_checkpoint(cands, suite, tmp_path / "sel", play, finalists=2, final_suite=final, rank="picks",
                            label=label)
    rows = {Path(r["checkpoint"]).stem: r for r in res["candidates"]}
    assert rows["b"]["combined_score"] > rows["c"]["combined_score"]  # the cell alone would keep b
    assert res["selected"] == str(cands[2]) and res["selected_by"] == "combined_pick_score" and res["rank"] == "picks"
    assert rows["c"]["combined_pick_score"] == pytest.approx(0.9) and rows["b"]["combined_pick_score"] == pytest.approx(0.3)
    assert rows["b"]["pick_minus_selected"] == pytest.approx(-0.6) and "pick_minus_selected" not in rows["c"]
    assert sorted(labelled) == ["b", "b", "c", "c"] and "pick_score" not in rows["a"]
    with pytest.raises(ValueError, match="label"):
        select_checkpoint(cands, suite, tmp_path / "x", play, rank="picks")
    with pytest.raises(ValueError, match="rank"):
        select_checkpoint(cands, suite, tmp_path / "x", play, rank="auroc", label=label)
