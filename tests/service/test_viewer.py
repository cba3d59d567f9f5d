"""The session viewer (issue 16 item 4) in a real headless Chromium against a real uvicorn server
with API keys on: the page opens with a view token (never the key), draws the session's points,
and the last plan's grasps really appear on the canvas where the best one projects."""
from __future__ import annotations

import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from clients import GraspClient
from service.main import create_app
from service.viewer import ViewTokens
from tests.service.conftest import small_settings
from tests.service.helpers import NO_SCENE_TESTS, free_port

KEY = "viewer-test-key-0123456789"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
WINDOW = (900, 700)


@pytest.fixture(scope="module")
def server(tiny_weights):
    """uvicorn serving the app on a loopback port, in a thread (the model is already imported, so it
    starts in well under a second rather than the ~9 s of a fresh `equigq serve`)."""
    import uvicorn

    app = create_app(small_settings(tiny_weights, api_keys=KEY, max_points=100_000, max_body_mb=16.0))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=free_port(), log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    deadline = time.monotonic() + 60
    while not srv.started:
        assert th.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{srv.config.port}"
    srv.should_exit = True
    th.join(30)


def _chromium(url: str, out: Path) -> dict[str, str]:
    """Screenshot ``url`` into ``out`` and return the <body> data-* attributes after the script ran."""
    common = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--no-first-run",
              f"--window-size={WINDOW[0]},{WINDOW[1]}", "--virtual-time-budget=5000"]
    url += f"&size={WINDOW[0]}x{WINDOW[1]}"  # fixed canvas: the drawing does not depend on the window chrome
    # one browser start does both: the screenshot, then the DOM as the script left it
    dom = subprocess.run([*common, f"--screenshot={out}", "--dump-dom", url], check=True, capture_output=True,
                         timeout=60).stdout.decode()
    body = re.search(r"<body([^>]*)>", dom).group(1)
    return dict(re.findall(r'data-([a-z-]+)="([^"]*)"', body))


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (make test installs it as root)")
def test_viewer_in_headless_chromium_draws_points_and_grasps(server, frame, tmp_path):
    import matplotlib.image as mpimg

    data, mask, _ = frame
    with GraspClient(server, api_key=KEY) as sdk:
        s = sdk.encode_depth(data.depth, data.K, data.T_world_camera, mask=mask,
                             workspace=(-0.22, -0.22, -0.02, 0.22, 0.22, 0.5))
        info = sdk.get_session(s)
        url = sdk.view_url(s)
        assert KEY not in url and "token=" in url
        before = _chromium(url, tmp_path / "before.png")
        plan = sdk.plan(s, cem={"iterations": 1, "samples": 8, "seeds_per_crop": 8}, admissibility=NO_SCENE_TESTS,
                        top_k=6)
        after = _chromium(url, tmp_path / "after.png")
    assert before["drawn"] == after["drawn"] == "1"
    # the page reports what the session holds: its observed (voxel) cloud, its crops, the plan's grasps
    assert int(before["points"]) == int(after["points"]) == info.scene_points > 1000
    assert int(after["crops"]) == 3 and int(before["grasps"]) == 0 and int(after["grasps"]) == len(plan) == 6
    a = mpimg.imread(tmp_path / "before.png")[..., :3]
    b = mpimg.imread(tmp_path / "after.png")[..., :3]
    assert a.shape == b.shape == (WINDOW[1], WINDOW[0], 3)
    changed = np.abs(a - b).max(axis=2) > 0.1
    u, v = map(int, after["best-px"].split(","))
    win = changed[max(0, v - 15):v + 16, max(0, u - 15):u + 16]
    assert win.mean() > 0.05, win.mean()  # the best grasp's wireframe and TCP marker are there
    # and its highlight colour (#00e5ff) is on screen there, absent before
    cyan = (np.abs(b - [0.0, 0.898, 1.0]).max(axis=2) < 0.08)
    assert cyan[v - 5:v + 6, u - 5:u + 6].any() and not (np.abs(a - [0.0, 0.898, 1.0]).max(axis=2) < 0.08).any()
    # wireframes are thin lines over an unchanged cloud: few pixels change between the status line
    # and the legend
    assert 0.0005 < changed[60:-40].mean() < 0.03


def test_view_token_rules(server):
    with GraspClient(server, api_key=KEY) as sdk:
        rng = np.random.default_rng(0)
        pts = np.c_[rng.uniform(-0.1, 0.1, (500, 2)), np.zeros(500)].astype(np.float32)
        s1 = sdk.encode(pts, centers=[[0, 0, 0]])
        s2 = sdk.encode(pts, centers=[[0, 0, 0]])
        url1 = sdk.view_url(s1)
    page = f"{server}/sessions/{s1.session_id}/view"
    ok = httpx.get(url1)
    assert ok.status_code == 200 and ok.headers["content-type"].startswith("text/html")
    assert "default-src 'none'" in ok.headers["content-security-policy"] and ok.headers["cache-control"] == "no-store"
    # self-contained: nothing is fetched from anywhere
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", ok.text)
    token = url1.split("token=")[1]
    for url in (page, f"{page}?token=bogus.x", f"{server}/sessions/{s2.session_id}/view?token={token}"):
        r = httpx.get(url)
        assert r.status_code == 401 and r.json()["field"] == "token", (url, r.text)
    assert httpx.get(page, headers={"X-API-Key": KEY}).status_code == 200
    assert httpx.post(f"{server}/sessions/{s1.session_id}/view-token").status_code == 401
    assert httpx.post(f"{server}/sessions/nope/view-token", headers={"X-API-Key": KEY}).status_code == 404


def test_view_tokens_expire():
    now = [1000.0]
    t = ViewTokens(ttl_s=300, clock=lambda: now[0])
    token, ttl = t.issue("abc")
    assert ttl == 300 and t.valid("abc", token) and not t.valid("abd", token)
    now[0] += 299
    assert t.valid("abc", token)
    now[0] += 2
    assert not t.valid("abc", token)
    exp, mac = token.split(".")
    assert not ViewTokens(300, clock=lambda: 1000.0).valid("abc", token)  # another process's secret
    assert not t.valid("abc", f"{int(exp) + 10**6}.{mac}")  # a forged later expiry
