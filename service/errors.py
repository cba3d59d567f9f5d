"""The service's error tree and the one handler that renders it.

::

    EquiGQError                 500 internal_error
     ├── InvalidInput           422 invalid_input      (.field names the offending request field)
     │    └── NoCrops           422 no_crops           (the observation yields no crop to encode)
     ├── SessionNotFound        404 session_not_found  (unknown, expired or evicted session)
     ├── Overloaded             503 overloaded         (queue full / wait too long; Retry-After set)
     │    ├── NotReady          503 not_ready          (model not loaded yet, or draining)
     │    └── StoreUnavailable  503 store_unavailable  (the shared session store, Redis, unreachable)
     ├── PayloadTooLarge        413 payload_too_large  (body over the limit, counted while streaming)
     ├── Unauthorized           401 unauthorized       (X-API-Key missing or wrong)
     ├── UnsupportedMediaType   415 unsupported_media_type (body neither JSON nor msgpack)
     ├── NotFound               404 not_found          (no such route)
     ├── BadRequest             400 bad_request        (malformed HTTP, e.g. Content-Length: abc; server.py)
     ├── RequestTimeout         408 request_timeout    (headers or body too slow; server.py)
     ├── DeadlineExceeded       504 deadline_exceeded  (a job ran past EQUIGQ_JOB_TIME_BUDGET_S; stopped)
     └── ClientDisconnected     499 client_closed_request (the client left; its job was skipped or stopped)

Every error body is ``{"code": ..., "detail": ..., "field": ... | null}``; the SDK
(``clients/errors.py``) raises a class of the same name for each code.
"""
from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

__all__ = [
    "EquiGQError",
    "InvalidInput",
    "NoCrops",
    "SessionNotFound",
    "Overloaded",
    "NotReady",
    "StoreUnavailable",
    "PayloadTooLarge",
    "Unauthorized",
    "UnsupportedMediaType",
    "NotFound",
    "BadRequest",
    "RequestTimeout",
    "DeadlineExceeded",
    "ClientDisconnected",
    "install_handlers",
    "validation_to_invalid",
]

log = logging.getLogger("equigq.service")


class EquiGQError(Exception):
    """Base of every error the service answers deliberately."""

    status_code = 500
    code = "internal_error"

    def __init__(self, detail: str, *, field: str | None = None, headers: dict[str, str] | None = None) -> None:
        super().__init__(detail)
        self.detail = detail
        self.field = field
        self.headers = headers or {}

    def body(self) -> dict[str, Any]:
        return {"code": self.code, "detail": self.detail, "field": self.field}


class InvalidInput(EquiGQError):
    status_code = 422
    code = "invalid_input"


class NoCrops(InvalidInput):
    code = "no_crops"


class SessionNotFound(EquiGQError):
    status_code = 404
    code = "session_not_found"


class Overloaded(EquiGQError):
    status_code = 503
    code = "overloaded"

    def __init__(self, detail: str, *, retry_after_s: float = 1.0) -> None:
        # Retry-After takes whole seconds; rounding up keeps clients from hammering a busy worker.
        super().__init__(detail, headers={"Retry-After": str(max(1, int(-(-retry_after_s // 1))))})
        self.retry_after_s = retry_after_s


class NotReady(Overloaded):
    code = "not_ready"


class StoreUnavailable(Overloaded):
    # an Overloaded: clients already back off and retry those, which is right for a Redis restart
    code = "store_unavailable"


class PayloadTooLarge(EquiGQError):
    status_code = 413
    code = "payload_too_large"


class Unauthorized(EquiGQError):
    status_code = 401
    code = "unauthorized"

    def __init__(self, detail: str, field: str = "X-API-Key") -> None:
        super().__init__(detail, field=field, headers={"WWW-Authenticate": "APIKey"})


class UnsupportedMediaType(EquiGQError):
    status_code = 415
    code = "unsupported_media_type"


class NotFound(EquiGQError):
    status_code = 404
    code = "not_found"


class BadRequest(EquiGQError):
    status_code = 400
    code = "bad_request"


class RequestTimeout(EquiGQError):
    status_code = 408
    code = "request_timeout"


class DeadlineExceeded(EquiGQError):
    # 504, not 503: the SDK retries 503s, and the same request would only exceed its budget again.
    status_code = 504
    code = "deadline_exceeded"


class ClientDisconnected(EquiGQError):
    # nginx's 499: nobody reads it, but metrics and logs tell "client left" apart from errors
    status_code = 499
    code = "client_closed_request"


def _loc_to_field(loc: tuple) -> str:
    parts: list[str] = []
    for p in loc:
        if p in ("body", "query", "path", "header"):
            continue
        if isinstance(p, int):
            parts[-1:] = [f"{parts[-1]}[{p}]" if parts else f"[{p}]"]
        else:
            parts.append(str(p))
    return ".".join(parts)


def validation_to_invalid(errors: list[dict]) -> InvalidInput:
    """pydantic error list -> one InvalidInput naming the first bad field (all listed in detail)."""
    msgs = []
    first = None
    for e in errors:
        field = _loc_to_field(tuple(e.get("loc", ())))
        msg = str(e.get("msg", "invalid")).removeprefix("Value error, ")
        if not field and ":" in msg:
            # model-level validators name the field at the start of their message ("poses[3]: ...")
            field = msg.split(":", 1)[0].split("[", 1)[0].strip()
        first = first or field or None
        msgs.append(msg if msg.startswith(field) and field else f"{field or 'body'}: {msg}")
    return InvalidInput("; ".join(msgs) or "invalid request", field=first)


def _render(exc: EquiGQError) -> JSONResponse:
    return JSONResponse(exc.body(), status_code=exc.status_code, headers=exc.headers)


def install_handlers(app: FastAPI) -> None:
    """Map the tree (and FastAPI's/Starlette's own errors) to ``{"code", "detail", "field"}``."""

    @app.exception_handler(EquiGQError)
    async def _equigq(_: Request, exc: EquiGQError) -> JSONResponse:
        return _render(exc)

    @app.exception_handler(RequestValidationError)
    async def _request_validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        return _render(validation_to_invalid(list(exc.errors())))

    @app.exception_handler(ValidationError)
    async def _validation(_: Request, exc: ValidationError) -> JSONResponse:
        return _render(validation_to_invalid(list(exc.errors())))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 404:
            return _render(NotFound(str(exc.detail)))
        code = {405: "method_not_allowed"}.get(exc.status_code, f"http_{exc.status_code}")
        return JSONResponse({"code": code, "detail": str(exc.detail), "field": None},
                            status_code=exc.status_code, headers=getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return _render(EquiGQError(f"internal error ({type(exc).__name__}); see server log"))
