"""Prometheus metrics, one registry per app (several apps live in one test process), and the
request-id middleware that lets a robot cell's log line be matched with the server's.

The request middleware is plain ASGI (no ``BaseHTTPMiddleware``: it would copy every body and
add per-request tasks). Route labels use the path template (``/sessions/{session_id}``) so that
session ids never explode the label set.
"""
from __future__ import annotations

import re
import time
import uuid
from typing import Any, Callable

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest

from service.worker import JobStats

__all__ = ["Metrics", "MetricsMiddleware", "RequestIdMiddleware"]

_LATENCY = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("equigq_requests_total", "HTTP requests", ["method", "route", "status"], registry=r)
        self.latency = Histogram("equigq_request_seconds", "HTTP request latency", ["route"], buckets=_LATENCY,
                                 registry=r)
        self.queue_wait = Histogram("equigq_queue_wait_seconds", "time a job waited for the inference worker",
                                    ["kind"], buckets=_LATENCY, registry=r)
        self.compute = Histogram("equigq_compute_seconds", "worker time per job", ["kind"], buckets=_LATENCY,
                                 registry=r)
        self.batch_requests = Histogram("equigq_batch_requests", "/score requests fused into one forward pass",
                                        buckets=(1, 2, 3, 4, 6, 8, 12, 16, 32, 64), registry=r)
        self.batch_poses = Histogram("equigq_batch_poses", "poses per fused forward pass",
                                     buckets=(1, 16, 64, 256, 1024, 1536, 4096, 10_000, 20_000, 50_000), registry=r)
        self.poses = Counter("equigq_poses_scored_total", "poses scored by /score", registry=r)
        self.sessions = Gauge("equigq_sessions", "sessions held", registry=r)
        self.session_bytes = Gauge("equigq_session_bytes", "bytes sessions hold as the budget counts them (measured "
                                   "buffers: crops, features, scene cloud + labels; plus overhead)", registry=r)
        self.rss = Gauge("equigq_process_rss_bytes", "resident set size of the server process", registry=r)
        self.trims = Gauge("equigq_malloc_trims", "malloc_trim calls so far (glibc)", registry=r)
        self.trim_released = Gauge("equigq_malloc_trim_released_bytes", "RSS given back by malloc_trim so far",
                                   registry=r)
        self.jobs_skipped = Gauge("equigq_jobs_skipped", "jobs never started because their client had left",
                                  registry=r)
        self.jobs_stopped = Gauge("equigq_jobs_stopped", "jobs stopped early (client left or time budget spent)",
                                  registry=r)
        self.evictions = Gauge("equigq_session_evictions", "sessions evicted by the byte budget so far", registry=r)
        self.expirations = Gauge("equigq_session_expirations", "sessions expired by the idle TTL so far", registry=r)
        self.queue_depth = Gauge("equigq_queue_depth", "jobs queued or running on the inference worker", registry=r)
        # 503s (queue full / waited too long) are equigq_requests_total{status="503"}

    def bind(self, store: Any, worker: Any, trimmer: Any = None) -> None:
        """Gauges read live state at scrape time (no bookkeeping on the hot path)."""
        from service.memory import rss_bytes

        self.rss.set_function(rss_bytes)
        if trimmer is not None:
            self.trims.set_function(lambda: trimmer.trims)
            self.trim_released.set_function(lambda: trimmer.released_bytes)
        self.jobs_skipped.set_function(lambda: worker.skipped)
        self.jobs_stopped.set_function(lambda: worker.stopped)
        self.sessions.set_function(lambda: len(store))
        self.session_bytes.set_function(lambda: store.bytes_held)
        self.evictions.set_function(lambda: store.evicted)
        self.expirations.set_function(lambda: store.expired)
        self.queue_depth.set_function(lambda: worker.depth)

    # WorkerObserver ---------------------------------------------------------------------------
    def observe_job(self, kind: str, stats: JobStats) -> None:
        self.queue_wait.labels(kind).observe(stats.queue_wait_ms / 1e3)
        self.compute.labels(kind).observe(stats.compute_ms / 1e3)

    def observe_batch(self, n_requests: int, n_poses: int, seconds: float) -> None:
        self.batch_requests.observe(n_requests)
        self.batch_poses.observe(n_poses)
        self.poses.inc(n_poses)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class MetricsMiddleware:
    """Counts and times every HTTP request by method, route template and status."""

    def __init__(self, app: Callable, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = {"code": 500}

        async def _send(message: dict) -> None:
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, _send)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(scope["method"], template, str(status["code"])).inc()
            self.metrics.latency.labels(template).observe(time.perf_counter() - start)


_REQUEST_ID = re.compile(rb"^[A-Za-z0-9._-]{1,64}$")


class RequestIdMiddleware:
    """Echo the caller's ``X-Request-ID`` (if sane) or a fresh one on every response, and put it
    in ``scope["state"]["request_id"]`` for logs."""

    def __init__(self, app: Callable) -> None:
        self.app = app

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        given = dict(scope.get("headers", [])).get(b"x-request-id")
        rid = given if given and _REQUEST_ID.match(given) else uuid.uuid4().hex.encode()
        scope.setdefault("state", {})["request_id"] = rid.decode()

        async def _send(message: dict) -> None:
            if message["type"] == "http.response.start":
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid)]
            await send(message)

        await self.app(scope, receive, _send)
