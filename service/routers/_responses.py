"""OpenAPI ``responses=`` entries for the error codes each route can answer."""
from __future__ import annotations

from typing import Any

from service.schemas import ErrorResponse

_DESC = {
    401: "X-API-Key missing or wrong (code unauthorized)",
    404: "unknown, expired or evicted session (code session_not_found)",
    413: "body over the size limit, or crops over the session budget (code payload_too_large)",
    415: "Content-Type neither JSON nor msgpack (code unsupported_media_type)",
    422: "invalid input; `field` names it (codes invalid_input, no_crops)",
    503: "queue full, queue wait too long, not ready, shutting down or session store unreachable (codes overloaded, not_ready, shutting_down, store_unavailable); Retry-After set",
    504: "the job ran past the server's time budget and was stopped (code deadline_exceeded); not worth a retry",
}


def errors(*codes: int, json: bool = False) -> dict[int | str, dict[str, Any]]:
    """``json=True`` for a route whose own response class is not JSON (the viewer's HTML page):
    FastAPI would document its errors under the route's media type, but they are JSON."""
    if json:
        ref = {"$ref": "#/components/schemas/ErrorResponse"}
        return {c: {"description": _DESC[c], "content": {"application/json": {"schema": ref}}} for c in codes}
    return {c: {"model": ErrorResponse, "description": _DESC[c]} for c in codes}
