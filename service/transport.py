"""Request bodies in, responses out, in JSON or the binary form (``clients/wire.py``).

Bodies are read by hand rather than by FastAPI's body parameters for three reasons: the size
limit is enforced while streaming (a 2 GB upload is refused after ``max_body_mb``, not after it
sits in memory), msgpack and JSON share one validation path, and arrays go to numpy without
pydantic walking every float. Large bodies are decoded off the event loop so that health checks
stay responsive while a 10 MB cloud is parsed.
"""
from __future__ import annotations

import json
from typing import Any, TypeVar

import anyio
from fastapi import Request, Response
from pydantic import BaseModel, ValidationError
from starlette.requests import ClientDisconnect

from clients import wire
from service.errors import ClientDisconnected, InvalidInput, PayloadTooLarge, UnsupportedMediaType, validation_to_invalid
from service.settings import Settings

__all__ = ["read_body", "parse_body", "respond", "body_openapi", "BINARY_MEDIA_TYPE"]

M = TypeVar("M", bound=BaseModel)
BINARY_MEDIA_TYPE = wire.MSGPACK
#: Below this, decoding inline is cheaper than a thread hop.
_THREAD_BYTES = 256 * 1024


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, refusing (413) as soon as more than ``limit`` bytes have arrived."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise PayloadTooLarge(f"body: {declared} bytes exceed the limit of {limit} bytes", field="body")
    chunks: list[bytes] = []
    n = 0
    try:
        async for chunk in request.stream():
            n += len(chunk)
            if n > limit:
                raise PayloadTooLarge(f"body: more than {limit} bytes (limit)", field="body")
            chunks.append(chunk)
    except ClientDisconnect:
        # the client left mid-body, or service/server.py cut a too-slow body off (and already
        # answered 408): not a server error
        raise ClientDisconnected(f"body: the connection closed after {n} bytes", field="body") from None
    return b"".join(chunks)


def _decode(raw: bytes, content_type: str) -> dict[str, Any]:
    if wire.is_msgpack(content_type):
        try:
            obj = wire.unpack(raw)
        except wire.WireError as e:
            raise InvalidInput(str(e), field=e.field.split(".", 1)[0].split("[", 1)[0] or "body") from None
    elif not content_type or "json" in content_type:
        try:
            obj = json.loads(raw) if raw else None
        except (ValueError, RecursionError) as e:
            raise InvalidInput(f"body: not valid JSON ({e})", field="body") from None
    else:
        raise UnsupportedMediaType(f"body: Content-Type {content_type!r} is neither application/json nor "
                                   f"{wire.MSGPACK}", field="body")
    if not isinstance(obj, dict):
        raise InvalidInput("body: expected a JSON/msgpack object", field="body")
    return obj


def _validate(model: type[M], raw: bytes, content_type: str, settings: Settings) -> M:
    obj = _decode(raw, content_type)
    try:
        return model.model_validate(obj, context={"settings": settings})
    except ValidationError as e:
        raise validation_to_invalid(list(e.errors())) from None
    except (OverflowError, RecursionError, MemoryError) as e:
        # the last line of defence for malformed numbers, shapes or nesting that a field validator
        # did not name: the client's mistake (422), never a 500 that also drops the connection
        raise InvalidInput(f"body: cannot be read as numbers ({type(e).__name__}: {e})", field="body") from None


async def parse_body(request: Request, model: type[M], settings: Settings) -> M:
    """Read, decode and validate a request body as ``model`` (422 naming the field when bad)."""
    raw = await read_body(request, settings.max_body_bytes)
    ctype = request.headers.get("content-type", "")
    if len(raw) < _THREAD_BYTES:
        return _validate(model, raw, ctype, settings)
    return await anyio.to_thread.run_sync(_validate, model, raw, ctype, settings)


def wants_binary(request: Request) -> bool:
    return wire.is_msgpack(request.headers.get("accept"))


def _render(model: BaseModel, binary: bool) -> tuple[bytes, str]:
    if binary:
        return wire.pack(model.model_dump(mode="python")), wire.MSGPACK
    return model.model_dump_json().encode(), wire.JSON


async def respond(request: Request, model: BaseModel, status_code: int = 200, large: bool = False) -> Response:
    """Serialise in the form the client's ``Accept`` asks for (msgpack or JSON)."""
    binary = wants_binary(request)
    if large:
        body, media = await anyio.to_thread.run_sync(_render, model, binary)
    else:
        body, media = _render(model, binary)
    return Response(body, status_code=status_code, media_type=media)


def body_openapi(model: type[BaseModel], summary_binary: str | None = None) -> dict[str, Any]:
    """``openapi_extra`` declaring the JSON and the msgpack request body of ``model``."""
    ref = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": ref},
                wire.MSGPACK: {
                    "schema": ref,
                    "description": summary_binary or "the same fields as JSON; arrays may be ndarray maps "
                    "{dtype: '<f4', shape: [...], data: <little-endian bytes>}",
                },
            },
        }
    }
