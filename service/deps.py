"""Dependencies as ``Annotated`` aliases. Routers import no singletons: the settings, the
session store, the inference worker and the metrics live on ``app.state`` (built by
``create_app``) and arrive here."""
from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request, Security
from fastapi.security import APIKeyHeader

from service.errors import NotReady, Unauthorized
from service.metrics import Metrics
from service.stores import Store
from service.settings import Settings
from service.worker import InferenceWorker

__all__ = ["SettingsDep", "StoreDep", "WorkerDep", "MetricsDep", "EvaluatorDep", "require_api_key", "key_accepted",
           "ApiKey"]


def get_app_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_store(request: Request) -> Store:
    return request.app.state.store


def get_worker(request: Request) -> InferenceWorker:
    return request.app.state.worker


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def get_evaluator(worker: Annotated[InferenceWorker, Depends(get_worker)]):
    """The loaded evaluator, for its *attributes* only (name, r_c, ...): calls go through the worker."""
    if worker.evaluator is None:
        raise NotReady("model not loaded yet")
    return worker.evaluator


SettingsDep = Annotated[Settings, Depends(get_app_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
WorkerDep = Annotated[InferenceWorker, Depends(get_worker)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
EvaluatorDep = Annotated[object, Depends(get_evaluator)]

_api_key_header = APIKeyHeader(name="X-API-Key", auto_error=False,
                               description="required when the server has EQUIGQ_API_KEYS set")


def key_accepted(settings: Settings, key: str | None) -> bool:
    """``key`` matches one configured key (constant-time compare)."""
    given = (key or "").encode()
    return bool(key) and any(hmac.compare_digest(given, k.get_secret_value().encode()) for k in settings.api_keys)


async def require_api_key(settings: SettingsDep, key: Annotated[str | None, Security(_api_key_header)]) -> None:
    """401 unless auth is off or ``X-API-Key`` matches one configured key."""
    if not settings.auth_enabled:
        return
    if not key:
        raise Unauthorized("X-API-Key: header missing")
    if not key_accepted(settings, key):
        raise Unauthorized("X-API-Key: key not accepted")


ApiKey = Depends(require_api_key)
