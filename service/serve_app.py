"""Ray Serve deployment: ``create_app``'s FastAPI app as a Serve ingress, N replicas that share
one Redis session store (``EQUIGQ_SESSION_STORE``). Needs the optional extra: ``pip install '.[scale]'``.

Locally (one machine; Ray's GCS defaults to port 6379, so give it another when Redis is local)::

    redis-server --port 6379 --save '' &
    ray start --head --port 6380 --num-cpus 2 --include-dashboard false
    EQUIGQ_SESSION_STORE=redis://127.0.0.1:6379/0 serve run service.serve_app:build
    serve run deploy/serve.yaml          # the same from the config file a cluster uses

On a cluster: ``serve deploy deploy/serve.yaml`` against the head node (deploy/README.md).

**Batching: the service's own worker, not** ``@serve.batch``. Serve routes each HTTP request to
one replica, and each replica runs the unchanged app: its :class:`service.worker.InferenceWorker`
(the one torch thread of the process) fuses every queued ``/score`` of any session into one
forward pass, and serialises encodes and plans with them. ``@serve.batch`` batches calls of one
async method within a replica too, so it would batch nothing more; it would need the torch calls
moved onto the replica's event loop or a second thread pool, and it has none of the worker's
back-pressure (queue bound, queue timeout, 503 + Retry-After), skipped jobs of departed clients,
time budgets or encode/score ordering. What batching buys under Serve is measured in
bench/RESULTS.md ("Scale-out"). ``max_ongoing_requests`` is raised to the worker's queue size so
that concurrent requests reach the replica's worker (Serve's default, 5, would queue them in the
proxy, where nothing fuses them).

Replica health: Serve's ``check_health`` restarts a replica whose inference thread died (a
restart fixes that); a Redis that does not answer is *not* a failed check (a restart would not
bring it back): ``/ready`` answers 503 ``store_unavailable`` and session calls 503, as under uvicorn.
"""
from __future__ import annotations

import logging
from typing import Any

from ray import serve

from service.main import create_app
from service.settings import Settings

__all__ = ["EquiGQDeployment", "build"]


@serve.deployment(
    name="equigq",
    num_replicas=2,
    # one replica = one inference thread: give it a core (EQUIGQ_TORCH_THREADS=1) or a GPU (num_gpus)
    ray_actor_options={"num_cpus": 1},
    max_ongoing_requests=64,  # = EQUIGQ_QUEUE_SIZE's default; the worker answers 503 beyond its queue
    health_check_period_s=10,
    health_check_timeout_s=30,
    graceful_shutdown_timeout_s=35,  # > EQUIGQ_SHUTDOWN_GRACE_S: in-flight requests finish
)
@serve.ingress()
class EquiGQDeployment:
    """One replica: the service app, built on the replica from ``EQUIGQ_*`` (the runtime_env's
    env_vars) overridden by ``settings`` (field names of :class:`service.settings.Settings`)."""

    def __init__(self, settings: dict[str, Any] | None = None) -> None:
        self.settings = Settings(**(settings or {}))
        log = logging.getLogger("equigq")
        if not log.handlers:  # Serve configures its own loggers only; ours would reach nobody below WARNING
            h = logging.StreamHandler()
            h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
            log.addHandler(h)
            log.setLevel(self.settings.log_level.upper())
        if self.settings.session_store is None:
            # each replica would keep its own sessions: a session encoded on one is a 404 on the next
            raise ValueError("session_store: replicas must share a session store; set "
                             "EQUIGQ_SESSION_STORE=redis://host:port/db (or session_store=...)")

    def __serve_build_asgi_app__(self):
        return create_app(self.settings)

    def check_health(self) -> None:
        worker = self.app.state.worker
        if worker.evaluator is not None and not worker.alive:
            raise RuntimeError("the inference thread is not running")


def build(args: dict[str, Any]) -> serve.Application:
    """Application builder: ``serve run service.serve_app:build session_store=redis://... torch_threads=1``;
    every argument is a Settings field, validated here so that a typo fails at ``serve run``."""
    settings = dict(args)
    unknown = sorted(set(settings) - set(Settings.model_fields))
    if unknown:
        raise ValueError(f"{unknown[0]}: not a service setting (service/README.md, Settings)")
    Settings(**settings)  # fail fast, naming the field, before any replica starts
    return EquiGQDeployment.bind(settings)
