"""Errors the SDK raises: the server's tree (same names, same ``code``), plus transport failures.

::

    EquiGQError
     ├── InvalidInput            422 invalid_input        .field names the request field
     │    └── NoCrops            422 no_crops
     ├── SessionNotFound         404 session_not_found    (re-encoded transparently when possible)
     ├── Overloaded              503 overloaded           .retry_after_s (retried with back-off first)
     │    ├── NotReady           503 not_ready
     │    ├── StoreUnavailable   503 store_unavailable    (the server's shared session store is down)
     │    └── ShuttingDown       503 shutting_down        (the server stopped before answering)
     ├── PayloadTooLarge         413 payload_too_large
     ├── Unauthorized            401 unauthorized
     ├── UnsupportedMediaType    415 unsupported_media_type
     ├── NotFound                404 not_found
     ├── BadRequest              400 bad_request          (malformed HTTP, e.g. Content-Length)
     ├── RequestTimeout          408 request_timeout      (the request's headers/body came too slowly)
     ├── DeadlineExceeded        504 deadline_exceeded    (the job ran past the server's time budget;
     │                                                    not retried: it would again)
     ├── ClientDisconnected      499 client_closed_request (only in server logs; never reaches a client)
     ├── ServerError             any other status (500 internal_error, unexpected bodies)
     └── TransportError          no usable HTTP answer
          ├── ConnectionFailed   could not connect / connection dropped (after retries)
          └── Timeout            no answer within the client's timeout (not retried: the
                                 server may still be computing, a retry would double its load)

Every error carries ``.request`` and ``.response`` (``httpx`` objects; ``response`` is None for
transport errors) and, for server answers, ``.request_id`` (the server's ``X-Request-ID``).
"""
from __future__ import annotations

from typing import Any

__all__ = [
    "EquiGQError", "InvalidInput", "NoCrops", "SessionNotFound", "Overloaded", "NotReady", "StoreUnavailable", "ShuttingDown", "PayloadTooLarge",
    "Unauthorized", "UnsupportedMediaType", "NotFound", "BadRequest", "RequestTimeout", "DeadlineExceeded",
    "ClientDisconnected", "ServerError", "TransportError", "ConnectionFailed",
    "Timeout", "error_for",
]


class EquiGQError(Exception):
    code = "internal_error"

    def __init__(self, detail: str, *, field: str | None = None, status_code: int | None = None,
                 request: Any = None, response: Any = None, request_id: str | None = None) -> None:
        super().__init__(f"{detail} [request {request_id}]" if request_id else detail)
        self.detail = detail
        self.request_id = request_id
        self.field = field
        self.status_code = status_code
        self.request = request
        self.response = response


class InvalidInput(EquiGQError):
    code = "invalid_input"


class NoCrops(InvalidInput):
    code = "no_crops"


class SessionNotFound(EquiGQError):
    code = "session_not_found"


class Overloaded(EquiGQError):
    code = "overloaded"

    @property
    def retry_after_s(self) -> float | None:
        v = self.response.headers.get("retry-after") if self.response is not None else None
        try:
            return float(v) if v is not None else None
        except ValueError:
            return None


class NotReady(Overloaded):
    code = "not_ready"


class StoreUnavailable(Overloaded):
    code = "store_unavailable"


class ShuttingDown(Overloaded):
    code = "shutting_down"


class PayloadTooLarge(EquiGQError):
    code = "payload_too_large"


class Unauthorized(EquiGQError):
    code = "unauthorized"


class UnsupportedMediaType(EquiGQError):
    code = "unsupported_media_type"


class NotFound(EquiGQError):
    code = "not_found"


class BadRequest(EquiGQError):
    code = "bad_request"


class RequestTimeout(EquiGQError):
    code = "request_timeout"


class DeadlineExceeded(EquiGQError):
    code = "deadline_exceeded"


class ClientDisconnected(EquiGQError):
    code = "client_closed_request"


class ServerError(EquiGQError):
    code = "internal_error"


class TransportError(EquiGQError):
    code = "transport_error"


class ConnectionFailed(TransportError):
    code = "connection_failed"


class Timeout(TransportError):
    code = "timeout"


_BY_CODE: dict[str, type[EquiGQError]] = {
    c.code: c for c in (InvalidInput, NoCrops, SessionNotFound, Overloaded, NotReady, StoreUnavailable, ShuttingDown,
                        PayloadTooLarge,
                        Unauthorized, UnsupportedMediaType, NotFound, BadRequest, RequestTimeout, DeadlineExceeded,
                        ClientDisconnected)
}


def error_for(code: str | None) -> type[EquiGQError]:
    """The class for a server ``code`` (unknown codes -> ServerError)."""
    return _BY_CODE.get(code or "", ServerError)
