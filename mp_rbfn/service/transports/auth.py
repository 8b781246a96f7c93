"""Optional bearer-token authentication, the same rule on both transports (``--auth-token`` / ``--auth-token-file``).

With a token configured, every REST request and every gRPC call must carry ``Authorization: Bearer <token>``
(gRPC: the ``authorization`` metadata key), except health: ``/v2/health/live``, ``/v2/health/ready`` and
``grpc.health.v1.Health``, which orchestrators probe without credentials. A missing or wrong token is
``UnauthenticatedError``: REST 401 with ``WWW-Authenticate: Bearer`` and ``{"error": ...}``, gRPC
UNAUTHENTICATED. Tokens are compared in constant time.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable

import grpc
from starlette.responses import JSONResponse
from starlette.types import ASGIApp, Receive, Scope, Send

from mp_rbfn.kernel.errors import UnauthenticatedError
from mp_rbfn.service.transports.grpc_limits import HEALTH_GRPC_PREFIX, refusal

OPEN_PATHS = frozenset({"/v2/health/live", "/v2/health/ready"})
OPEN_GRPC_PREFIX = HEALTH_GRPC_PREFIX  # health stays open, as for the call limit


def check_bearer(authorization: str | None, token: str) -> None:
    """Raise UnauthenticatedError unless ``authorization`` is ``Bearer <token>``."""
    if not authorization:
        raise UnauthenticatedError("this server requires a bearer token: send 'Authorization: Bearer <token>'")
    scheme, _, given = authorization.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise UnauthenticatedError("the bearer token is not the server's")


class BearerAuth:
    """ASGI middleware: every HTTP request but ``OPEN_PATHS`` needs the token (before its body is read)."""

    def __init__(self, app: ASGIApp, token: str) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") in OPEN_PATHS:
            await self.app(scope, receive, send)
            return
        header = next((v for k, v in scope.get("headers", ()) if k == b"authorization"), None)
        try:
            check_bearer(header.decode("latin-1") if header is not None else None, self.token)
        except UnauthenticatedError as exc:
            response = JSONResponse(
                {"error": str(exc)}, status_code=exc.http_status, headers={"WWW-Authenticate": "Bearer"}
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


Continuation = Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler | None]]


class GrpcBearerAuth(grpc.aio.ServerInterceptor):  # type: ignore[misc]
    """Every call but ``grpc.health.v1.Health`` needs the token in its ``authorization`` metadata."""

    def __init__(self, token: str) -> None:
        self.token = token

    async def intercept_service(
        self, continuation: Continuation, handler_call_details: grpc.HandlerCallDetails
    ) -> grpc.RpcMethodHandler | None:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method or ""
        if handler is None or method.startswith(OPEN_GRPC_PREFIX):
            return handler
        metadata = dict(handler_call_details.invocation_metadata or ())
        value = metadata.get("authorization")
        try:
            check_bearer(value if isinstance(value, str) else None, self.token)
        except UnauthenticatedError as exc:
            return refusal(handler, grpc.StatusCode.UNAUTHENTICATED, str(exc))
        return handler
