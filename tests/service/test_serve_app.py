"""The Ray Serve deployment (service/serve_app.py) started with the documented command,
``serve run deploy/serve.yaml`` (a copy with a free port, the test's Redis and the shrunk
checkpoint), two replicas on this machine, exercised through the SDK. ~35 s on a quiet machine:
a local Ray and two replicas start (marked slow; `make test` runs it)."""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients import GraspClient
from service.main import create_app
from tests.service.conftest import small_settings
from tests.service.helpers import (NO_SCENE_TESTS, ROOT, RedisProc, blob, box_on_table, free_port, top_down_poses,
                                  wait_ready)

pytest.importorskip("ray.serve", reason="the Serve deployment needs the 'scale' extra: pip install '.[scale]'")
yaml = pytest.importorskip("yaml")
if shutil.which("redis-server") is None:
    pytest.skip("redis-server not installed (make os-deps installs Debian's redis-server)", allow_module_level=True)

pytestmark = pytest.mark.slow
# `serve run CONFIG` itself (ray.serve.scripts), on a local Ray started first without the dashboard
# (a dozen processes `serve run` would start and the test does not need) and with a small object
# store; `serve run` then uses that Ray instead of starting its own, and stops it on SIGINT.
_SERVE_RUN = ("import sys, ray; ray.init(namespace='serve', include_dashboard=False, num_cpus=2, "
              "object_store_memory=100 * 2**20); from ray.serve.scripts import cli; "
              "sys.argv = ['serve', 'run', sys.argv[1]]; cli()")


@pytest.fixture(scope="module")
def serve_app(tmp_path_factory, tiny_weights):
    tmp = tmp_path_factory.mktemp("serve")
    rds = RedisProc()
    rds.start()
    cfg = yaml.safe_load((ROOT / "deploy" / "serve.yaml").read_text())
    port = free_port()
    cfg["http_options"].update(host="127.0.0.1", port=port)
    app = cfg["applications"][0]
    app["runtime_env"]["env_vars"].update(
        EQUIGQ_SESSION_STORE=rds.url, EQUIGQ_WEIGHTS=str(tiny_weights), EQUIGQ_WARMUP="false",
        EQUIGQ_SESSION_CACHE_MB="0.05", EQUIGQ_TORCH_THREADS="1")
    dep = app["deployments"][0]
    assert dep["num_replicas"] == 2
    dep["ray_actor_options"]["num_cpus"] = 0.5  # both fit on this 2-core machine beside the Serve actors
    dep["graceful_shutdown_timeout_s"] = 5  # nothing is in flight at teardown; a loaded machine took 60 s with 35
    config = tmp / "serve.yaml"
    config.write_text(yaml.safe_dump(cfg))
    log = tmp / "serve-run.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("EQUIGQ_", "RAY_"))}
    # RAY_DEDUP_LOGS=0: Ray holds back a line that another worker also logged, and the check below reads them.
    # The proxy's readiness check allows 5 s by default; on this shared 2-core machine the proxy took
    # longer, was declared dead three times over and `serve run` failed (seen in a full-suite run).
    env.update(PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0", RAY_DEDUP_LOGS="0",
               RAY_SERVE_PROXY_READY_CHECK_TIMEOUT_S="60", RAY_SERVE_PROXY_HEALTH_CHECK_TIMEOUT_S="30")
    with open(log, "wb") as fh:
        proc = subprocess.Popen([sys.executable, "-c", _SERVE_RUN, str(config)], cwd=ROOT, env=env, stdout=fh,
                                stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300
        while not _running_replicas(log, 2):
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"serve run did not start 2 replicas:\n{log.read_text(errors='replace')[-4000:]}")
            time.sleep(0.5)
        wait_ready(url, proc, deadline, lambda: log.read_text(errors="replace")[-4000:])
        yield url, rds, log
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # serve run: serve.shutdown(), then the local Ray with it
            try:
                proc.wait(20)  # alone it stops in ~6 s; a loaded suite must not spend a minute here
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        rds.kill()


def _running_replicas(log: Path, n: int) -> bool:
    # each replica logs "serving <model> (weights ...)" once its model is loaded; Ray prefixes its pid
    return len(_replica_pids(log.read_text(errors="replace"), "equigq.service: serving ")) >= n


def _replica_pids(text: str, what: str = "") -> set[str]:
    return set(re.findall(r"\(ServeReplica:equigq:equigq pid=(\d+)\)[^\n]*" + re.escape(what), text))


def test_sdk_against_two_serve_replicas(serve_app, tiny_weights):
    url, rds, log = serve_app
    ready = httpx.get(url + "/ready").json()
    assert ready["ready"] and ready["store"] == rds.url
    pts = box_on_table(np.random.default_rng(0))
    poses = top_down_poses(np.random.default_rng(1), 64, center=(0.0, 0.0, 0.05))
    with GraspClient(url) as c:
        s = c.encode(pts, plane=[0, 0, 1, 0])
        first = c.score(s, poses)
        assert np.ptp(first.score) > 0
        plan = c.plan(s, method="rank", top_k=3, admissibility=NO_SCENE_TESTS, seed=0)
        assert len(plan.grasps) == 3

        def robot(i: int) -> tuple[list[np.ndarray], int]:
            with GraspClient(url) as ci:
                si = ci.encode(blob(np.random.default_rng(10 + i)), centers=[[0, 0, 0], [0.02, 0, 0]])
                return [ci.score(si, poses).score for _ in range(4)] + [ci.score(s, poses).score], si.reencodes

        with ThreadPoolExecutor(4) as pool:
            runs = list(pool.map(robot, range(8)))
    for scores, reencodes in runs:
        assert reencodes == 0
        for sc in scores[1:4]:
            np.testing.assert_array_equal(sc, scores[0])
        np.testing.assert_array_equal(scores[4], first.score)  # the shared session, from any replica
    assert len(rds.session_keys()) == 9
    # an uvicorn-less app in this process, on the same Redis, reads the replicas' session: same numbers
    with TestClient(create_app(small_settings(tiny_weights, session_store=rds.url))) as local:
        r = local.post("/score", json={"session_id": s.session_id, "poses": poses.tolist()})
        assert r.status_code == 200, r.text
        np.testing.assert_allclose(r.json()["score"], first.score, rtol=1e-6)
    # both replicas answered /score (each replica's log lines carry its pid; they reach the driver's log late)
    deadline = time.monotonic() + 15
    while len(_replica_pids(log.read_text(errors="replace"), "POST /score 200")) < 2 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert len(_replica_pids(log.read_text(errors="replace"), "POST /score 200")) == 2


def test_build_refuses_a_misspelt_setting():
    from service.serve_app import build

    with pytest.raises(ValueError, match="^torch_thread: not a service setting"):
        build({"torch_thread": "1"})
    with pytest.raises(ValueError, match="torch_threads"):
        build({"torch_threads": "many"})
