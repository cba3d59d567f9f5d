"""The app factory. ``create_app(settings)`` wires settings, session store, inference worker and
metrics onto ``app.state``; the lifespan loads the weights on the worker thread, warms up, sweeps
expired sessions, and on shutdown drains the queue before the process exits.

``uvicorn --factory service.main:create_app`` or ``equigq serve`` run it.
"""
from __future__ import annotations

import asyncio
import contextlib
import logging
from types import SimpleNamespace
from typing import Any, AsyncIterator

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from clients import wire
from service.errors import EquiGQError, install_handlers
from service.jobs import warmup
from service.memory import Trimmer
from service.metrics import Metrics, MetricsMiddleware, RequestIdMiddleware
from service.precision import choose_precision
from service.routers import api_router
from service.server import CancelledAs503Middleware
from service.viewer import ViewTokens
from service.routers.operations import RANDOM_INIT_WARNING, _version
from service.schemas import EncodeRequest, PlanRequest, ScoreRequest
from service.stores import Store, make_store
from service.settings import Settings, get_settings
from service.worker import InferenceWorker

__all__ = ["create_app"]

log = logging.getLogger("equigq.service")

DESCRIPTION = f"""
Score 6-DoF parallel-jaw grasps against point-cloud crops encoded **once** (EquiGQNet).

Flow: `POST /encode` a cloud -> `session_id`; then `POST /score` any number of poses, or
`POST /plan` (CEM / ranking) against it. Poses are `T_world_grasp` (4x4 row-major, or position +
quaternion xyzw); metres; world frame, +Z up unless `up` says otherwise.

**Transports.** JSON (`application/json`) or the binary form `{wire.MSGPACK}`: a msgpack map with
the same field names, where any array may be an *ndarray map*
`{{"dtype": "<f4", "shape": [M, 4, 4], "data": <bin, C-order little-endian>}}` (dtypes `<f4 <f8 <i4
<i8`). Send `Content-Type: {wire.MSGPACK}` for binary requests and `Accept: {wire.MSGPACK}` for
binary responses (arrays come back as `<f4` ndarray maps). The Python SDK uses it by default.

**Errors** are `{{"code", "detail", "field"}}`: 401 `unauthorized`, 404 `session_not_found`,
413 `payload_too_large`, 415 `unsupported_media_type`, 422 `invalid_input` / `no_crops`,
503 `overloaded` / `not_ready` / `shutting_down` (with `Retry-After`; the last when a request was
still running at the end of the graceful-shutdown timeout), 504 `deadline_exceeded` (a job ran past the
server's time budget). From the HTTP layer, in the same format: 400 `bad_request` (malformed
request line, headers or Content-Length), 408 `request_timeout` (headers or body too slow).

**Auth.** When the server has `EQUIGQ_API_KEYS`, every route but `/health` and `/ready` needs
`X-API-Key`.
"""


async def _sweep(store: Store, trimmer: Trimmer, every_s: float) -> None:
    while True:
        await asyncio.sleep(every_s)
        n = store.sweep()
        if n:
            log.info("expired %d idle session(s)", n)
        # an idle server gets no after-job trim: give back what the expired sessions held now
        await asyncio.to_thread(trimmer.maybe_trim)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """Generated schema plus the request bodies that routes read by hand (JSON and msgpack)."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    # routes answer msgpack to `Accept: application/msgpack` (transport.respond): same schema
    for path_item in schema.get("paths", {}).values():
        for op in path_item.values():
            content = op.get("responses", {}).get("200", {}).get("content", {})
            if "application/json" in content and op.get("operationId") in _BINARY_OPS:
                for media in wire.BINARY_TYPES:
                    content[media] = {**content["application/json"], "description": _BINARY_RESPONSE}
    for model in (EncodeRequest, ScoreRequest, PlanRequest):
        s = model.model_json_schema(ref_template="#/components/schemas/{model}")
        comps.update(s.pop("$defs", {}))
        comps[model.__name__] = s
    app.openapi_schema = schema
    return schema


_BINARY_OPS = {"encode", "get_session", "score", "plan"}
_BINARY_RESPONSE = ("sent for Accept: application/msgpack: the same fields, arrays as <f4 ndarray maps "
                    "{dtype, shape, data}")


def _load(settings: Settings, precision: SimpleNamespace):
    """Runs on the inference thread (torch stays there, parameter count included), and so does the
    precision probe: its timings are those of the thread and thread count that will serve."""
    from model import GraspEvaluator

    ev = GraspEvaluator.load(settings.weights, config=None if settings.weights else settings.model_name,
                             seed=settings.seed, random_init=settings.random_init)
    log.info("loaded %s (weights %s, %d parameters, device %s)", ev.name, ev.weights_id, ev.n_parameters, ev.device)
    ev, decision = choose_precision(settings.precision, ev)
    precision.decision = decision
    log.info("%s", decision.summary())
    return ev


def create_app(settings: Settings | None = None) -> FastAPI:
    """A ready-to-serve app; ``settings`` default to the environment (``get_settings()``)."""
    settings = settings or get_settings()
    # filled on the worker thread by the loader, read by /ready and /info
    precision = SimpleNamespace(decision=None)
    metrics = Metrics()
    trimmer = Trimmer(int(settings.trim_slack_mb * 2**20))
    store = make_store(settings, on_free=trimmer.freed)
    worker = InferenceWorker(
        lambda: _load(settings, precision), queue_size=settings.queue_size, max_batch_poses=settings.max_batch_poses,
        batch_window_ms=settings.batch_window_ms, queue_timeout_s=settings.queue_timeout_s,
        retry_after_s=settings.retry_after_s, warmup=warmup if settings.warmup else None,
        torch_threads=settings.torch_threads, observer=metrics, job_budget_s=settings.job_time_budget_s,
        after_job=trimmer.maybe_trim)
    metrics.bind(store, worker, trimmer)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        log.info("settings: %s", settings.public_dict())
        ping = getattr(store, "ping", None)
        if ping is not None:
            try:  # a Redis that is down now may be up by the first request: serve, answering 503 meanwhile
                ping()
                log.info("session store: %s", store.where())
            except EquiGQError:
                log.warning("session store %s unreachable at start-up: session calls answer 503 store_unavailable "
                            "until it is back", store.where())
        worker.start()
        await worker.wait_loaded()
        ev = worker.evaluator
        log.info("serving %s (weights %s)", ev.name, ev.weights_id)
        if ev.is_random_init:
            log.warning("%s", RANDOM_INIT_WARNING.upper())
        sweeper = asyncio.create_task(_sweep(store, trimmer, min(30.0, max(0.05, settings.session_ttl_s / 4))))
        try:
            yield
        finally:
            sweeper.cancel()
            # uvicorn has already waited for in-flight requests; finish whatever is still queued.
            drained = await asyncio.to_thread(worker.stop, settings.shutdown_grace_s)
            if not drained:
                log.warning("inference worker still busy after %.0f s; exiting anyway", settings.shutdown_grace_s)
            store.clear()

    app = FastAPI(title="EquiGQNet grasp-scoring service", version=_version(), description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings, app.state.store, app.state.worker, app.state.metrics = settings, store, worker, metrics
    app.state.trimmer = trimmer
    app.state.precision = precision
    app.state.view_tokens = ViewTokens(settings.view_token_ttl_s)
    install_handlers(app)
    app.include_router(api_router)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    app.add_middleware(RequestIdMiddleware)
    app.add_middleware(CancelledAs503Middleware, retry_after_s=max(1, round(settings.retry_after_s)))
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    return app
