"""Running the app under uvicorn with bounds on slow clients (issue 14 E).

uvicorn bounds idle keep-alive connections (``timeout_keep_alive``) but not a client that is
slow *within* a request: headers sent at 1 byte/s, a body that trickles, or a Content-Length
longer than what is sent keep a connection (and for bodies, a request task) open indefinitely,
and nothing caps the number of connections.

We keep uvicorn (what the project, its tests and its Docker image already run) and give it a
protocol class, :class:`GuardedH11Protocol`, a subclass of uvicorn's h11 protocol (the only one
installed: no httptools) with three timers and a cap:

* header deadline: from a connection's opening, or a request's first byte on a kept-alive
  connection, to the end of its headers (``header_timeout_s``);
* body deadline: from the end of the headers to the end of the body (``body_timeout_s``);
* connection cap (``max_connections``): a connection beyond it gets 503 at once and is closed.

A deadline that passes with part of a request received is answered 408 in the service's JSON
error format and the connection closed; the waiting handler sees a disconnect. An idle fresh
connection is simply closed. Malformed requests (``Content-Length: abc``) get a JSON 400 instead
of uvicorn's bare text. Everything else is uvicorn's code, unchanged.

Why not the alternatives: an ASGI-level deadline only starts once the headers are parsed (it
cannot see a slow header); a reverse proxy (nginx's ``client_header_timeout``) is the usual
production answer and remains compatible, but the service must be safe on its own; hypercorn or
granian would replace a server the test suite and deployment have been measured with.
"""
from __future__ import annotations

import asyncio
import contextlib
import json
from typing import Any, Callable

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

__all__ = ["GuardedH11Protocol", "protocol_for", "run"]


def _canned(status: int, reason: str, code: str, detail: str, field: str | None = None,
            extra: tuple[tuple[str, str], ...] = ()) -> bytes:
    body = json.dumps({"code": code, "detail": detail, "field": field}).encode()
    head = [f"HTTP/1.1 {status} {reason}", "content-type: application/json", f"content-length: {len(body)}",
            "connection: close", *(f"{k}: {v}" for k, v in extra)]
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


class CancelledAs503Middleware:
    """A request cancelled before it answered (uvicorn cancels what is still running when the
    graceful-shutdown timeout ends) gets a JSON 503 ``shutting_down`` with Retry-After instead of
    uvicorn's bare 500: the server is going away, the call itself was fine and may be retried on
    another replica or after the restart. Outermost middleware, so it sees every send."""

    def __init__(self, app: Callable, retry_after_s: int = 1) -> None:
        self.app, self.retry_after_s = app, retry_after_s

    async def __call__(self, scope: dict, receive: Callable, send: Callable) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def _send(message: dict) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, _send)
        except asyncio.CancelledError:
            if not started:
                body = json.dumps({"code": "shutting_down", "field": None,
                                   "detail": "the server shut down before this request finished; retry"}).encode()
                with contextlib.suppress(Exception):  # the connection may be gone already
                    await send({"type": "http.response.start", "status": 503,
                                "headers": [(b"content-type", b"application/json"),
                                            (b"content-length", str(len(body)).encode()),
                                            (b"retry-after", str(self.retry_after_s).encode()),
                                            (b"connection", b"close")]})
                    await send({"type": "http.response.body", "body": body})
            raise


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol plus header/body deadlines and a connection cap (class attributes,
    set per server by :func:`protocol_for`)."""

    header_timeout_s: float = 10.0
    body_timeout_s: float = 60.0
    max_connections: int = 512
    retry_after_s: int = 1

    def __init__(self, *args: Any, **kw: Any) -> None:
        super().__init__(*args, **kw)
        self._header_timer: Any = None
        self._body_timer: Any = None
        self._got_bytes = False  # of the request whose headers are awaited
        self._h11_error = ""
        self._h11_next_event = self.conn.next_event
        self.conn.next_event = self._next_event  # type: ignore[method-assign]

    # -- connection --------------------------------------------------------------------------
    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            self.logger.warning("connection cap (%d) reached: refusing %s", self.max_connections, self.client)
            self._answer_and_close(_canned(
                503, "Service Unavailable", "overloaded",
                f"too many open connections (limit {self.max_connections}); retry later",
                extra=(("retry-after", str(self.retry_after_s)),)))
            return
        self._arm_header()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if data:
            self._got_bytes = True
        super().data_received(data)
        self._update_timers()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._update_timers()

    # -- timers ----------------------------------------------------------------------------------
    def _update_timers(self) -> None:
        if self.transport is None or self.transport.is_closing():
            self._cancel_timers()
            return
        theirs = self.conn.their_state
        if theirs is h11.IDLE:
            # waiting for (the rest of) a request's headers; uvicorn's keep-alive timer covers an
            # idle kept-alive connection until its first byte arrives, this one from then on
            if self._got_bytes:
                self._arm_header()
            self._cancel(self, "_body_timer")
        elif theirs is h11.SEND_BODY:
            self._cancel(self, "_header_timer")
            if self._body_timer is None:
                self._body_timer = self.loop.call_later(self.body_timeout_s, self._body_too_slow)
        else:  # DONE, MUST_CLOSE, ERROR...: the request is in
            self._cancel_timers()
            self._got_bytes = False

    def _arm_header(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout_s, self._headers_too_slow)

    @staticmethod
    def _cancel(obj: Any, name: str) -> None:
        timer = getattr(obj, name)
        if timer is not None:
            timer.cancel()
            setattr(obj, name, None)

    def _cancel_timers(self) -> None:
        self._cancel(self, "_header_timer")
        self._cancel(self, "_body_timer")

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            return  # a pipelined request is being served; its own deadlines apply
        if not self._got_bytes:  # opened and never used: nothing to answer
            self.transport.close()
            return
        self.logger.info("headers from %s not complete after %.3g s: 408", self.client, self.header_timeout_s)
        self._answer_and_close(_canned(408, "Request Timeout", "request_timeout",
                                       f"headers: not complete within {self.header_timeout_s:g} s",
                                       field="headers"))

    def _body_too_slow(self) -> None:
        self._body_timer = None
        if self.transport.is_closing():
            return
        cycle = self.cycle
        self.logger.info("body from %s not complete after %.3g s: 408", self.client, self.body_timeout_s)
        if cycle is not None and not cycle.response_started:
            self._answer_and_close(_canned(408, "Request Timeout", "request_timeout",
                                           f"body: not complete within {self.body_timeout_s:g} s", field="body"))
        else:
            self.transport.close()
        if cycle is not None:
            # the handler waiting in receive() gets http.disconnect; what it sends is dropped
            cycle.disconnected = True
            cycle.message_event.set()

    def _answer_and_close(self, raw: bytes) -> None:
        self._cancel_timers()
        self.transport.write(raw)
        self.transport.close()

    # -- malformed requests ------------------------------------------------------------------------
    def _next_event(self) -> Any:
        try:
            return self._h11_next_event()
        except h11.RemoteProtocolError as e:
            self._h11_error = str(e)  # uvicorn's handler only says "Invalid HTTP request received."
            raise

    def send_400_response(self, msg: str) -> None:
        why = self._h11_error or msg
        field = "Content-Length" if "content-length" in why.lower() else "request"
        self._answer_and_close(_canned(400, "Bad Request", "bad_request", f"{field}: {why}", field=field))


def protocol_for(settings: Settings) -> type[GuardedH11Protocol]:
    """A protocol class carrying this server's limits (uvicorn instantiates it per connection)."""
    return type("GuardedH11Protocol", (GuardedH11Protocol,), {
        "header_timeout_s": settings.header_timeout_s, "body_timeout_s": settings.body_timeout_s,
        "max_connections": settings.max_connections,
        "retry_after_s": max(1, int(-(-settings.retry_after_s // 1)))})


def run(app: Any, settings: Settings, *, host: str, port: int, access_log: bool = True) -> None:
    """``uvicorn.run`` with the service's connection limits (``equigq serve``)."""
    import uvicorn

    # loop="asyncio": uvicorn's "auto" would switch to uvloop wherever it happens to be installed
    # (the 'scale' extra's Ray pulls it in); every figure and deadline here was measured on asyncio
    uvicorn.run(app, host=host, port=port, log_level=settings.log_level, access_log=access_log,
                http=protocol_for(settings), loop="asyncio", timeout_keep_alive=settings.keepalive_timeout_s,
                timeout_graceful_shutdown=max(1, round(settings.shutdown_grace_s)))
