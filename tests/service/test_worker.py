"""The inference worker: one thread, bounded queue, micro-batching across sessions, drain on stop."""
from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from model import GraspEvaluator
from service.errors import InvalidInput, NotReady, Overloaded
from service.worker import InferenceWorker
from tests.service.helpers import blob, top_down_poses


@pytest.fixture(scope="module")
def ev(tiny_weights):
    return GraspEvaluator.load(tiny_weights)


def _worker(ev, **kw) -> InferenceWorker:
    w = InferenceWorker(lambda: ev, **{"queue_size": 16, "max_batch_poses": 10_000, **kw})
    w.start()
    asyncio.run(w.wait_loaded(30))
    return w


def _encodings(ev, n):
    rng = np.random.default_rng(0)
    return [ev.encode(blob(rng, 600, (0.1 * i, 0, 0)), np.array([[0.1 * i, 0, 0]], np.float32)) for i in range(n)]


def test_concurrent_scores_from_different_sessions_share_one_pass(ev):
    w = _worker(ev)
    encs = _encodings(ev, 4)
    poses = [top_down_poses(np.random.default_rng(i), 3 + i, center=(0.1 * i, 0, 0)) for i in range(4)]
    gate = threading.Event()
    thread_ids = set()

    async def main():
        # Hold the worker so that the four requests queue up behind it, as under load.
        blocker = asyncio.create_task(w.call(lambda e: gate.wait(10)))
        await asyncio.sleep(0.05)
        jobs = [asyncio.create_task(w.score(e, P[:, :3, :3], P[:, :3, 3])) for e, P in zip(encs, poses)]
        await asyncio.sleep(0.05)
        assert w.depth == 5
        gate.set()
        await blocker
        return await asyncio.gather(*jobs)

    results = asyncio.run(main())
    w.stop()
    for (out, stats), e, P in zip(results, encs, poses):
        assert stats.batch_requests == 4 and stats.batch_poses == sum(len(p) for p in poses)
        alone = ev.score(e, P[:, :3, :3], P[:, :3, 3])
        np.testing.assert_allclose(out.score, alone.score, atol=1e-5)
        assert len(out.score) == len(P)
    assert w.batches == 2  # the blocker, then one fused pass


def test_full_queue_is_overloaded_not_a_hang(ev):
    w = _worker(ev, queue_size=2, retry_after_s=3)
    gate = threading.Event()

    async def main():
        a = asyncio.create_task(w.call(lambda e: gate.wait(10)))
        b = asyncio.create_task(w.call(lambda e: 1))
        await asyncio.sleep(0.05)
        with pytest.raises(Overloaded) as exc:
            await asyncio.wait_for(w.call(lambda e: 2), 1.0)
        gate.set()
        return exc.value, await a, await b

    err, _, (value, _) = asyncio.run(main())
    w.stop()
    assert err.status_code == 503 and err.headers["Retry-After"] == "3" and value == 1


def test_queue_wait_timeout_is_overloaded_and_job_skipped(ev):
    w = _worker(ev, queue_timeout_s=0.2)
    gate = threading.Event()
    ran = []

    async def main():
        a = asyncio.create_task(w.call(lambda e: gate.wait(10)))
        await asyncio.sleep(0.05)
        with pytest.raises(Overloaded):
            await w.call(lambda e: ran.append(1))
        gate.set()
        await a
        await w.call(lambda e: None)  # the worker is alive and the timed-out job was dropped

    asyncio.run(main())
    w.stop()
    assert ran == []


def test_bad_request_in_a_fused_batch_fails_alone(ev):
    w = _worker(ev)
    enc = _encodings(ev, 1)[0]
    P = top_down_poses(np.random.default_rng(0), 4)
    gate = threading.Event()

    async def main():
        blocker = asyncio.create_task(w.call(lambda e: gate.wait(10)))
        await asyncio.sleep(0.05)
        good = asyncio.create_task(w.score(enc, P[:, :3, :3], P[:, :3, 3]))
        bad = asyncio.create_task(w.score(enc, P[:, :3, :3], P[:, :3, 3], crop=5))  # out of range
        await asyncio.sleep(0.05)
        gate.set()
        await blocker
        return await asyncio.gather(good, bad, return_exceptions=True)

    good, bad = asyncio.run(main())
    w.stop()
    assert isinstance(bad, InvalidInput) and bad.field == "crop"
    np.testing.assert_allclose(good[0].score, ev.score(enc, P[:, :3, :3], P[:, :3, 3]).score, atol=1e-6)


def test_stop_drains_queued_jobs_then_refuses(ev):
    w = _worker(ev)
    gate = threading.Event()
    done = []

    async def main():
        loop = asyncio.get_running_loop()
        jobs = [asyncio.create_task(w.call(lambda e: gate.wait(10)))]
        jobs += [asyncio.create_task(w.call(lambda e, i=i: done.append(i))) for i in range(3)]
        await asyncio.sleep(0.05)
        stopper = loop.run_in_executor(None, w.stop, 10)
        await asyncio.sleep(0.05)
        with pytest.raises(NotReady):
            await w.call(lambda e: None)
        gate.set()
        assert await stopper is True
        await asyncio.gather(*jobs)

    asyncio.run(main())
    assert done == [0, 1, 2]


def test_torch_runs_only_on_the_worker_thread(ev):
    seen = []
    w = _worker(ev)
    asyncio.run(w.call(lambda e: seen.append(threading.current_thread().name)))
    w.stop()
    assert seen == ["equigq-inference"]
