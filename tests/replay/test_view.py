"""``equigq replay view``: the session viewer's page for a logged episode (issue 16 item 3), from a
log built the way ``run_episode`` writes it (no server, no simulator: seconds). The page is the
live view's template and data format (``service.viewer``), one observation per attempt."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from clients.replay.episode import FORMAT, cloud_digest, load_log, save_log
from clients.replay.view import DEFAULT_CROP_RADIUS, attempt_clouds, episode_page
from planners.scene import SCENE_VOXEL, voxel_downsample
from tests.service.helpers import ROOT

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _cloud(rng, n_objects: int):
    """A table (label -1, z = 0) with ``n_objects`` boxes on it, ~1 mm apart: the voxel copy has
    fewer points than the upload, as a real camera cloud does."""
    g = np.stack(np.meshgrid(np.arange(-0.15, 0.15, 0.004), np.arange(-0.15, 0.15, 0.004)), -1).reshape(-1, 2)
    pts, lab = [np.c_[g, np.zeros(len(g))]], [np.full(len(g), -1)]
    for k in range(n_objects):
        c = np.array([-0.08 + 0.08 * k, 0.02 * k, 0.03])
        pts.append(c + rng.uniform(-0.02, 0.02, (600, 3)))
        lab.append(np.full(600, k))
    return np.concatenate(pts).astype(np.float32), np.concatenate(lab).astype(np.int32)


def _grasp(x: float, score: float, crop: int) -> dict:
    m = np.eye(4, dtype=np.float32)
    m[:3, :3] = np.diag([1.0, -1.0, -1.0])  # approach straight down
    m[:3, 3] = [x, 0.0, 0.05]
    return {"matrix": m, "quality": score, "collision": 0.1, "score": score, "crop": crop, "width": 0.04}


def make_log(store_clouds: bool = True, crop_radius: float | None = 0.1) -> dict:
    """Two attempts of a cluttered episode as ``run_episode`` logs them: 3 objects seen, 3 grasps
    planned (top_k 3), a slip; then 2 objects, 2 grasps, a success."""
    rng = np.random.default_rng(0)
    attempts = []
    for k, (n_obj, outcome, lifted) in enumerate([(3, "slipped", []), (2, "success", [1])]):
        pts, lab = _cloud(rng, n_obj)
        grasps = [_grasp(-0.08 + 0.08 * j, 0.9 - 0.2 * j, j) for j in range(n_obj)]
        req = {"up": [0.0, 0.0, 1.0], "plane": [0.0, 0.0, 1.0, 0.0]}
        if store_clouds:
            req.update(points=pts, labels=lab)
        attempts.append({
            "index": k, "cloud_sha256": cloud_digest(pts, lab), "n_points": len(pts), "visible": list(range(n_obj)),
            "encode": {"request": req, "response": {
                "session_id": f"s{k}", "crop_source": "labels", "weights_id": "w",
                "crops": [{"index": j, "center": np.asarray(pts[lab == j].mean(0), np.float32),
                           "n_points": 600} for j in range(n_obj)], "timings": {}}},
            "plan": {"request": {"method": "cem", "top_k": n_obj, "max_approach_deg": 45.0, "seed": k},
                     "response": {"method": "cem", "evaluations": 10, "candidates": 10, "reason": None, "timings": {},
                                  "grasps": grasps, "dropped": {}, "seeds": {}, "plane_source": "given"}},
            "time": {"encode_s": 0.01, "plan_s": 0.01, "sim_s": 1.0},
            "grasp": grasps[0]["matrix"], "outcome": outcome, "lifted": lifted, "left_workspace": [],
            "width": 0.04, "rise": 0.2 if lifted else 0.0})
    server = {"url": "http://x", "name": "tiny-test", "weights_id": "w", "random_init": False, "version": "0"}
    if crop_radius is not None:
        server["crop_radius"] = crop_radius
    return {"format": FORMAT, "episode": "cluttered-0007", "cluster": "scene-0007", "kind": "cluttered", "seed": 7,
            "spec": {}, "config": {"kind": "cluttered", "planner": {"method": "cem"}, "store_clouds": store_clouds},
            "server": server, "attempts": attempts, "end": "clear", "initial_objects": 3, "removed": 1,
            "left_workspace": 0, "successes": 1, "n_attempts": 2}


def page_data(html: str) -> dict:
    """The DATA blob the page's script draws (the page's own counts come from it)."""
    return json.loads(re.search(r"const DATA = (.*?);\n", html).group(1).replace("<\\/", "</"))


@pytest.fixture
def logged(tmp_path) -> tuple[dict, Path]:
    log = make_log()
    path = save_log(log, tmp_path / "logs" / "cluttered-0007.msgpack")
    save_log({**make_log(), "episode": "cluttered-0008"}, tmp_path / "logs" / "cluttered-0008.msgpack")
    return load_log(path), path


def test_cli_writes_the_page_with_every_attempts_points_grasps_and_outcome(logged, tmp_path):
    log, path = logged
    out = tmp_path / "page.html"
    res = CliRunner().invoke(app, ["replay", "view", str(path.parent), "--episode", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "cluttered-0007: 2 attempt(s)" in res.output
    html = out.read_text()
    data = page_data(html)
    assert [f["meta"]["outcome"] for f in data["frames"]] == ["slipped", "success"]
    for att, fr in zip(log["attempts"], data["frames"]):
        req = att["encode"]["request"]
        # the session's voxel copy of the uploaded cloud, as the live view draws it
        vp, vl = voxel_downsample(req["points"].astype(np.float64), req["labels"], SCENE_VOXEL)
        assert len(fr["points"]) == 3 * len(vp) and fr["labels"] == vl.tolist() and 0 < len(vp) < len(req["points"])
        assert len(fr["grasps"]) == len(att["plan"]["response"]["grasps"])
        assert fr["grasps"][0]["score"] == pytest.approx(0.9)  # best (executed) first
        np.testing.assert_allclose(fr["grasps"][0]["matrix"], att["grasp"], atol=1e-5)
        assert [c["radius"] for c in fr["crops"]] == [0.1] * len(att["encode"]["response"]["crops"])
    assert data["episode"]["episode"] == "cluttered-0007" and data["episode"]["end"] == "clear"
    # one viewer: the live view's template, self-contained
    assert 'id="view"' in html and "const FRAMES = DATA.frames || [DATA];" in html
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)


def test_cli_page_next_to_each_log_and_by_episode_id(logged):
    _, path = logged
    res = CliRunner().invoke(app, ["replay", "view", str(path.parent)])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in path.parent.glob("*.html")) == ["cluttered-0007.html", "cluttered-0008.html"]
    res = CliRunner().invoke(app, ["replay", "view", str(path.parent), "--episode", "cluttered-0008", "--attempt", "1"])
    assert res.exit_code == 0 and "cluttered-0008" in res.output
    assert page_data((path.parent / "cluttered-0008.html").read_text())["start"] == 1


@pytest.mark.parametrize("args, hint", [(["--episode", "2"], "--episode"), (["--episode", "-1"], "--episode"),
                                        (["--episode", "nope"], "--episode"), (["--episode", "0", "--attempt", "2"],
                                                                              "--attempt"),
                                        (["--out", "x.html"], "--out")])
def test_cli_bad_arguments_name_the_argument(logged, args, hint):
    _, path = logged
    res = CliRunner().invoke(app, ["replay", "view", str(path.parent), *args])
    assert res.exit_code == 2, res.output
    text = " ".join(re.sub(r"[│╭╮╰╯─]", " ", res.output).split())  # typer's error box, unwrapped
    assert f"Invalid value for {hint}" in text
    if hint == "--episode" and args[1] == "2":
        assert "no episode 2: " in text and "holds 2 episode log(s), indices 0..1" in text
    assert not list(path.parent.glob("*.html"))


def test_old_logs_without_crop_radius_or_clouds(monkeypatch):
    html = episode_page(make_log(crop_radius=None))
    assert {c["radius"] for f in page_data(html)["frames"] for c in f["crops"]} == {DEFAULT_CROP_RADIUS}
    # store_clouds=False: the clouds are re-rendered from the spec (here a stand-in cell giving the
    # logged clouds) and checked against the logged digests
    full, bare = make_log(), make_log(store_clouds=False)
    clouds = [(a["encode"]["request"]["points"], a["encode"]["request"]["labels"]) for a in full["attempts"]]
    import clients.replay.episode as ep

    class Cell:
        def __init__(self, spec, object_set=None, approach_stop="contact"):
            self.i, self.executed = 0, []

        def observe(self):
            self.i += 1
            return clouds[self.i - 1]

        def execute(self, T):
            self.executed.append(T)

        def close(self):
            pass

    monkeypatch.setattr(ep, "_Cell", Cell)
    monkeypatch.setattr(ep, "_spec", lambda log: None)
    got = attempt_clouds(bare)
    assert all(np.array_equal(g[0], c[0]) for g, c in zip(got, clouds))
    assert page_data(episode_page(bare))["frames"] == page_data(episode_page(full))["frames"]
    bare["attempts"][1]["cloud_sha256"] = "0" * 64
    with pytest.raises(ep.ReplayMismatch):
        attempt_clouds(bare)


def test_view_side_imports_no_torch_app_or_simulator():
    code = ("import sys; import clients.replay.view, service.viewer, planners.scene; "
            "sys.exit(any(m in sys.modules for m in ('torch', 'fastapi', 'pybullet')))")
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT, timeout=120).returncode == 0


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it as root)")
def test_page_draws_each_attempt_in_headless_chromium(logged, tmp_path):
    log, path = logged
    out = tmp_path / "page.html"
    out.write_text(episode_page(log))
    for k, att in enumerate(log["attempts"]):
        dom = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                              "--virtual-time-budget=3000", "--dump-dom", f"{out.as_uri()}?attempt={k}&size=600x400"],
                             check=True, capture_output=True, timeout=60).stdout.decode()
        body = dict(re.findall(r'data-([a-z-]+)="([^"]*)"', re.search(r"<body([^>]*)>", dom).group(1)))
        req = att["encode"]["request"]
        n_voxel = len(voxel_downsample(req["points"].astype(np.float64), req["labels"], SCENE_VOXEL)[0])
        assert body["drawn"] == "1" and body["frame"] == str(k) and body["frames"] == "2"
        assert int(body["points"]) == n_voxel and int(body["grasps"]) == len(att["plan"]["response"]["grasps"])
        assert int(body["crops"]) == len(att["encode"]["response"]["crops"]) and body["outcome"] == att["outcome"]
        assert re.fullmatch(r"\d+,\d+", body["best-px"])
