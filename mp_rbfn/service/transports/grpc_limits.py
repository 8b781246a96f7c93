"""gRPC calls in flight bounded as REST requests are (``--max-concurrent-requests``), health exempt.

grpc's own ``maximum_concurrent_rpcs`` counts every call, health checks too: with the limit reached by busy
clients (an open stream counts as one call) an orchestrator's ``grpc.health.v1.Health/Check`` was answered
RESOURCE_EXHAUSTED "Concurrent RPC limit exceeded!", and a loaded server would be restarted for being busy.
This interceptor counts every call but health, and refuses one beyond the limit with RESOURCE_EXHAUSTED and a
message naming the limit, before reading its request.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc

from mp_rbfn.kernel.errors import ServerBusyError

HEALTH_GRPC_PREFIX = "/grpc.health.v1.Health/"  # exempt from the limit (and from auth: transports/auth.py)

Continuation = Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler | None]]

_KINDS = {
    (False, False): (grpc.unary_unary_rpc_method_handler, "unary_unary"),
    (False, True): (grpc.unary_stream_rpc_method_handler, "unary_stream"),
    (True, False): (grpc.stream_unary_rpc_method_handler, "stream_unary"),
    (True, True): (grpc.stream_stream_rpc_method_handler, "stream_stream"),
}


def _kind(handler: grpc.RpcMethodHandler) -> tuple[Callable[..., grpc.RpcMethodHandler], str]:
    return _KINDS[(bool(handler.request_streaming), bool(handler.response_streaming))]


def refusal(handler: grpc.RpcMethodHandler, code: grpc.StatusCode, message: str) -> grpc.RpcMethodHandler:
    """A handler of the same kind as ``handler`` that answers ``code`` without reading a request."""

    async def deny(request: Any, context: grpc.aio.ServicerContext) -> None:
        await context.abort(code, message)

    make, _ = _kind(handler)
    return make(
        deny, request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer
    )


class GrpcCallLimit(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """At most ``limit`` calls in flight (health exempt); more are answered RESOURCE_EXHAUSTED at once.

    Counted on the event loop that runs every handler (grpc.aio), so a plain counter needs no lock. A call is
    counted from its handler's start to its end: a stream for as long as it is open."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.in_flight = 0
        self._busy = ServerBusyError(f"{limit} calls in flight (the limit, --max-concurrent-requests); retry shortly")

    async def intercept_service(
        self, continuation: Continuation, handler_call_details: grpc.HandlerCallDetails
    ) -> grpc.RpcMethodHandler | None:
        handler = await continuation(handler_call_details)
        if handler is None or (handler_call_details.method or "").startswith(HEALTH_GRPC_PREFIX):
            return handler
        make, attr = _kind(handler)
        behavior = getattr(handler, attr)
        wrapped = self._streaming(behavior) if handler.response_streaming else self._unary(behavior)
        return make(
            wrapped, request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer
        )

    async def _refuse_if_full(self, context: grpc.aio.ServicerContext) -> None:
        if self.in_flight >= self.limit:
            await context.abort(grpc.StatusCode[self._busy.grpc_code], str(self._busy))

    def _unary(self, behavior: Callable[..., Awaitable[Any]]) -> Callable[..., Awaitable[Any]]:
        async def limited(request: Any, context: grpc.aio.ServicerContext) -> Any:
            await self._refuse_if_full(context)
            self.in_flight += 1
            try:
                return await behavior(request, context)
            finally:
                self.in_flight -= 1

        return limited

    def _streaming(self, behavior: Callable[..., Any]) -> Callable[..., AsyncIterator[Any]]:
        async def limited(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            await self._refuse_if_full(context)
            self.in_flight += 1
            try:
                responses = behavior(request, context)
                if hasattr(responses, "__aiter__"):
                    async for response in responses:
                        yield response
                else:  # a coroutine that answers with context.write
                    await responses
            finally:
                self.in_flight -= 1

        return limited
