"""End to end: ``equigq serve`` in a real uvicorn process on a free loopback port, driven by the
SDK and by raw httpx. Every endpoint, every error code, re-encode after real expiry,
micro-batching under concurrent clients, 503 on a full queue, auth on/off, graceful drain."""
from __future__ import annotations

import asyncio
import threading
import time

import httpx
import numpy as np
import pytest

from clients import AsyncGraspClient, GraspClient, NoCrops, Overloaded, PayloadTooLarge, SessionNotFound, wire
from tests.service.helpers import NO_SCENE_TESTS, blob, top_down_poses, uvicorn_server

KEY = "e2e-secret-key-1"
POSES = top_down_poses(np.random.default_rng(3), 5, spread=0.02)
#: A plan that keeps the single worker busy while other requests queue: about 1.3 s with the tiny
#: weights on 2 cores (10 x 1024, 0.1-0.2 s, raced on a fast CI host).
SLOW_PLAN = {"iterations": 40, "samples": 4096, "seeds_per_crop": 1024}


def _depth(url: str, headers: dict | None = None) -> float:
    text = httpx.get(url + "/metrics", headers=headers).text
    return float(text.split("\nequigq_queue_depth ")[1].split()[0])


def _wait_busy(url: str, headers: dict | None = None, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while _depth(url, headers) < 1:
        assert time.monotonic() < deadline, "the worker never became busy"
        time.sleep(0.01)


def _slow_plan_in_thread(url: str, session_id: str, api_key: str | None = None,
                         iterations: int = SLOW_PLAN["iterations"]) -> tuple[threading.Thread, dict]:
    result: dict = {}

    def run():
        with GraspClient(url, api_key=api_key, max_retries=0) as c:
            result["plan"] = c.plan(session_id, cem={**SLOW_PLAN, "iterations": iterations}, top_k=1)

    t = threading.Thread(target=run)
    t.start()
    return t, result


@pytest.fixture(scope="module")
def cloud():
    return blob(np.random.default_rng(0))


@pytest.fixture(scope="module")
def server_auth(tmp_path_factory, tiny_weights):
    """Auth on, small body limit."""
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_API_KEYS": f"{KEY},other-key-0002", "EQUIGQ_MAX_BODY_MB": "1",
           "EQUIGQ_MAX_CROPS": "4", "EQUIGQ_WARMUP": "true"}
    with uvicorn_server(tmp_path_factory.mktemp("auth"), env) as s:
        yield s


@pytest.fixture(scope="module")
def server_open(tmp_path_factory, tiny_weights):
    """Auth off, 1.5 s idle TTL, a queue of one job."""
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_SESSION_TTL_S": "1.5", "EQUIGQ_QUEUE_SIZE": "1",
           "EQUIGQ_RETRY_AFTER_S": "1"}
    with uvicorn_server(tmp_path_factory.mktemp("open"), env) as s:
        yield s


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_every_endpoint_with_auth(server_auth, cloud, binary):
    with GraspClient(server_auth.url, api_key=KEY, binary=binary) as c:
        assert c.health() == {"status": "ok"} and c.ready()["ready"] is True
        info = c.info()
        assert info.auth and info.name == "tiny-test" and not info.random_init
        s = c.encode(cloud, centers=[[0, 0, 0], [0.02, 0, 0]])
        out = c.score(s, POSES)
        assert out.score.shape == (5,) and out.timings["batch_poses"] == 5
        ranked = c.plan(s, method="rank", candidates=POSES, admissibility=NO_SCENE_TESTS)
        assert [g.index for g in ranked.grasps] == list(np.argsort(-out.score, kind="stable"))
        plan = c.plan(s, cem={"iterations": 1, "samples": 4, "seeds_per_crop": 8}, top_k=2,
                   admissibility=NO_SCENE_TESTS)
        assert 1 <= len(plan) <= 2
        assert c.get_session(s).session_id == s.session_id
        assert 'route="/score"' in c.metrics()
        c.delete_session(s)
        with pytest.raises(SessionNotFound):
            c.get_session(s)


def test_auth_required_over_http(server_auth):
    url = server_auth.url
    assert httpx.get(url + "/health").status_code == 200 and httpx.get(url + "/ready").status_code == 200
    for path in ("/info", "/metrics"):
        r = httpx.get(url + path)
        assert r.status_code == 401 and r.json()["code"] == "unauthorized"
    r = httpx.post(url + "/encode", json={"points": [[0, 0, 0]]}, headers={"X-API-Key": "nope-nope-nope"})
    assert r.status_code == 401
    assert httpx.get(url + "/info", headers={"X-API-Key": "other-key-0002"}).status_code == 200
    log = server_auth.output()
    assert "API_KEYS" in log and "['***', '***']" in log  # settings printed at start-up, masked
    assert KEY not in log and "other-key-0002" not in log


def test_error_codes_over_http(server_auth, cloud):
    url, h = server_auth.url, {"X-API-Key": KEY}
    sid = httpx.post(url + "/encode", json={"points": cloud.tolist(), "centers": [[0, 0, 0]]}, headers=h).json()[
        "session_id"]
    cases = [
        (httpx.post(url + "/score", json={"session_id": "gone", "poses": POSES.tolist()}, headers=h), 404,
         "session_not_found"),
        (httpx.post(url + "/encode", content=b"{" + b" " * 2**21 + b"}", headers={**h, "Content-Type": "application/json"}),
         413, "payload_too_large"),
        (httpx.post(url + "/encode", content=b"x", headers={**h, "Content-Type": "text/plain"}), 415,
         "unsupported_media_type"),
        (httpx.post(url + "/score", json={"session_id": sid, "poses": (POSES * 2).tolist()}, headers=h), 422,
         "invalid_input"),
        (httpx.post(url + "/score", json={"session_id": sid, "positions": [[0, 0, 0]], "quaternions": [[0, 0, 0, 0]]},
                    headers=h), 422, "invalid_input"),
        (httpx.post(url + "/encode", json={"points": [[0, 0, 0], [0.001, 0, 0]]}, headers=h), 422, "no_crops"),
        (httpx.get(url + "/nowhere", headers=h), 404, "not_found"),
    ]
    for r, status, code in cases:
        assert r.status_code == status and r.json()["code"] == code, (status, r.text)
    with GraspClient(url, api_key=KEY) as c:
        with pytest.raises(PayloadTooLarge):
            c.encode(np.zeros((100_000, 3)))  # 1.2 MB of float32 > 1 MB limit
        with pytest.raises(NoCrops):
            c.encode([[0, 0, 0], [0.001, 0, 0]])


def test_read_timeout_is_typed_and_not_retried(server_auth, cloud):
    from clients import Timeout

    h = {"X-API-Key": KEY}
    with GraspClient(server_auth.url, api_key=KEY) as c:
        s = c.encode(cloud, centers=[[0, 0, 0]])
    before = _cem_plans_run(server_auth.url, h)
    with GraspClient(server_auth.url, api_key=KEY, timeout=httpx.Timeout(0.05, connect=5.0), max_retries=3) as c:
        with pytest.raises(Timeout):
            c.plan(s, cem=SLOW_PLAN, top_k=1)
    deadline = time.monotonic() + 60
    while _depth(server_auth.url, h) > 0:  # the server finishes the abandoned plan
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert _cem_plans_run(server_auth.url, h) == before + 1  # ... and the client did not send it again


def _cem_plans_run(url: str, headers: dict) -> float:
    text = httpx.get(url + "/metrics", headers=headers).text
    key = 'equigq_compute_seconds_count{kind="plan_cem"} '
    return float(text.split(key)[1].split()[0]) if key in text else 0.0


def test_micro_batching_under_concurrent_clients(server_auth, cloud):
    """Four clients, four sessions, sent while the worker is busy: one fused forward pass.

    The worker is kept busy by a slow plan; on a fast machine it can finish before all four requests
    are queued, so the attempt is repeated with a longer plan; one attempt must fuse all four.
    """
    url, h = server_auth.url, {"X-API-Key": KEY}
    with GraspClient(url, api_key=KEY) as c:
        sessions = [c.encode(cloud + [0.1 * i, 0, 0], centers=[[0.1 * i, 0, 0]]) for i in range(4)]
        poses = [top_down_poses(np.random.default_rng(i), 3 + i, center=(0.1 * i, 0, 0)) for i in range(4)]
        alone = [c.score(s, p) for s, p in zip(sessions, poses)]

    async def clients():
        cs = [AsyncGraspClient(url, api_key=KEY) for _ in range(4)]
        try:
            return await asyncio.gather(*(cl.score(s, p) for cl, s, p in zip(cs, sessions, poses)))
        finally:
            await asyncio.gather(*(cl.aclose() for cl in cs))

    for iterations in (25, 50, 100):
        busy, _ = _slow_plan_in_thread(url, sessions[0].session_id, KEY, iterations=iterations)
        _wait_busy(url, h)
        fused = asyncio.run(clients())
        busy.join()
        if all(f.timings["batch_requests"] == 4 for f in fused):
            break
    for f, a, p in zip(fused, alone, poses):
        assert f.timings["batch_requests"] == 4 and f.timings["batch_poses"] == sum(len(x) for x in poses)
        np.testing.assert_allclose(f.score, a.score, atol=1e-5)
    text = httpx.get(url + "/metrics", headers=h).text
    assert 'equigq_batch_requests_bucket{le="3.0"}' in text
    le3 = float(text.split('equigq_batch_requests_bucket{le="3.0"} ')[1].split()[0])
    le4 = float(text.split('equigq_batch_requests_bucket{le="4.0"} ')[1].split()[0])
    assert le4 - le3 >= 1  # at least one pass fused exactly four requests


def test_auth_off(server_open):
    assert httpx.get(server_open.url + "/info").status_code == 200


def test_reencode_after_real_expiry(server_open, cloud):
    with GraspClient(server_open.url) as c:
        s = c.encode(cloud, centers=[[0, 0, 0]])
        before = c.score(s, POSES)
        old = s.session_id
        time.sleep(2.0)  # > EQUIGQ_SESSION_TTL_S
        r = httpx.get(f"{server_open.url}/sessions/{old}")
        assert r.status_code == 404 and r.json()["code"] == "session_not_found"
        after = c.score(s, POSES)
    assert s.reencodes == 1 and s.session_id != old
    np.testing.assert_allclose(after.score, before.score, atol=1e-6)


def test_full_queue_is_503_with_retry_after_then_retries_succeed(server_open, cloud):
    url = server_open.url
    with GraspClient(url) as c:
        s = c.encode(cloud, centers=[[0, 0, 0]])
    busy, result = _slow_plan_in_thread(url, s.session_id)
    _wait_busy(url)
    r = httpx.post(url + "/score", json={"session_id": s.session_id, "poses": POSES.tolist()})
    assert r.status_code == 503 and r.json()["code"] == "overloaded" and r.headers["Retry-After"] == "1"
    with GraspClient(url, max_retries=0) as impatient:
        with pytest.raises(Overloaded) as e:
            impatient.score(s, POSES)
    assert e.value.retry_after_s == 1.0
    # a window long enough for the slow plan on a loaded 2-core machine (the default 20 s is not)
    with GraspClient(url, max_retries=200, backoff_s=0.2, max_backoff_s=1.0, retry_window_s=180.0) as patient:
        out = patient.score(s, POSES)  # rides out the busy worker with back-off (may re-encode after TTL)
    busy.join()
    assert out.score.shape == (5,) and "plan" in result, result
    print("slow plan took", result["plan"].timings["total_ms"], "ms")
    assert "equigq_requests_total{method=\"POST\",route=\"/score\",status=\"503\"}" in httpx.get(url + "/metrics").text


def test_graceful_shutdown_drains_in_flight(tmp_path, tiny_weights, cloud):
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_SHUTDOWN_GRACE_S": "180"}
    with uvicorn_server(tmp_path, env) as srv:
        with GraspClient(srv.url) as c:
            s = c.encode(cloud, centers=[[0, 0, 0]])
        busy, result = _slow_plan_in_thread(srv.url, s.session_id)
        _wait_busy(srv.url)
        srv.terminate()  # SIGTERM while the plan is computing
        busy.join(60)
        # uvicorn re-raises the captured SIGTERM after a clean shutdown, so -15 is a clean exit too.
        assert srv.proc.wait(60) in (0, -15)
    assert len(result["plan"].grasps) == 1, srv.output()
    assert "Application shutdown complete" in srv.output()


def test_request_still_running_after_the_shutdown_grace_gets_503_not_500(tmp_path, tiny_weights, cloud):
    """uvicorn cancels what still runs when the graceful-shutdown timeout ends; the caller gets the
    JSON 503 ``shutting_down`` (retryable), never a bare 500."""
    from clients import ShuttingDown

    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_SHUTDOWN_GRACE_S": "1"}
    err: dict = {}
    with uvicorn_server(tmp_path, env) as srv:
        with GraspClient(srv.url) as c:
            s = c.encode(cloud, centers=[[0, 0, 0]])

        def run():
            with GraspClient(srv.url, max_retries=0) as c2:
                try:
                    c2.plan(s.session_id, cem=SLOW_PLAN, top_k=1)  # several seconds, well over the grace
                except Exception as e:  # noqa: BLE001 - the test inspects what the caller saw
                    err["e"] = e

        t = threading.Thread(target=run)
        t.start()
        _wait_busy(srv.url)
        srv.terminate()
        t.join(120)
        srv.proc.wait(120)
    assert isinstance(err.get("e"), ShuttingDown), (err, srv.output()[-2000:])
    assert err["e"].status_code == 503 and err["e"].retry_after_s == 1.0
