"""gRPC transport (grpc.aio): health now; the inference services are added by ``_add_services``."""

from __future__ import annotations

import logging

import grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc

from service.core import InferenceCore
from service.settings import ServeSettings

log = logging.getLogger(__name__)


async def start_grpc_server(core: InferenceCore, settings: ServeSettings) -> tuple[grpc.aio.Server, int]:
    limit = settings.max_body_bytes
    server = grpc.aio.server(options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", -1)])
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    port = server.add_insecure_port(f"{settings.host}:{settings.grpc_port}")
    await server.start()
    status = health_pb2.HealthCheckResponse.SERVING if core.ready else health_pb2.HealthCheckResponse.NOT_SERVING
    await health_servicer.set("", status)
    return server, port
