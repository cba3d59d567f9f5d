"""The Redis session store against a real ``redis-server`` (Debian's; `make test` installs it),
started on a free port per module: two app instances sharing it act as two replicas."""
from __future__ import annotations

import shutil
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients import GraspClient
from service.main import create_app
from tests.service.conftest import small_settings
from tests.service.helpers import RedisProc, blob, top_down_poses

redis = pytest.importorskip("redis", reason="the Redis store needs the 'redis' package: pip install '.[scale]'")
if shutil.which("redis-server") is None:
    pytest.skip("redis-server not installed (make os-deps installs Debian's redis-server)", allow_module_level=True)


@pytest.fixture(scope="module")
def rds():
    r = RedisProc()
    r.start()
    yield r
    r.kill()


@pytest.fixture(scope="module")
def replicas(rds, tiny_weights):
    # a 0.05 MB local cache holds about one session: the other replica's reads must go to Redis
    s = small_settings(tiny_weights, session_store=rds.url, session_cache_mb=0.05)
    with TestClient(create_app(s)) as a, TestClient(create_app(s)) as b:
        yield a, b


def _encode(c: TestClient, seed: int = 0) -> str:
    pts = blob(np.random.default_rng(seed))
    r = c.post("/encode", json={"points": pts.tolist(), "centers": [[0, 0, 0], [0.02, 0, 0]]})
    assert r.status_code == 200, r.text
    return r.json()["session_id"]


def _score(c: TestClient, sid: str, poses: np.ndarray):
    return c.post("/score", json={"session_id": sid, "poses": poses.tolist()})


def test_encode_on_a_score_on_b_same_numbers(replicas, rds):
    a, b = replicas
    sid = _encode(a)
    poses = top_down_poses(np.random.default_rng(1), 64)
    ra, rb = _score(a, sid, poses), _score(b, sid, poses)
    assert ra.status_code == rb.status_code == 200, (ra.text, rb.text)
    for k in ("quality", "collision", "score"):
        np.testing.assert_array_equal(np.asarray(ra.json()[k]), np.asarray(rb.json()[k]))
    assert np.ptp(ra.json()["score"]) > 0  # real, varying numbers, not a constant
    ga, gb = a.get(f"/sessions/{sid}").json(), b.get(f"/sessions/{sid}").json()
    assert ga["crops"] == gb["crops"] and ga["weights_id"] == gb["weights_id"]
    # b's second call is served from its local cache: no second transfer
    store_b = b.app.state.store
    fetches = store_b.fetches
    assert _score(b, sid, poses).json()["score"] == rb.json()["score"]
    assert store_b.fetches == fetches
    # in Redis with the session TTL (600 s), nothing pickled
    key = f"equigq:s:{sid}"
    ttl_ms = rds.client().pttl(key)
    assert 590_000 < ttl_ms <= 600_000
    assert not rds.client().hget(key, "b").startswith(b"\x80")  # pickle's PROTO opcode


def test_plan_on_a_viewer_data_on_b(replicas):
    a, b = replicas
    sid = _encode(a, seed=2)
    b.get(f"/sessions/{sid}")  # b caches the session before the plan exists
    r = a.post("/plan", json={"session_id": sid, "method": "rank", "top_k": 3,
                              "admissibility": {"table": False, "free_space": False}})
    assert r.status_code == 200, r.text
    s_b = b.app.state.store.get(sid, touch=False)
    assert s_b.last_plan is not None and s_b.last_plan.method == "rank"
    np.testing.assert_allclose(s_b.last_plan.scores, [g["score"] for g in r.json()["grasps"]], rtol=1e-6)


def test_delete_on_a_is_seen_by_b(replicas):
    a, b = replicas
    sid = _encode(a, seed=3)
    poses = top_down_poses(np.random.default_rng(1), 8)
    assert _score(b, sid, poses).status_code == 200  # now cached on b
    assert a.delete(f"/sessions/{sid}").status_code == 204
    for c in (a, b):
        r = _score(c, sid, poses)
        assert r.status_code == 404 and r.json()["code"] == "session_not_found"
        assert c.get(f"/sessions/{sid}").status_code == 404
    r = b.delete(f"/sessions/{sid}")
    assert r.status_code == 404 and r.json()["code"] == "session_not_found"


def test_ttl_expiry_refreshed_by_either_replica(rds, tiny_weights):
    # a 2 s TTL leaves 1 s of slack at each step for a loaded CI machine
    s = small_settings(tiny_weights, session_store=rds.url, session_ttl_s=2.0)
    with TestClient(create_app(s)) as a, TestClient(create_app(s)) as b:
        sid = _encode(a)
        time.sleep(1.0)
        assert b.get(f"/sessions/{sid}").status_code == 200  # refreshes the shared TTL
        time.sleep(1.2)  # 2.2 s after the encode, 1.2 s after b's touch
        r = a.get(f"/sessions/{sid}")
        assert r.status_code == 200 and 1.0 < r.json()["expires_in_s"] <= 2.0, r.json()["expires_in_s"]  # a GET refreshes it
        time.sleep(2.2)
        for c in (a, b):  # a has it cached: the cache must not outlive the Redis key
            r = c.get(f"/sessions/{sid}")
            assert r.status_code == 404 and r.json()["code"] == "session_not_found"
        assert rds.client().exists(f"equigq:s:{sid}") == 0


def test_redis_killed_then_restarted(tiny_weights):
    rp = RedisProc()
    rp.start()
    try:
        s = small_settings(tiny_weights, session_store=rp.url, retry_after_s=2.0)
        with TestClient(create_app(s)) as a:
            sdk = GraspClient("http://testserver", transport=a._transport)
            pts = blob(np.random.default_rng(5))
            poses = top_down_poses(np.random.default_rng(1), 16)
            session = sdk.encode(pts)
            before = sdk.score(session, poses).score
            rp.kill()
            for r in (_score(a, session.session_id, poses), a.get(f"/sessions/{session.session_id}"),
                      a.post("/encode", json={"points": pts.tolist()})):
                assert r.status_code == 503, r.text
                assert r.json()["code"] == "store_unavailable" and r.headers["retry-after"] == "2"
            rp.start()  # same port, empty: every session is gone
            r = _score(a, session.session_id, poses)
            assert r.status_code == 404 and r.json()["code"] == "session_not_found"
            after = sdk.score(session, poses)  # the SDK re-encodes from the points it kept
            np.testing.assert_allclose(after.score, before, rtol=1e-5, atol=1e-6)
            sdk.close()
    finally:
        rp.kill()


def test_two_replicas_concurrent_load_lose_no_session(replicas):
    a, b = replicas
    poses = top_down_poses(np.random.default_rng(1), 16)

    def robot(i: int) -> tuple[str, list[float]]:
        enc, sc = (a, b) if i % 2 else (b, a)
        sid = _encode(enc, seed=100 + i)
        out = []
        for _ in range(3):
            r = _score(sc, sid, poses)
            assert r.status_code == 200, r.text
            out.append(r.json()["score"])
            sc, enc = enc, sc
        assert out[0] == out[1] == out[2]
        return sid, out[0]

    with ThreadPoolExecutor(8) as pool:
        done = list(pool.map(robot, range(24)))
    assert len({sid for sid, _ in done}) == 24
    for sid, _ in done:
        assert a.get(f"/sessions/{sid}").status_code == 200
        assert b.get(f"/sessions/{sid}").status_code == 200


def test_store_url_validated_and_default_install_needs_no_redis():
    import sys

    from pydantic import ValidationError

    from service.settings import Settings

    for bad in ("http://h:6379/0", "redis://h:99999/0", "redis://h:6379/x"):
        with pytest.raises(ValidationError, match="session_store"):
            Settings(session_store=bad)
    # without the package: the in-memory default builds, a Redis URL is refused at start-up, by name
    # sys.modules[name] = None: both import and importlib.util.find_spec then say 'not installed'
    code = ("import sys; sys.modules['redis'] = None\n"
            "from service.main import create_app; from service.settings import Settings\n"
            "create_app(Settings(warmup=False))\n"
            "try:\n    Settings(session_store='redis://127.0.0.1:1/0')\nexcept Exception as e:\n"
            "    assert \"pip install '.[scale]'\" in str(e), e; print('refused')\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "refused" in out.stdout, out.stderr[-2000:]


def test_idempotency_key_is_shared_by_replicas(replicas):
    a, b = replicas
    pts = blob(np.random.default_rng(7)).tolist()
    h = {"Idempotency-Key": "robot-7-pick-0001"}
    ra = a.post("/encode", json={"points": pts}, headers=h)
    rb = b.post("/encode", json={"points": pts}, headers=h)  # the retry lands on the other replica
    assert ra.status_code == rb.status_code == 200
    assert ra.json()["session_id"] == rb.json()["session_id"]


def test_stuck_redis_times_out_as_503(rds, tiny_weights):
    import os
    import signal

    s = small_settings(tiny_weights, session_store=rds.url, session_store_timeout_s=0.2)
    with TestClient(create_app(s)) as a:
        sid = _encode(a)
        os.kill(rds.proc.pid, signal.SIGSTOP)  # accepts connections, never answers
        try:
            t0 = time.perf_counter()
            r = a.get(f"/sessions/{sid}")
            took = time.perf_counter() - t0
        finally:
            os.kill(rds.proc.pid, signal.SIGCONT)
        assert r.status_code == 503 and r.json()["code"] == "store_unavailable" and "retry-after" in r.headers
        assert took < 1.5  # the timeout, once retried; not a hung request
        assert a.get(f"/sessions/{sid}").status_code == 200  # Redis answers again: same session


def test_ready_reports_the_store(tiny_weights, client):
    assert client.get("/ready").json()["store"] == "memory"  # the default in-memory store: nothing to probe
    rp = RedisProc()
    rp.start()
    try:
        with TestClient(create_app(small_settings(tiny_weights, session_store=rp.url, retry_after_s=2.0))) as a:
            r = a.get("/ready")
            assert r.status_code == 200 and r.json()["store"] == f"redis://127.0.0.1:{rp.port}/0"
            rp.kill()
            r = a.get("/ready")  # out of rotation: every session call would be a 503 now
            assert r.status_code == 503, r.text
            assert r.json()["code"] == "store_unavailable" and r.json()["ready"] is False
            assert r.headers["retry-after"] == "2"
            rp.start()
            assert a.get("/ready").status_code == 200
    finally:
        rp.kill()


def test_replica_with_other_weights_treats_the_session_as_absent(replicas, rds):
    """Mid-rollout, replicas on one Redis serve different checkpoints: another model's features
    must not be scored here. 404 (the SDK re-encodes), not silently wrong numbers."""
    a, _ = replicas
    sid = _encode(a, seed=11)
    other = small_settings(None, session_store=rds.url, random_init=True)  # the full-size model, seeded init
    with TestClient(create_app(other)) as c:
        poses = top_down_poses(np.random.default_rng(1), 8)
        for r in (_score(c, sid, poses), c.post("/plan", json={"session_id": sid, "method": "rank"})):
            assert r.status_code == 404 and r.json()["code"] == "session_not_found", r.text
            assert "encoded with weights" in r.json()["detail"] and r.json()["field"] == "session_id"
        assert c.get(f"/sessions/{sid}").status_code == 200  # reading it is harmless: no model involved
    assert _score(a, sid, poses).status_code == 200  # still there for the replicas of its own weights
