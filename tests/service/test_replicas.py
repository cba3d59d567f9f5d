"""Two replicas as two real ``equigq serve`` processes (uvicorn, separate interpreters) sharing one
real ``redis-server``: what a deployment behind a load balancer does. The in-process pair of
test_redis_store.py checks the store's semantics; this checks them across process boundaries,
through the SDK, under concurrent robots, and the Idempotency-Key lease between replicas."""
from __future__ import annotations

import shutil
import threading
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from clients import GraspClient
from tests.service.helpers import NO_SCENE_TESTS, RedisProc, blob, box_on_table, top_down_poses, uvicorn_server

pytest.importorskip("redis", reason="the Redis store needs the 'redis' package: pip install '.[scale]'")
if shutil.which("redis-server") is None:
    pytest.skip("redis-server not installed (make os-deps installs Debian's redis-server)", allow_module_level=True)


@pytest.fixture(scope="module")
def shared(tmp_path_factory, tiny_weights):
    """Redis + replicas A and B; a ~one-session local cache, so B really reads what A wrote."""
    rds = RedisProc()
    rds.start()
    env = {"EQUIGQ_WEIGHTS": str(tiny_weights), "EQUIGQ_WARMUP": "false", "EQUIGQ_TORCH_THREADS": "1",
           "EQUIGQ_SESSION_STORE": rds.url, "EQUIGQ_SESSION_CACHE_MB": "0.05", "EQUIGQ_LOG_LEVEL": "warning"}
    tmp = tmp_path_factory.mktemp("replicas")
    try:
        with uvicorn_server(tmp, env) as a, uvicorn_server(tmp, env) as b:
            yield rds, a, b
    finally:
        rds.kill()


def test_encode_on_a_score_and_plan_on_b(shared):
    rds, a, b = shared
    pts = box_on_table(np.random.default_rng(0))
    poses = top_down_poses(np.random.default_rng(1), 64, center=(0.0, 0.0, 0.05))
    with GraspClient(a.url) as ca, GraspClient(b.url) as cb:
        s = ca.encode(pts, plane=[0, 0, 1, 0])
        on_a, on_b = ca.score(s, poses), cb.score(s, poses)
        for k in ("quality", "collision", "score"):
            np.testing.assert_array_equal(getattr(on_a, k), getattr(on_b, k))
        assert np.ptp(on_a.score) > 0
        pa = ca.plan(s, method="rank", top_k=3, admissibility=NO_SCENE_TESTS, seed=0)
        pb = cb.plan(s, method="rank", top_k=3, admissibility=NO_SCENE_TESTS, seed=0)
        assert len(pa.grasps) == 3
        np.testing.assert_array_equal([g.matrix for g in pa.grasps], [g.matrix for g in pb.grasps])
        np.testing.assert_array_equal([g.score for g in pa.grasps], [g.score for g in pb.grasps])
        assert s.reencodes == 0
        cb.delete_session(s)
        assert f"equigq:s:{s.session_id}".encode() not in rds.session_keys()


def test_concurrent_robots_on_two_replicas_lose_no_session(shared):
    """Six robots, each with its own SDK clients, alternate replicas call by call."""
    rds, a, b = shared
    poses = top_down_poses(np.random.default_rng(2), 32)
    errors: list[BaseException] = []

    def robot(i: int) -> tuple[str, int, list[np.ndarray]]:
        with GraspClient(a.url) as ca, GraspClient(b.url) as cb:
            first, second = (ca, cb) if i % 2 else (cb, ca)
            s = first.encode(blob(np.random.default_rng(100 + i)), centers=[[0, 0, 0], [0.02, 0, 0]])
            scores = []
            for k in range(6):
                scores.append((second if k % 2 == 0 else first).score(s, poses).score)
            return s.session_id, s.reencodes, scores

    with ThreadPoolExecutor(6) as pool:
        futs = [pool.submit(robot, i) for i in range(12)]
        done = []
        for f in futs:
            try:
                done.append(f.result())
            except BaseException as e:  # noqa: BLE001 - reported below with the others
                errors.append(e)
    assert not errors, errors
    assert [n for _, n, _ in done] == [0] * 12  # no call found its session gone (the SDK would re-encode)
    for _, _, scores in done:
        for sc in scores[1:]:
            np.testing.assert_array_equal(sc, scores[0])  # same numbers on either replica, every time
    assert len({sid for sid, _, _ in done}) == 12
    keys = rds.session_keys()
    assert all(f"equigq:s:{sid}".encode() in keys for sid, _, _ in done)


def test_idempotency_key_in_flight_on_the_other_replica(shared):
    """The same keyed /encode sent to A and B at once (a retry that a balancer sent elsewhere while
    the first still runs): one encode, one session, both answers name it."""
    rds, a, b = shared
    pts = box_on_table(np.random.default_rng(3), n_table=12_000, n_box=4_000).tolist()  # slow enough to overlap
    for attempt in range(3):
        key = f"robot-3-pick-{attempt:04d}"
        before = rds.session_keys()
        gate = threading.Barrier(4)

        def send(url: str) -> httpx.Response:
            gate.wait()
            return httpx.post(url + "/encode", json={"points": pts}, headers={"Idempotency-Key": key}, timeout=60)

        with ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(send, [a.url, b.url, a.url, b.url]))
        assert [r.status_code for r in answers] == [200] * 4, [r.text for r in answers]
        assert len({r.json()["session_id"] for r in answers}) == 1
        assert len(rds.session_keys() - before) == 1  # the others waited on the lease, did not encode
        assert rds.client().exists(f"equigq:l:{key}") == 0  # the lease is released, not left to expire
