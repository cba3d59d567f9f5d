"""`equigq bench service --replicas 1,2`: the same robot load against 1 and against N replicas
that share one Redis (issue 15).

For each replica count it starts a fresh ``redis-server`` (no persistence) and that many
``equigq serve`` processes (``EQUIGQ_SESSION_STORE`` on it, ``EQUIGQ_TORCH_THREADS=1``: one
replica = one inference thread = one core), then runs ``robots`` closed-loop robot threads, each
with its own SDK clients, for ``duration_s``. One pick = encode a 2,300-point box-on-table cloud
with its plane, ``scores`` x /score of ``poses`` poses, one small CEM /plan, delete: the calls a
cell makes per pick. Every call goes to the next replica in turn (a round-robin balancer on the
client side, so no proxy process competes for the cores), so a session is encoded on one replica
and used on the others: the shared store is on the path of every call.

Reported per replica count: picks/s and requests/s, p50/p95 per endpoint, the worker's fused
batch sizes, errors; then:

* ``batching``: what the per-replica micro-batching worker buys (the reason it is kept under Ray
  Serve instead of ``@serve.batch``): ``robots`` threads sending only /score to one replica, with
  ``EQUIGQ_MAX_BATCH_POSES`` at its default (concurrent requests fused) and at ``poses`` (every
  request alone);
* ``store``: the Redis round trip per /score, measured where it happens: ``RedisSessionStore.get``
  on a cache hit (what a /score does) and on a miss, against ``SessionStore.get``, on a real
  session of the same cloud, and a Redis ``PING``.
"""
from __future__ import annotations

import contextlib
import json
import os
import platform
import shutil
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from bench.service import _free_port, _pct, _start_server
from tests.service.helpers import RedisProc, box_on_table, top_down_poses  # the test suite's scene, as the soak runs use

__all__ = ["main"]

CEM = {"iterations": 3, "samples": 32, "seeds_per_crop": 64}


def _cloud(rng: np.random.Generator) -> np.ndarray:
    """A table patch and one 4 x 6 x 5 cm box somewhere near the origin: 2,300 points, one crop."""
    return box_on_table(rng, center=tuple(rng.uniform(-0.05, 0.05, 2)))


def _poses(rng: np.random.Generator, m: int) -> np.ndarray:
    return top_down_poses(rng, m, center=(0.0, 0.0, 0.05))


@contextlib.contextmanager
def _redis() -> Iterator[tuple[str, int]]:
    if shutil.which("redis-server") is None:
        raise RuntimeError("redis-server not found: apt-get install redis-server (make os-deps)")
    r = RedisProc()
    r.start()
    try:
        yield r.url, r.proc.pid
    finally:
        r.kill()


@contextlib.contextmanager
def _replicas(n: int, env: dict[str, str]) -> Iterator[tuple[list[str], list[int]]]:
    tmp = Path(os.environ.get("TMPDIR", "/tmp"))
    ports = [_free_port() for _ in range(n)]
    with ThreadPoolExecutor(n) as pool:  # started side by side: each waits for its weights and /ready
        futs = [pool.submit(_start_server, "127.0.0.1", p, env, tmp / f"equigq-bench-scale-{p}.log") for p in ports]
    procs = [f.result() for f in futs if f.exception() is None]
    try:
        for f in futs:
            f.result()  # re-raises a start that failed, after the others are in `procs` to be stopped
        yield [f"http://127.0.0.1:{p}" for p in ports], [p.pid for p in procs]
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()


class _CpuMeter:
    """CPU seconds of the replicas, Redis and this (client) process over the measured window, and
    of the whole machine: which of them the cores went to."""

    def __init__(self, server_pids: list[int], redis_pid: int) -> None:
        import psutil

        self._groups = {"replicas": [psutil.Process(p) for p in server_pids], "redis": [psutil.Process(redis_pid)],
                        "client": [psutil.Process()]}
        self._psutil = psutil

    def _read(self) -> tuple[dict[str, float], Any]:
        used = {k: sum(sum(p.cpu_times()[:2]) for p in ps) for k, ps in self._groups.items()}
        return used, self._psutil.cpu_times()

    def start(self) -> None:
        self._t0, (self._u0, self._m0) = time.monotonic(), self._read()

    def stop(self) -> dict[str, float]:
        wall = time.monotonic() - self._t0
        u1, m1 = self._read()
        out = {f"{k}_cores": (u1[k] - self._u0[k]) / wall for k in u1}
        total = sum(m1) - sum(self._m0)
        idle = (m1.idle + m1.iowait) - (self._m0.idle + self._m0.iowait)
        out["machine_busy_cores"] = (total - idle) / total * (os.cpu_count() or 1)
        out["others_cores"] = out["machine_busy_cores"] - sum(out[f"{k}_cores"] for k in u1)
        return out


def _robot_load(urls: list[str], robots: int, duration_s: float, warmup_s: float, scores: int,
                poses: int, only_score: bool = False, meter: _CpuMeter | None = None) -> dict[str, Any]:
    from clients import GraspClient

    lat: dict[str, list[float]] = {"encode": [], "score": [], "plan": [], "delete": []}
    batch: list[int] = []
    errors: list[str] = []
    picks = [0]
    lock = threading.Lock()
    t_start = time.monotonic() + warmup_s
    t_end = t_start + duration_s

    def robot(k: int) -> None:
        rng = np.random.default_rng(1000 + k)
        clients = [GraspClient(u, max_retries=0) for u in urls]
        turn = k  # robots start on different replicas, then every call goes to the next one
        P = _poses(rng, poses)

        def nxt() -> Any:
            nonlocal turn
            turn += 1
            return clients[turn % len(clients)]

        try:
            s = nxt().encode(_cloud(rng), plane=[0, 0, 1, 0]) if only_score else None
            while time.monotonic() < t_end:
                rec = time.monotonic() >= t_start
                try:
                    times: dict[str, list[float]] = {k: [] for k in lat}
                    if not only_score:
                        t = time.perf_counter()
                        s = nxt().encode(_cloud(rng), plane=[0, 0, 1, 0])
                        times["encode"].append(time.perf_counter() - t)
                    fused = []
                    for _ in range(scores):
                        t = time.perf_counter()
                        out = nxt().score(s, P)
                        times["score"].append(time.perf_counter() - t)
                        fused.append(int(out.timings.get("batch_requests", 1)))
                    if not only_score:
                        t = time.perf_counter()
                        nxt().plan(s, method="cem", cem=CEM, top_k=3)
                        times["plan"].append(time.perf_counter() - t)
                        t = time.perf_counter()
                        nxt().delete_session(s)
                        times["delete"].append(time.perf_counter() - t)
                    if rec and time.monotonic() < t_end:
                        with lock:
                            for key, v in times.items():
                                lat[key].extend(v)
                            batch.extend(fused)
                            picks[0] += 1
                except Exception as e:  # counted: the target is none
                    with lock:
                        errors.append(repr(e)[:300])
        finally:
            for c in clients:
                c.close()

    threads = [threading.Thread(target=robot, args=(k,), daemon=True) for k in range(robots)]
    for t in threads:
        t.start()
    cpu: dict[str, float] = {}
    if meter is not None:
        time.sleep(max(0.0, t_start - time.monotonic()))
        meter.start()
        time.sleep(max(0.0, t_end - time.monotonic()))
        cpu = meter.stop()
    for t in threads:
        t.join()
    n_req = sum(len(v) for v in lat.values())
    res: dict[str, Any] = {"replicas": len(urls), "robots": robots, "duration_s": duration_s,
                           "picks": picks[0], "picks_per_s": picks[0] / duration_s, "requests": n_req,
                           "requests_per_s": n_req / duration_s, "errors": len(errors), "error_examples": errors[:3],
                           "score_batch_requests_mean": float(np.mean(batch)) if batch else None,
                           "cpu": cpu,
                           "endpoints": {k: {**_pct([1e3 * x for x in v]), "per_s": len(v) / duration_s}
                                         for k, v in lat.items() if v}}
    return res


def _store_cost(redis_url: str, weights: str | None, repeats: int = 2000) -> dict[str, Any]:
    """The Redis round trip a /score pays (cache hit: PEXPIRE + HGET v, pipelined) against the
    in-memory store, on a real session of the benchmark's cloud; a miss (transfer + decode) too."""
    import redis

    from model import GraspEvaluator
    from planners import find_crop_centers
    from planners.scene import observe_scene
    from service.memory import held_bytes
    from service.sessions import Session, SessionStore
    from service.stores import RedisSessionStore, dumps

    import torch

    torch.set_num_threads(1)  # as each replica
    ev = GraspEvaluator.load(weights, config=None if weights else "equigqnet")
    cloud = _cloud(np.random.default_rng(0))
    cc = find_crop_centers(cloud, up=(0, 0, 1), crop_radius=ev.crop_radius)
    enc = ev.encode(cloud, cc.centers)
    scene = observe_scene(cloud, None, up=(0, 0, 1), plane=[0, 0, 1, 0])
    inst = np.asarray(cc.instances, np.int64)
    s = Session(encoded=enc, centers=np.asarray(enc.centers, np.float32), n_raw=np.asarray(enc.n_raw),
                crop_source=cc.source, up=np.array([0.0, 0.0, 1.0]), weights_id=ev.weights_id,
                nbytes=held_bytes(enc, scene, inst), scene=scene, instances=inst)

    def timed(fn, n: int = repeats) -> dict[str, float]:
        fn()
        xs = []
        for _ in range(n):
            t = time.perf_counter()
            fn()
            xs.append(1e6 * (time.perf_counter() - t))
        a = np.asarray(xs)
        return {"p50_us": float(np.percentile(a, 50)), "p95_us": float(np.percentile(a, 95))}

    mem = SessionStore(2**30, 600)
    mem.add(s)
    rs = RedisSessionStore(redis_url, 2**30, 600, cache_bytes=2**26)
    rs.add(s)
    cold = RedisSessionStore(redis_url, 2**30, 600, cache_bytes=0)  # nothing fits: every get is a miss
    r = redis.Redis.from_url(redis_url)
    out = {"session_bytes": int(s.nbytes), "blob_bytes": len(dumps(s)),
           "redis_memory_usage_bytes": int(r.memory_usage(f"equigq:s:{s.id}")),
           "n_crops": len(enc), "memory_get": timed(lambda: mem.get(s.id)),
           "redis_get_hit": timed(lambda: rs.get(s.id)), "redis_get_miss": timed(lambda: cold.get(s.id), 500),
           "redis_ping": timed(r.ping)}
    rs.clear()
    cold.clear()
    return out


def main(*, replicas: tuple[int, ...] = (1, 2), robots: int = 8, duration_s: float = 60.0, warmup_s: float = 8.0,
         scores: int = 3, poses: int = 64, weights: str | None = None, batching: bool = True,
         out: str | None = None, quiet: bool = False) -> dict[str, Any]:
    """Run the benchmark; returns (and optionally writes as JSON) every figure it prints."""
    import torch

    say = (lambda *a: None) if quiet else print
    # fp32 as reported ("dtype"): under auto each replica would time bf16 itself and might choose otherwise
    env = {"EQUIGQ_TORCH_THREADS": "1", "EQUIGQ_LOG_LEVEL": "warning", "EQUIGQ_PRECISION": "fp32"}
    if weights:
        env["EQUIGQ_WEIGHTS"] = str(weights)
    machine = {"machine": platform.machine(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
               "torch": torch.__version__, "threads_per_replica": 1, "dtype": "float32", "robots": robots,
               "duration_s": duration_s, "scores_per_pick": scores, "poses": poses, "cem": CEM,
               "weights": weights or "shipped/default", "load_avg_1m_start": os.getloadavg()[0]}
    say("machine: " + ", ".join(f"{k}={v}" for k, v in machine.items()))
    results: dict[str, Any] = {"machine": machine, "runs": [], "batching": [], "store": None}
    for n in replicas:
        with _redis() as (url, rpid), _replicas(n, {**env, "EQUIGQ_SESSION_STORE": url}) as (urls, pids):
            say(f"{n} replica(s) up; {robots} robots for {warmup_s:.0f} + {duration_s:.0f} s")
            r = _robot_load(urls, robots, duration_s, warmup_s, scores, poses, meter=_CpuMeter(pids, rpid))
            if n == replicas[0]:
                results["store"] = _store_cost(url, weights)
        results["runs"].append(r)
        say(f"  {r['picks_per_s']:.2f} picks/s, {r['requests_per_s']:.1f} requests/s, errors {r['errors']}, "
            f"fused /score requests per pass {r['score_batch_requests_mean']:.2f}")
        say("  cores used: " + ", ".join(f"{k.removesuffix('_cores')} {v:.2f}" for k, v in r["cpu"].items()))
        for k, e in r["endpoints"].items():
            say(f"  {k:<7} p50 {e['p50_ms']:8.1f} ms  p95 {e['p95_ms']:8.1f} ms  {e['per_s']:6.2f}/s  (n={e['n']})")
    if batching:
        for mbp in (20_000, poses):
            with _redis() as (url, _), _replicas(1, {**env, "EQUIGQ_SESSION_STORE": url,
                                                     "EQUIGQ_MAX_BATCH_POSES": str(mbp)}) as (urls, _):
                r = _robot_load(urls, robots, duration_s / 2, warmup_s / 2, 1, poses, only_score=True)
            r["max_batch_poses"] = mbp
            results["batching"].append(r)
            e = r["endpoints"]["score"]
            say(f"batching (1 replica, /score only, EQUIGQ_MAX_BATCH_POSES={mbp}): {e['per_s']:.1f} /score/s, "
                f"p50 {e['p50_ms']:.1f} ms, p95 {e['p95_ms']:.1f} ms, fused {r['score_batch_requests_mean']:.2f}")
    st = results["store"]
    if st:
        say(f"store: session {st['session_bytes']} B measured, blob {st['blob_bytes']} B, Redis {st['redis_memory_usage_bytes']} B; "
            f"get p50: memory {st['memory_get']['p50_us']:.1f} us, Redis hit {st['redis_get_hit']['p50_us']:.1f} us, "
            f"miss {st['redis_get_miss']['p50_us']:.1f} us, PING {st['redis_ping']['p50_us']:.1f} us")
    base = results["runs"][0]["picks_per_s"]
    for r in results["runs"]:
        r["speedup_vs_first"] = r["picks_per_s"] / base if base else None
    machine["load_avg_1m_end"] = os.getloadavg()[0]
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(results, indent=2))
    return results
