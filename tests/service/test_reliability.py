"""Issue 14 D-F and work bounds against a real ``equigq serve`` (uvicorn + service/server.py):
session memory as RSS sees it, slow clients, malformed Content-Length, the connection cap, jobs
whose client left, and the per-job time budget."""
from __future__ import annotations

import json
import re
import socket
import threading
import time

import httpx
import numpy as np
import pytest

from clients import GraspClient
from clients import wire
from tests.service.helpers import NO_SCENE_TESTS, blob, uvicorn_server

HEADER_S, BODY_S, KEEPALIVE_S, MAX_CONN = 1.0, 1.0, 1.0, 12
BUDGET_MB, SLACK_MB = 8.0, 2.0


@pytest.fixture(scope="module")
def server(tmp_path_factory, tiny_weights):
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_WARMUP": "false",
           "EQUIGQ_SESSION_BUDGET_MB": str(BUDGET_MB), "EQUIGQ_TRIM_SLACK_MB": str(SLACK_MB),
           "EQUIGQ_HEADER_TIMEOUT_S": str(HEADER_S), "EQUIGQ_BODY_TIMEOUT_S": str(BODY_S),
           "EQUIGQ_KEEPALIVE_TIMEOUT_S": str(KEEPALIVE_S), "EQUIGQ_MAX_CONNECTIONS": str(MAX_CONN),
           "EQUIGQ_JOB_TIME_BUDGET_S": "30"}
    with uvicorn_server(tmp_path_factory.mktemp("reliability"), env) as s:
        yield s


def _addr(url: str) -> tuple[str, int]:
    host, port = url.removeprefix("http://").split(":")
    return host, int(port)


def _metric(text: str, name: str) -> float:
    return float(re.search(rf"^{name} (\S+)$", text, re.M).group(1))


def _read_all(sock: socket.socket, limit_s: float) -> tuple[bytes, float]:
    """Everything the server sends until it closes, and when it closed (s from now)."""
    t0 = time.monotonic()
    sock.settimeout(limit_s)
    out = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except (socket.timeout, TimeoutError):
            return out, float("inf")
        except ConnectionResetError:
            return out, time.monotonic() - t0
        if not chunk:
            return out, time.monotonic() - t0
        out += chunk


def _json_body(raw: bytes) -> dict:
    return json.loads(raw.split(b"\r\n\r\n", 1)[1])


def _health_latencies(url: str, n: int) -> list[float]:
    out = []
    with httpx.Client(base_url=url) as c:
        for _ in range(n):
            t = time.perf_counter()
            assert c.get("/health").status_code == 200
            out.append(time.perf_counter() - t)
            time.sleep(0.03)
    return out


# -- E: slow clients -------------------------------------------------------------------------------
def test_headers_at_one_byte_per_second_are_cut_off_while_health_stays_fast(server):
    results: list[tuple[float, bytes]] = []

    def slowloris() -> None:
        with socket.create_connection(_addr(server.url)) as s:
            t0 = time.monotonic()
            got = b""
            for b in b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 100:
                try:
                    s.sendall(bytes([b]))
                except OSError:
                    break
                s.settimeout(1.0)  # 1 byte/s, watching for the server's answer meanwhile
                try:
                    chunk = s.recv(4096)
                except (socket.timeout, TimeoutError):
                    continue
                except OSError:
                    break
                got += chunk
                if not chunk or got.endswith(b"}"):
                    break
            results.append((time.monotonic() - t0, got))

    threads = [threading.Thread(target=slowloris) for _ in range(4)]
    for t in threads:
        t.start()
    lat = _health_latencies(server.url, 20)
    for t in threads:
        t.join()
    for closed_after, raw in results:
        assert raw.startswith(b"HTTP/1.1 408"), raw[:200]
        assert _json_body(raw)["code"] == "request_timeout" and _json_body(raw)["field"] == "headers"
        assert closed_after <= HEADER_S + 0.5, closed_after
    assert float(np.percentile(lat, 95)) < 0.1, lat


def test_a_body_shorter_than_its_content_length_gets_408(server):
    with socket.create_connection(_addr(server.url)) as s:
        s.sendall(b"POST /encode HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 1000\r\n\r\n{\"points\": [[0,")
        raw, closed_after = _read_all(s, BODY_S + 3)
    assert raw.startswith(b"HTTP/1.1 408"), raw[:200]
    body = _json_body(raw)
    assert body["code"] == "request_timeout" and body["field"] == "body"
    assert closed_after <= BODY_S + 1.0


def test_idle_keep_alive_and_never_used_connections_are_closed(server):
    with socket.create_connection(_addr(server.url)) as s:
        s.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        raw, closed_after = _read_all(s, KEEPALIVE_S + 3)
    assert raw.startswith(b"HTTP/1.1 200") and closed_after <= KEEPALIVE_S + 1.0
    with socket.create_connection(_addr(server.url)) as s:  # opened, nothing sent
        raw, closed_after = _read_all(s, HEADER_S + 3)
    assert raw == b"" and closed_after <= HEADER_S + 1.0


@pytest.mark.parametrize("value", [b"abc", b"-5"])
def test_malformed_content_length_gets_the_json_error(server, value):
    with socket.create_connection(_addr(server.url)) as s:
        s.sendall(b"POST /encode HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
                  + value + b"\r\n\r\n{}")
        raw, _ = _read_all(s, 3)
    assert raw.startswith(b"HTTP/1.1 400"), raw[:200]
    body = _json_body(raw)
    assert body["code"] == "bad_request" and body["field"] == "Content-Length", body


def test_connections_beyond_the_cap_get_503_and_the_server_recovers(server):
    # all opened at once: an unused connection is closed after HEADER_S anyway
    held = [socket.create_connection(_addr(server.url)) for _ in range(MAX_CONN + 2)]
    refused = None
    try:
        time.sleep(0.2)
        for i, s in enumerate(held):
            s.setblocking(False)
            try:
                data = s.recv(4096)
            except BlockingIOError:
                continue
            refused = (i, data)
            break
    finally:
        for s in held:
            s.close()
    assert refused is not None, "no connection was refused"
    i, data = refused
    assert i <= MAX_CONN and data.startswith(b"HTTP/1.1 503"), data[:200]
    assert _json_body(data)["code"] == "overloaded"
    time.sleep(0.2)
    assert httpx.get(server.url + "/health").status_code == 200


# -- D: memory ---------------------------------------------------------------------------------------
def _cloud(rng, n=10_000) -> np.ndarray:
    # spread out so that the 3 mm scene copy keeps most points: ~160 kB per session
    return np.c_[rng.uniform(-0.3, 0.3, (n, 2)), rng.uniform(0, 0.2, n)].astype(np.float32)


def test_session_bytes_track_rss_and_eviction_bounds_it(server):
    rng = np.random.default_rng(1)
    with GraspClient(server.url) as c:
        c.encode(_cloud(rng), centers=[[0, 0, 0.1]], plane=[0, 0, 1, 0])  # allocator warm-up
        m0 = c.metrics()
        rss0, held0 = _metric(m0, "equigq_process_rss_bytes"), _metric(m0, "equigq_session_bytes")
        for _ in range(25):  # ~4 MB: under the 8 MB budget
            s = c.encode(_cloud(rng), centers=[[0, 0, 0.1]], plane=[0, 0, 1, 0])
        m1 = c.metrics()
        held = _metric(m1, "equigq_session_bytes") - held0
        grew = _metric(m1, "equigq_process_rss_bytes") - rss0
        per = c.get_session(s).bytes
        # the scene copy dominates: ~10k points x (12 B + 4 B labels) counted, not just the crops
        assert per > 100_000
        # the budget counts what RSS sees (measured 16.2 MB counted vs 16.1 MB RSS for 100)
        assert 0.5 <= grew / held <= 1.5 + SLACK_MB * 2**20 / held, (grew, held)
        for _ in range(50):  # ~8 MB more: evictions
            c.encode(_cloud(rng), centers=[[0, 0, 0.1]], plane=[0, 0, 1, 0])
        m2 = c.metrics()
        assert _metric(m2, "equigq_session_evictions") > 0
        assert _metric(m2, "equigq_session_bytes") <= BUDGET_MB * 2**20
        grew = _metric(m2, "equigq_process_rss_bytes") - rss0
        assert grew <= (1.2 * BUDGET_MB + SLACK_MB) * 2**20, grew / 2**20
        assert _metric(m2, "equigq_malloc_trims") > 0


# -- work bounds -------------------------------------------------------------------------------------
LONG_CEM = {"iterations": 100, "samples": 1024, "seeds_per_crop": 64}


def _raw_plan(url: str, session_id: str) -> socket.socket:
    body = json.dumps({"session_id": session_id, "method": "cem", "cem": LONG_CEM, "admissibility": NO_SCENE_TESTS,
                       "top_k": 1}).encode()
    s = socket.create_connection(_addr(url))
    s.sendall(b"POST /plan HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: "
              + str(len(body)).encode() + b"\r\n\r\n" + body)
    return s


def _await_depth(c: GraspClient, depth: int, limit_s: float = 30.0) -> None:
    t_end = time.perf_counter() + limit_s
    while _metric(c.metrics(), "equigq_queue_depth") < depth:
        assert time.perf_counter() < t_end, f"the worker never held {depth} jobs"
        time.sleep(0.02)


def test_jobs_of_clients_that_left_are_skipped_or_stopped(server):
    with GraspClient(server.url) as c:
        sess = c.encode(blob(np.random.default_rng(0)), centers=[[0, 0, 0]])
        m0 = c.metrics()
        t = time.perf_counter()
        c.plan(sess, cem={**LONG_CEM, "iterations": 10}, admissibility=NO_SCENE_TESTS, top_k=1)
        per_iter = (time.perf_counter() - t) / 10
        # wait on the worker's own queue gauge, not on fixed sleeps: a loaded CI machine may take
        # longer than any sleep to parse a request and hand its job to the worker
        running = _raw_plan(server.url, sess.session_id)
        _await_depth(c, 1)
        queued = _raw_plan(server.url, sess.session_id)
        _await_depth(c, 2)
        queued.close()  # left while waiting: never started
        running.close()  # left while running: stopped at its next iteration
        t0 = time.perf_counter()
        c.score(sess, np.eye(4)[None])  # the worker is free again long before 100 iterations
        waited = time.perf_counter() - t0
        m1 = c.metrics()
    assert _metric(m1, "equigq_jobs_skipped") - _metric(m0, "equigq_jobs_skipped") == 1
    assert _metric(m1, "equigq_jobs_stopped") - _metric(m0, "equigq_jobs_stopped") == 1
    assert waited < 0.5 * 100 * per_iter, (waited, per_iter)
