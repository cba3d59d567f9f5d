"""Issue 14 work bounds and F (in-process parts): the per-job time budget stops CEM and rank,
the bounded evaluator changes no result when nothing stops it, /encode is idempotent under an
Idempotency-Key, OpenAPI lists msgpack answers, and the SDK's default retries span a restart."""
from __future__ import annotations

import subprocess
import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from clients import GraspClient, wire
from clients._base import BaseGraspClient
from model import GraspEvaluator
from planners import CEMParams, plan_cem, rank_candidates
from service.main import create_app
from service.worker import BoundedEvaluator, CancelToken
from tests.service.conftest import small_settings
from tests.service.helpers import NO_SCENE_TESTS, blob, free_port, top_down_poses, uvicorn_server


@pytest.fixture(scope="module")
def ev(tiny_weights):
    return GraspEvaluator.load(tiny_weights)


@pytest.fixture(scope="module")
def budget_client(tiny_weights):
    with TestClient(create_app(small_settings(tiny_weights, job_time_budget_s=0.3, max_cem_evaluations=10**6))) as c:
        yield c


def _session(client) -> str:
    r = client.post("/encode", json={"points": blob(np.random.default_rng(0)).tolist(), "centers": [[0, 0, 0]]})
    assert r.status_code == 200, r.text
    return r.json()["session_id"]


def test_a_cem_plan_past_the_time_budget_is_stopped_with_504(budget_client):
    sid = _session(budget_client)
    t0 = time.perf_counter()
    r = budget_client.post("/plan", json={"session_id": sid, "method": "cem", "admissibility": NO_SCENE_TESTS,
                                          "cem": {"iterations": 100, "samples": 4096, "seeds_per_crop": 64}})
    took = time.perf_counter() - t0
    assert r.status_code == 504, r.text
    assert r.json()["code"] == "deadline_exceeded"
    # stopped at the iteration after 0.3 s, not after all 100 (several seconds here)
    assert took < 2.0, took
    # the worker is free and the same small plan still works
    ok = budget_client.post("/plan", json={"session_id": sid, "method": "cem", "admissibility": NO_SCENE_TESTS,
                                           "cem": {"iterations": 2, "samples": 16, "seeds_per_crop": 16}})
    assert ok.status_code == 200, ok.text


class _LeavesAfterFirstPiece:
    """The real evaluator; its client "leaves" once the first score piece is done."""

    def __init__(self, ev, token: CancelToken) -> None:
        self._ev, self._token, self.calls = ev, token, 0

    def __getattr__(self, name):
        return getattr(self._ev, name)

    def score(self, *args, **kw):
        self.calls += 1
        out = self._ev.score(*args, **kw)
        self._token.set()
        return out


def test_a_large_rank_stops_at_its_next_chunk(ev):
    from service.errors import ClientDisconnected

    enc = ev.encode(blob(np.random.default_rng(0)), np.zeros((1, 3), np.float32))
    token = CancelToken()
    inner = _LeavesAfterFirstPiece(ev, token)
    P = top_down_poses(np.random.default_rng(0), 12_288, spread=0.005)
    with pytest.raises(ClientDisconnected):
        rank_candidates(BoundedEvaluator(inner, token, None, None), enc, P[:, :3, :3], P[:, :3, 3],
                        max_approach_deg=90)
    assert inner.calls == 1  # of 6 pieces of 2,048


def test_bounded_evaluator_gives_the_same_plans_and_scores(ev):
    rng = np.random.default_rng(3)
    enc = ev.encode(blob(rng), np.zeros((1, 3), np.float32))
    bounded = BoundedEvaluator(ev, CancelToken(), time.perf_counter() + 600, 600)
    params = CEMParams(iterations=4, samples=32, seeds_per_crop=32)
    a = plan_cem(ev, enc, params=params, top_k=5, seed=1)
    b = plan_cem(bounded, enc, params=params, top_k=5, seed=1)
    assert [g.score for g in a.grasps] == [g.score for g in b.grasps] and a.evaluations == b.evaluations
    assert bounded.checks >= params.iterations  # checked at every iteration
    # 5,000 poses run as 2,048-pose pieces (the evaluator's own chunk): bit-identical scores
    P = top_down_poses(rng, 5000, spread=0.01)
    whole = ev.score(enc, P[:, :3, :3], P[:, :3, 3])
    before = bounded.checks
    pieces = bounded.score(enc, P[:, :3, :3], P[:, :3, 3])
    assert bounded.checks - before == 3
    for k in ("quality", "collision", "score", "logits"):
        assert np.array_equal(getattr(whole, k), getattr(pieces, k)), k
    ra = rank_candidates(ev, enc, P[:, :3, :3], P[:, :3, 3], top_k=10, max_approach_deg=90)
    rb = rank_candidates(bounded, enc, P[:, :3, :3], P[:, :3, 3], top_k=10, max_approach_deg=90)
    assert [g.index for g in ra.grasps] == [g.index for g in rb.grasps]


def test_a_set_token_stops_the_next_call(ev):
    token = CancelToken()
    bounded = BoundedEvaluator(ev, token, None, None)
    token.set()
    from service.errors import ClientDisconnected

    with pytest.raises(ClientDisconnected):
        bounded.encode(blob(np.random.default_rng(0)), np.zeros((1, 3), np.float32))


# -- F: idempotent /encode, OpenAPI ------------------------------------------------------------------
def test_encode_with_the_same_idempotency_key_makes_one_session(client, cloud):
    store = client.app.state.store
    body = {"points": cloud[:300].tolist(), "centers": [[0, 0, 0]]}
    n0 = len(store)
    key = {"Idempotency-Key": "retry-test-0001"}
    a = client.post("/encode", json=body, headers=key)
    b = client.post("/encode", json=body, headers=key)
    assert a.status_code == b.status_code == 200
    assert a.json()["session_id"] == b.json()["session_id"]
    assert len(store) == n0 + 1
    c = client.post("/encode", json=body, headers={"Idempotency-Key": "retry-test-0002"})
    assert c.json()["session_id"] != a.json()["session_id"] and len(store) == n0 + 2
    bad = client.post("/encode", json=body, headers={"Idempotency-Key": "no spaces allowed"})
    assert bad.status_code == 422 and bad.json()["field"] == "Idempotency-Key"


def test_openapi_lists_msgpack_answers(client):
    paths = client.get("/openapi.json").json()["paths"]
    for path, method in (("/encode", "post"), ("/score", "post"), ("/plan", "post"), ("/sessions/{session_id}", "get")):
        content = paths[path][method]["responses"]["200"]["content"]
        assert wire.MSGPACK in content and "application/json" in content, (path, list(content))
        assert content[wire.MSGPACK]["schema"] == content["application/json"]["schema"]


# -- F: the SDK's retry window -------------------------------------------------------------------------
def test_default_retry_window_spans_a_ten_second_restart():
    c = BaseGraspClient()
    waited, attempt = 0.0, 0
    while (d := c._delay(attempt, None, waited)) is not None and d > 0:
        waited += d
        attempt += 1
    # even with the shortest jitter, retries keep coming for more than 10 s (and stop by the window)
    assert 10.0 < waited <= c.retry_window_s + 1e-9, (waited, attempt)
    shortest = sum(0.5 * min(c.max_backoff_s, c.backoff_s * 2**k) for k in range(c.max_retries))
    assert shortest > 10.0, shortest


def test_sdk_rides_through_a_server_restart(tmp_path, tiny_weights):
    """The server is killed (-9) and comes back on the same port: the SDK caller sees no exception;
    its session was lost with the process and is re-encoded once."""
    port = free_port()
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_WARMUP": "false"}
    cloud = blob(np.random.default_rng(0))
    P = top_down_poses(np.random.default_rng(1), 8)
    with uvicorn_server(tmp_path, env, port=port) as srv, GraspClient(srv.url) as client:
        session = client.encode(cloud, centers=[[0, 0, 0]])
        before = client.score(session, P).score
        srv.proc.kill()
        srv.proc.wait()
        down_at = time.monotonic()
        restarted: dict = {}

        def restart() -> None:
            time.sleep(1.0)  # down for a while, then starting (import + load) like a real restart
            with uvicorn_server(tmp_path, env, port=port) as again:
                restarted["up_after"] = time.monotonic() - down_at
                done.wait(60)

        done = threading.Event()
        t = threading.Thread(target=restart)
        t.start()
        try:
            after = client.score(session, P).score
        finally:
            done.set()
            t.join()
    assert session.reencodes == 1
    assert np.allclose(before, after)  # the same weights: the same numbers
    assert restarted["up_after"] > 1.0
