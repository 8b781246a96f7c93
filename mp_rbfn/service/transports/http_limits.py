"""Connection and request limits of the REST server, where uvicorn has none: a client must not hold the
server's sockets, file descriptors or workers by being slow, idle or many (issue 13: 3 000 idle sockets stayed
open for good, slow headers and bodies were held ~50 s, the process reached 19 992 of 20 000 descriptors).

- ``limited_http``: uvicorn's HTTP protocol (httptools' C parser, or the pure-Python h11) with a cap on open
  connections (one more is answered 503 and closed) and a header timeout (a connection that opens, or starts a
  request, and does not complete its headers within ``header_timeout_s`` gets 408 and is closed); idle keep-alive
  connections close after ``idle_timeout_s`` (uvicorn's keep-alive timer);
- ``RequestLimits``: an ASGI wrapper that answers 503 beyond ``max_concurrent`` requests in flight (health
  probes exempt: an orchestrator must see a busy server as alive) and 408 when a body does not arrive
  within ``body_timeout_s`` of its first read.
"""

from __future__ import annotations

import asyncio
import logging
import time
from typing import Any

import orjson
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from mp_rbfn.kernel.errors import RequestTimeoutError, ServerBusyError

log = logging.getLogger(__name__)

EXEMPT_PREFIXES = ("/v2/health/",)  # never refused for load: liveness and readiness probes


def _raw_response(status: int, reason: str, error: str, extra: bytes = b"") -> bytes:
    body = orjson.dumps({"error": error})
    return (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n".encode()
        + extra
        + b"connection: close\r\n\r\n"
        + body
    )


def http_protocol(parser: str) -> type[Any]:
    """uvicorn's protocol class of ``parser``: "httptools" (C; ~0.2 ms less server CPU per small request here,
    docs/benchmarks.md) or "h11" (pure Python)."""
    if parser == "h11":
        return H11Protocol
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    return HttpToolsProtocol


def limited_http(
    parser: str, max_connections: int, header_timeout_s: float, idle_timeout_s: float
) -> type[asyncio.Protocol]:
    """uvicorn's protocol class of ``parser`` with these limits, for ``uvicorn.Config(http=...)``. Both protocols
    keep their connections in ``self.connections``, the request in flight in ``self.cycle`` (a new cycle once a
    request's headers are parsed) and the keep-alive timeout in ``self.timeout_keep_alive``."""
    base = http_protocol(parser)
    busy = _raw_response(
        503, "Service Unavailable", f"too many open connections (limit {max_connections}); retry shortly",
        b"retry-after: 1\r\n",
    )  # fmt: skip
    late = _raw_response(408, "Request Timeout", f"the request headers did not arrive within {header_timeout_s:g} s")

    class LimitedProtocol(base):  # type: ignore[valid-type, misc]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self.timeout_keep_alive = idle_timeout_s  # uvicorn's is whole seconds
            self._header_timer: asyncio.TimerHandle | None = None
            self._armed_cycle: object = None
            self._refused = False

        def connection_made(self, transport: asyncio.Transport) -> None:
            if len(self.connections) >= max_connections:
                log.warning("refused a REST connection: %d open (limit %d)", len(self.connections), max_connections)
                # Answer, half-close and read what the client sends until it closes (at most a second): closing with
                # its request unread would reset the connection before the client reads the 503.
                self._refused = True
                transport.write(busy)
                if transport.can_write_eof():  # TLS transports cannot half-close: the timed close below ends it
                    transport.write_eof()
                self.loop.call_later(1.0, transport.close)
                return
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            if self._refused:
                return
            between = self.cycle is None or self.cycle.response_complete
            if between and self._header_timer is None:  # the first bytes of a new request on a kept-alive connection
                self._arm_header_timer()
            super().data_received(data)
            if self._header_timer is not None and self.cycle is not self._armed_cycle:  # its headers are complete
                self._cancel_header_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._cancel_header_timer()
            if not self._refused:  # a refused connection was never counted nor set up
                super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            self._cancel_header_timer()
            self._armed_cycle = self.cycle
            self._header_timer = self.loop.call_later(header_timeout_s, self._headers_late)

        def _cancel_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_late(self) -> None:
            self._header_timer = None
            if self.cycle is self._armed_cycle and not self.transport.is_closing():
                self.transport.write(late)
                self.transport.close()

    LimitedProtocol.__name__ = LimitedProtocol.__qualname__ = f"Limited{base.__name__}"
    return LimitedProtocol


class RequestLimits:
    """At most ``max_concurrent`` requests in flight (503 beyond, health exempt); bodies within ``body_timeout_s``."""

    def __init__(self, app: ASGIApp, max_concurrent: int, body_timeout_s: float) -> None:
        self.app, self.max_concurrent, self.body_timeout_s = app, max_concurrent, body_timeout_s
        self.in_flight = 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or str(scope.get("path", "")).startswith(EXEMPT_PREFIXES):
            await self.app(scope, receive, send)
            return
        if self.in_flight >= self.max_concurrent:
            await _busy(send, self.max_concurrent)
            return
        self.in_flight += 1
        try:
            await self.app(scope, self._timed(receive), send)
        finally:
            self.in_flight -= 1

    def _timed(self, receive: Receive) -> Receive:
        deadline: float | None = None
        complete = False

        async def timed() -> Message:
            nonlocal deadline, complete
            if complete:  # after the body: Starlette waits here for a disconnect while it streams the answer
                return await receive()
            now = time.monotonic()
            deadline = deadline or now + self.body_timeout_s
            try:
                message = await asyncio.wait_for(receive(), max(deadline - now, 0.0))
            except TimeoutError:
                raise RequestTimeoutError(f"the request body did not arrive within {self.body_timeout_s:g} s") from None
            complete = message.get("type") != "http.request" or not message.get("more_body", False)
            return message

        return timed


async def _busy(send: Send, limit: int) -> None:
    body = orjson.dumps({"error": ServerBusyError(f"{limit} requests in flight (the limit); retry shortly").args[0]})
    await send({
        "type": "http.response.start", "status": ServerBusyError.http_status,
        "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
                    (b"retry-after", b"1")],
    })  # fmt: skip
    await send({"type": "http.response.body", "body": body})
