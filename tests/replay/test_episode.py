"""The harness end to end: a real ``equigq serve`` process (shrunk real checkpoint), real PyBullet,
the SDK in between. One short cluttered episode; its log replays to the same outcome without the
server and re-sends to a server; the report and the figure are made from it."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from clients import GraspClient
from clients.replay import EpisodeConfig, PlannerConfig, ReplayMismatch, load_log, replay_episode, resend_episode, \
    run_episode, save_log
from clients.replay.episode import OUTCOMES, cloud_digest
from clients.replay.figure import plot_attempt
from clients.replay.report import compare_markdown, summarise, to_markdown
from clients.replay.server import local_server
from clients.replay.suite import cluttered_episodes, isolated_episodes
from tests.service.helpers import ROOT, tiny_checkpoint

#: Small CEM: the episode exercises the whole path in seconds on two shared cores.
CEM = {"iterations": 2, "samples": 16, "seeds_per_crop": 32}


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    w = tiny_checkpoint(tmp_path_factory.getbasetemp() / "tiny-replay.pt")
    with local_server({"EQUIGQ_WEIGHTS": str(w), "EQUIGQ_WARMUP": "false"},
                      log_dir=tmp_path_factory.mktemp("server")) as s:
        yield s


@pytest.fixture(scope="module")
def episode(server, tmp_path_factory):
    spec = cluttered_episodes(1, objects_per_scene=3, seed=0)[0].make()
    cfg = EpisodeConfig("cluttered", PlannerConfig("cem", CEM))
    with GraspClient(server.url) as c:
        log = run_episode(c, spec, cfg, episode_id="e2e", cluster="scene-0")
    path = save_log(log, tmp_path_factory.mktemp("logs") / "e2e.msgpack")
    return log, path


def test_cluttered_episode_end_to_end(episode):
    log, _ = episode
    assert log["initial_objects"] >= 1 and log["attempts"], log["end"]
    assert log["end"] in ("clear", "consecutive_failures", "no_grasp", "max_attempts", "nothing_visible")
    assert log["server"]["name"] == "tiny-test" and not log["server"]["random_init"]
    # auto serves bf16 only for weights with a recorded check (model/weights/precision_checks.json)
    assert log["server"]["precision"] == "fp32"
    fails = 0
    for a in log["attempts"]:
        assert a["outcome"] in OUTCOMES
        req = a["encode"]["request"]
        # The logged request is the rendered cloud, with instance labels = spec object indices.
        assert req["points"].dtype == np.float32 and req["points"].shape == (a["n_points"], 3)
        assert cloud_digest(req["points"], req["labels"]) == a["cloud_sha256"]
        # -1: the table, which the camera sees around the objects
        assert set(np.unique(req["labels"])) <= set(range(-1, log["initial_objects"]))
        assert (req["labels"] == -1).sum() > 1000 and np.abs(req["points"][req["labels"] == -1, 2]).max() < 1e-4
        assert a["encode"]["response"]["crop_source"] == "labels"
        assert req["plane"] == [0.0, 0.0, 1.0, 0.0]  # the cell's table, sent with the cloud
        assert a["plan"]["response"]["plane_source"] == "given"
        assert a["plan"]["response"]["seeds"]["sampler"] == "image_antipodal"
        assert len(a["encode"]["response"]["crops"]) == len(a["visible"])
        pr = a["plan"]["request"]
        assert pr["method"] == "cem" and pr["cem"] == CEM and pr["top_k"] == 1
        if a["outcome"] != "no_grasp":
            np.testing.assert_array_equal(a["grasp"], a["plan"]["response"]["grasps"][0]["matrix"])
            assert a["time"]["sim_s"] > 0 and a["time"]["plan_s"] > 0
        assert (a["outcome"] == "success") == bool(a["lifted"])
        fails = 0 if a["outcome"] == "success" else fails + 1
    if log["end"] == "consecutive_failures":
        assert fails == 2
    assert log["removed"] == sum(len(a["lifted"]) for a in log["attempts"]) <= log["initial_objects"]
    assert log["successes"] == sum(a["outcome"] == "success" for a in log["attempts"])


def test_recorded_episode_replays_to_the_same_outcome(episode):
    log, path = episode
    loaded = load_log(path)
    rows = replay_episode(loaded)  # strict: raises on any difference
    assert [r["replayed"] for r in rows] == [a["outcome"] for a in log["attempts"]]
    assert all(r["cloud_match"] for r in rows)
    # The check has teeth: a log claiming another outcome is caught.
    first = next(a for a in loaded["attempts"] if a["grasp"] is not None)
    first["outcome"] = "success" if first["outcome"] != "success" else "empty"
    with pytest.raises(ReplayMismatch):
        replay_episode(loaded)


def test_replay_cli_check(episode):
    _, path = episode
    out = subprocess.run([sys.executable, "-c", "from cli import app; app()", "replay", "check", str(path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "e2e: same" in out.stdout


def test_requests_resend_to_a_server(episode, server):
    log, path = episode
    with GraspClient(server.url) as c:
        rows = resend_episode(load_log(path), c)
    assert len(rows) == len(log["attempts"])
    for r in rows:
        # Same weights, same cloud, same CEM seed: the same best grasp.
        if r["logged_grasps"]:
            assert r["same"] and r["dt_m"] < 1e-5, r


def test_report_and_figure(episode, tmp_path):
    log, _ = episode
    row = summarise([log], n_resamples=200)
    assert row["attempts"] == log["n_attempts"] and row["setting"] == "cluttered"
    assert row["dr"] == pytest.approx(log["removed"] / log["initial_objects"])
    assert np.isnan(row["gsr_se"])  # one scene = one cluster: no SE
    assert "| tiny-test | cem | cluttered |" in to_markdown([row])
    table = compare_markdown([("all on", [row])])
    o = row["outcomes"]
    assert f"| all on | tiny-test / cem | – | – | {100 * row['gsr']:.1f}" in table
    assert f"{o['success']} / {o['collision']} / {o['empty']} / {o['slipped']} / {o['no_grasp']}" in table
    i = next((i for i, a in enumerate(log["attempts"]) if a["grasp"] is not None), 0)
    png = plot_attempt(log, i, tmp_path / "ep.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_viewer_page_of_the_logged_episode(episode, tmp_path):
    """`equigq replay view` on a real log: one frame per attempt, the crop radius /info gave, the
    voxel copy the session held (scene_points is not logged: the voxel count is checked in
    tests/replay/test_view.py), the plan's grasps best first."""
    from tests.replay.test_view import page_data

    log, path = episode
    assert log["server"]["crop_radius"] > 0
    page = tmp_path / "e2e.html"
    res = subprocess.run([sys.executable, "-c", "from cli import app; app()", "replay", "view", str(path), "--out",
                          str(page)], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stdout + res.stderr
    data = page_data(page.read_text())
    assert len(data["frames"]) == len(log["attempts"])
    for a, fr in zip(log["attempts"], data["frames"]):
        assert 0 < len(fr["points"]) // 3 <= a["n_points"] and fr["meta"]["outcome"] == a["outcome"]
        assert len(fr["grasps"]) == len(a["plan"]["response"]["grasps"])
        assert len(fr["crops"]) == len(a["encode"]["response"]["crops"])
        assert {c["radius"] for c in fr["crops"]} <= {log["server"]["crop_radius"]}


def test_suites_are_seeded_and_cover_objects_evenly():
    a, b = isolated_episodes(4, 3, seed=5), isolated_episodes(4, 3, seed=5)
    assert a == b and len(a) == 12 and len({e.cluster for e in a}) == 4
    assert [e.cluster for e in a[:4]] == [e.cluster for e in a[4:8]]  # pose-major
    assert a[0].make() == a[0].make()  # the dropped-and-settled scene is the same every time
    assert cluttered_episodes(2, seed=1)[1].seed != cluttered_episodes(2, seed=2)[1].seed


def test_harness_side_imports_no_torch():
    code = ("import sys; import clients.replay.episode, clients.replay.suite, clients.replay.report, "
            "clients.replay.figure, clients.replay.view, sim.scene, sim.trial, sim.clutter, sim.gripper, cli.replay; "
            "sys.exit('torch' in sys.modules)")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=120).returncode == 0


def test_replay_cli_run_against_url(server, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from cli import app; app()", "replay", "run", "--url", server.url, "--setting",
           "isolated", "--n-objects", "2", "--poses", "1", "--cem-iterations", "1", "--cem-samples", "8",
           "--cem-seeds", "16", "--out", str(out), "--viewer"]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    logs = sorted((out / "tiny-test" / "cem").glob("isolated-*.msgpack"))
    assert len(logs) == 2
    assert sorted(p.stem for p in logs) == sorted(p.stem for p in (out / "tiny-test" / "cem").glob("*.html"))
    rows = json.loads((out / "report.json").read_text())["rows"]
    assert [(r["evaluator"], r["planner"], r["setting"], r["episodes"], r["clusters"]) for r in rows] == \
        [("tiny-test", "cem", "isolated", 2, 2)]
    assert rows[0]["n_resamples"] == 20_000 and "| tiny-test | cem | isolated |" in (out / "report.md").read_text()
    # A second run finds both logs and runs nothing again (resume).
    res2 = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res2.returncode == 0 and "0/1 ok" not in res2.stdout and "1/1 ok" not in res2.stdout


def test_replay_cli_rejects_an_unknown_precision(tmp_path):
    from typer.testing import CliRunner

    from cli import app

    res = CliRunner().invoke(app, ["replay", "run", "--precision", "fp16", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--precision" in res.output, res.output
    assert not (tmp_path / "r").exists()


def test_label_the_cells_picks_with_the_dataset_protocol(episode, tmp_path):
    """Each executed pick labelled in its own rebuilt scene (the cloud digest is checked on the
    way): one row per executed attempt in order, the label's target the object at the TCP, a
    cell collision never labelled robust, seeded (the CLI in another process writes the same
    labels), bad arguments named."""
    from clients.replay.label import label_attempts, label_summary

    log, path = episode
    rows = label_attempts(load_log(path), protocol="fast", n_trials=5)
    executed = [a for a in log["attempts"] if a["grasp"] is not None]
    assert [r["outcome"] for r in rows] == [a["outcome"] for a in executed] and rows
    for r in rows:
        assert 0.0 <= r["label_q"] <= 1.0 and r["target_gap_m"] < 0.05 and r["net_q"] is not None
        if r["outcome"] == "collision":
            assert r["label_q"] < 0.5
    summary = label_summary(rows)
    assert sum(s["attempts"] for s in summary) == len(rows)
    out = tmp_path / "labels.json"
    res = subprocess.run([sys.executable, "-c", "from cli import app; app()", "replay", "label", str(path),
                          "--trials", "5", "--json", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    assert [r["label_q"] for r in json.loads(out.read_text())] == [r["label_q"] for r in rows]
    # the object between the pads, with a nominal trial: the same attempts, the same seeded labels
    # wherever both rules pick the same object, and nothing labelled where no object is between the pads
    pads = label_attempts(load_log(path), protocol="fast", n_trials=5, target="between_pads", nominal=True)
    assert [r["attempt"] for r in pads] == [r["attempt"] for r in rows]
    for p, r in zip(pads, rows):
        assert p["nominal"] in OUTCOMES and p["target_gap_m"] is None
        if p["target"] == r["target"]:
            assert p["label_q"] == r["label_q"]  # the nominal trial leaves the label's world as it was
        if p["target"] is None:
            assert p["label_q"] == 0.0 and p["trials"] == 0
    with pytest.raises(ValueError, match="protocol"):
        label_attempts(log, protocol="slow")
    with pytest.raises(ValueError, match="n_trials"):
        label_attempts(log, n_trials=0)
    with pytest.raises(ValueError, match="target"):
        label_attempts(log, target="closest")


def test_selection_labels_the_picks_once_and_in_parallel_the_same(episode, tmp_path, monkeypatch):
    """``labelled_picks`` (rank picks): the real labeller on the episode's executed picks, cached
    per episode (a second call labels nothing), two spawned workers label exactly as one process,
    and the pick score is the labels' sum over the episode-attempts."""
    import clients.replay.select as sel

    log, _ = episode
    executed = [a for a in log["attempts"] if a["grasp"] is not None]
    rows = sel.labelled_picks([log], tmp_path / "one", n_trials=2)
    assert [r["attempt"] for r in rows] == [int(a["index"]) for a in executed] and rows
    assert all(0.0 <= r["label_robustness"] <= 1.0 and r["kind"] == "cluttered" for r in rows)
    assert sel.pick_score([log], rows)["score"] == pytest.approx(
        sum(r["label_robustness"] for r in rows) / max(int(log["n_attempts"]), 1))
    monkeypatch.setattr(sel, "_label_one", lambda *a: pytest.fail("relabelled a cached episode"))
    assert sel.labelled_picks([log], tmp_path / "one", n_trials=2) == rows
    monkeypatch.undo()
    assert sel.labelled_picks([log], tmp_path / "two", n_trials=2, workers=2) == rows
    with pytest.raises(ValueError, match="n_trials"):
        sel.labelled_picks([log], tmp_path / "one", n_trials=3)  # the cache holds 2-trial labels
    with pytest.raises(ValueError, match="workers"):
        sel.labelled_picks([log], tmp_path / "three", workers=0)


def test_replay_cli_job_budget_reaches_the_server_and_the_client(tmp_path):
    """--job-budget sets the local server's EQUIGQ_JOB_TIME_BUDGET_S (a 1 s budget stops the
    re-encoding early-fusion plan, which the default 120 s would let run) and outlasts it on the
    client side, so the server's 504 is what the run reports."""
    from cli.replay import _client_timeout
    from clients._base import DEFAULT_TIMEOUT

    assert _client_timeout(None) is DEFAULT_TIMEOUT and _client_timeout(600.0).read == 660.0
    out = tmp_path / "r"
    cmd = [sys.executable, "-c", "from cli import app; app()", "replay", "run", "--setting", "isolated",
           "--n-objects", "1", "--poses", "1", "--split", "val", "--evaluator", "early_fusion_c", "--random-init",
           "--torch-threads", "1", "--job-budget", "1", "--out", str(out)]
    import time

    t0 = time.monotonic()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode != 0 and "EQUIGQ_JOB_TIME_BUDGET_S" in res.stdout + res.stderr, res.stdout[-2000:]
    assert time.monotonic() - t0 < 100  # stopped at 1 s, not at the default 120 s
    assert not list(out.glob("**/isolated-*.msgpack"))  # no episode logged from a stopped plan


def test_episode_config_keeps_the_approach_stop_rule_and_old_logs_read_as_contact():
    cfg = EpisodeConfig("isolated", PlannerConfig("cem", CEM), approach_stop="force")
    assert EpisodeConfig.from_dict(cfg.to_dict()).approach_stop == "force"
    old = cfg.to_dict()
    del old["approach_stop"]  # a log written before the rule was a setting
    assert EpisodeConfig.from_dict(old).approach_stop == "contact"
    with pytest.raises(ValueError, match="approach_stop"):
        EpisodeConfig("isolated", approach_stop="touch")


def test_packed_logs_drop_the_clouds_and_still_replay(episode, tmp_path):
    from clients.replay.episode import attempt_cells, pack_logs

    log, path = episode
    src = path.parent
    (src / "server-logs").mkdir(exist_ok=True)
    assert pack_logs(src, tmp_path / "packed") == 1
    assert not (tmp_path / "packed" / "server-logs").exists()
    packed_path = tmp_path / "packed" / path.name
    packed = load_log(packed_path)
    assert packed_path.stat().st_size < path.stat().st_size / 10
    assert all("points" not in a["encode"]["request"] and "labels" not in a["encode"]["request"] for a in packed["attempts"])
    assert "points" in load_log(path)["attempts"][0]["encode"]["request"]  # the source is untouched
    assert [a["cloud_sha256"] for a in packed["attempts"]] == [a["cloud_sha256"] for a in log["attempts"]]
    # the cloud comes back from the spec, bit for bit (attempt_cells checks the digest)
    for k, att, _cell, points, labels in attempt_cells(packed):
        np.testing.assert_array_equal(points, log["attempts"][k]["encode"]["request"]["points"])
    assert [r["replayed"] for r in replay_episode(packed)] == [a["outcome"] for a in log["attempts"]]
    # a log without clouds packs to the same bytes (the committed archives can be re-made exactly)
    assert pack_logs(tmp_path / "packed", tmp_path / "again") == 1
    assert (tmp_path / "again" / path.name).read_bytes() == packed_path.read_bytes()
    with pytest.raises(ValueError, match="dst"):
        pack_logs(src, src / "inside")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="src: no replay log"):
        pack_logs(tmp_path / "empty", tmp_path / "x")
    out = subprocess.run([sys.executable, "-c", "from cli import app; app()", "replay", "pack", str(src), str(src / "in")],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "dst" in out.stderr, out.stdout + out.stderr
