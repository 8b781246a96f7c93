"""gRPC transport (grpc.aio): the Open Inference Protocol v2 (``inference.GRPCInferenceService``, ``grpc_v2``),
the domain API (``mprbfn.v1.MotionPrimitives``, ``grpc_domain``), ``grpc.health.v1.Health`` and server reflection,
on one port.

The servicers only convert protobuf messages to ``InferenceCore`` calls and back. Every error becomes a
gRPC status in one place, ``grpc_common.status_of``: a domain error carries its code (``MpRbfnError.grpc_code``);
anything else is a bug, logged with its traceback and answered INTERNAL, never a crashed server.
"""

from __future__ import annotations

import asyncio
import logging
import weakref
from typing import Any

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection, reflection_pb2

from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.grpc_gen._pool import POOL, add_file
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.settings import ServeSettings
from mp_rbfn.service.transports.auth import GrpcBearerAuth
from mp_rbfn.service.transports.grpc_common import (
    AnswerLimit,
    max_answer_bytes,
)
from mp_rbfn.service.transports.grpc_domain import MotionPrimitivesServicer
from mp_rbfn.service.transports.grpc_limits import GrpcCallLimit
from mp_rbfn.service.transports.grpc_v2 import InferenceServicer

log = logging.getLogger(__name__)


INFERENCE_SERVICE: str = v2pb.DESCRIPTOR.services_by_name["GRPCInferenceService"].full_name
MOTION_SERVICE: str = mppb.DESCRIPTOR.services_by_name["MotionPrimitives"].full_name
HEALTH_SERVICE: str = health.SERVICE_NAME
REFLECTION_SERVICE: str = reflection.SERVICE_NAME
SERVICES = (INFERENCE_SERVICE, MOTION_SERVICE, HEALTH_SERVICE, REFLECTION_SERVICE)

_HEALTH_POLL_S = 0.5  # readiness changes when a model loads or the server drains; a health poll is cheap


# ----------------------------------------------------------------------------------------------
# Health and the server
# ----------------------------------------------------------------------------------------------
class HealthReporter:
    """grpc.health.v1.Health following ``core.ready``, for "" and each inference service: SERVING while a
    model is loaded and the server is not stopping; NOT_SERVING for good once ``shutdown`` is called."""

    SERVING = health_pb2.HealthCheckResponse.SERVING
    NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING

    def __init__(self, core: InferenceCore, services: tuple[str, ...]) -> None:
        self.core = core
        self.names = ("", *services)
        self.servicer = health.aio.HealthServicer()
        self._status: int | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        await self.sync()
        self._task = asyncio.create_task(self._follow())

    async def sync(self) -> None:
        status = self.SERVING if self.core.ready else self.NOT_SERVING
        if status != self._status:
            self._status = status
            for name in self.names:
                await self.servicer.set(name, status)

    async def _follow(self) -> None:
        # Polled: a model published later makes the server ready; the core has no event for it.
        while True:
            await asyncio.sleep(_HEALTH_POLL_S)
            await self.sync()

    async def shutdown(self) -> None:
        if self._task is not None:
            self._task.cancel()
        await self.servicer.enter_graceful_shutdown()


_HEALTH: weakref.WeakKeyDictionary[Any, HealthReporter] = weakref.WeakKeyDictionary()


async def start_grpc_server(core: InferenceCore, settings: ServeSettings) -> tuple[grpc.aio.Server, int]:
    """Serve all four services on settings.host:settings.grpc_port; returns the server and the bound port."""
    token = settings.token
    # Calls beyond max_concurrent_requests are answered RESOURCE_EXHAUSTED at once (an open stream counts as one
    # call), health exempt: not grpc's maximum_concurrent_rpcs, which refused health checks too (grpc_limits.py).
    # Authentication first: a call without the token is refused without taking a slot. Health stays open.
    interceptors: list[grpc.aio.ServerInterceptor] = [GrpcCallLimit(settings.max_concurrent_requests)]
    if token:
        interceptors.insert(0, GrpcBearerAuth(token))
    keepalive_timeout_ms = int(settings.grpc_keepalive_timeout_s * 1000)
    limit = AnswerLimit(settings.grpc_max_answer_queries)
    server = grpc.aio.server(
        interceptors=interceptors,
        options=[
            # More connections than this are closed at accept (the client sees UNAVAILABLE at once).
            ("grpc.max_allowed_incoming_connections", settings.max_connections),
            # Keepalive pings find dead peers (a planner that lost its network holds a stream otherwise); a
            # connection without any call for grpc_max_idle_s is closed (an idle stream is a call: it stays).
            ("grpc.keepalive_time_ms", int(settings.grpc_keepalive_s * 1000)),
            ("grpc.keepalive_timeout_ms", keepalive_timeout_ms),
            # grpc 1.86 waits for a keepalive ping's ack ping_timeout_ms (default 60 s), not keepalive_timeout_ms:
            # without it an unanswered ping closed the connection after a minute, whatever the setting (measured).
            ("grpc.http2.ping_timeout_ms", keepalive_timeout_ms),
            ("grpc.keepalive_permit_without_calls", 1),
            ("grpc.http2.max_pings_without_data", 0),
            ("grpc.max_connection_idle_ms", int(settings.grpc_max_idle_s * 1000)),
            ("grpc.max_receive_message_length", settings.max_body_bytes),
            # The largest allowed answer (--grpc-max-answer-queries) and 1 MiB: larger ones are refused before
            # inference; this stops anything else (a huge echoed request_id, duplicated outputs) being sent whole.
            ("grpc.max_send_message_length", max_answer_bytes(settings)),
            ("grpc.so_reuseport", 0),  # a port already in use is an error, not a second server sharing it
        ],
    )
    server.add_generic_rpc_handlers(
        (
            grpc.method_handlers_generic_handler(INFERENCE_SERVICE, InferenceServicer(core, limit).handlers()),
            grpc.method_handlers_generic_handler(MOTION_SERVICE, MotionPrimitivesServicer(core, limit).handlers()),
        )
    )
    reporter = HealthReporter(core, (INFERENCE_SERVICE, MOTION_SERVICE))
    health_pb2_grpc.add_HealthServicer_to_server(reporter.servicer, server)
    # Reflection reads our private pool (see grpc_gen/codegen.py); health and reflection live in the default
    # pool, so copy them over to have every listed service describable.
    add_file(health_pb2.DESCRIPTOR)
    add_file(reflection_pb2.DESCRIPTOR)
    if settings.grpc_reflection:
        reflection.enable_server_reflection(SERVICES, server, pool=POOL)
    address = f"{settings.host}:{settings.grpc_port}"
    port = _bind(server, address, settings)
    if port is None:
        # Stopped and dropped here: a server left to the traceback's frames is finalized after the event loop
        # closed, which printed a stray "Error in sys.excepthook" at exit.
        await server.stop(None)
        del server
        raise OSError(f"cannot listen for gRPC on {address}: the address is in use or not available")
    await reporter.start()  # before the first call: the stock servicer starts out reporting "" SERVING
    await server.start()
    _HEALTH[server] = reporter
    return server, port


def _bind(server: grpc.aio.Server, address: str, settings: ServeSettings) -> int | None:
    """The port bound at ``address`` (TLS with settings' certificate and key), None if it cannot be bound."""
    try:
        if settings.tls_cert is not None and settings.tls_key is not None:
            pair = (settings.tls_key.read_bytes(), settings.tls_cert.read_bytes())
            return int(server.add_secure_port(address, grpc.ssl_server_credentials([pair])))
        return int(server.add_insecure_port(address))
    except RuntimeError:
        return None


async def stop_grpc_server(server: grpc.aio.Server, grace_s: float) -> None:
    """Report NOT_SERVING first (health watchers hear it), then stop: in-flight calls get ``grace_s``."""
    reporter = _HEALTH.pop(server, None)
    if reporter is not None:
        await reporter.shutdown()
    await server.stop(grace_s)
