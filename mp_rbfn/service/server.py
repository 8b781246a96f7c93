"""``mp-rbfn serve``: REST (uvicorn) and gRPC in one asyncio process over one inference core.

SIGTERM / SIGINT: both servers stop accepting, in-flight requests get ``shutdown_grace_s`` to finish,
then the process exits 0. The line ``serving REST on http://H:P and gRPC on H:P`` is logged once both
listen (ports chosen by the OS when configured as 0).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
from collections.abc import Generator

import uvicorn
from starlette.types import ASGIApp

from mp_rbfn.kernel.errors import SettingsError
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.core.memory import bound_heap
from mp_rbfn.service.settings import ServeSettings
from mp_rbfn.service.transports.auth import BearerAuth
from mp_rbfn.service.transports.http_limits import RequestLimits, limited_http
from mp_rbfn.service.transports.rest import create_app
from mp_rbfn.service.transports.rest_body_limit import BodyLimit

log = logging.getLogger(__name__)


class _Uvicorn(uvicorn.Server):
    """uvicorn without its own signal handling (it re-raises the signal after shutdown: exit code != 0)."""

    @contextlib.contextmanager
    def capture_signals(self) -> Generator[None, None, None]:
        yield


def _listen(host: str, port: int) -> socket.socket:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    # Accepted sockets inherit TCP_NODELAY (Linux): without it a response sent in two writes (headers, body)
    # waits for the client's delayed ACK, ~40 ms per small request (docs/benchmarks.md, "Service").
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen for REST on {host}:{port}: {exc.strerror or exc}") from None
    sock.listen(2048)
    sock.setblocking(False)
    return sock


async def run(settings: ServeSettings) -> int:
    from mp_rbfn.service.transports.grpc_server import start_grpc_server, stop_grpc_server

    if not settings.models_dir.is_dir() and not settings.wait_for_models:
        raise SettingsError(
            f"the models directory {settings.models_dir} does not exist; publish a model there, point "
            "--models-dir at a registry, or pass --wait-for-models to start and wait for one"
        )
    core = InferenceCore(settings)
    await core.start()
    if not core.describe_models():
        log.warning("no model could be loaded from %s; waiting for one to be published", settings.models_dir)
    app: ASGIApp = BodyLimit(create_app(core), settings.max_body_bytes)
    if settings.token:
        app = BearerAuth(app, settings.token)  # outside the body limit: refused before any body is read
    app = RequestLimits(app, settings.max_concurrent_requests, settings.body_timeout_s)
    sock = _listen(settings.host, settings.http_port)
    config = uvicorn.Config(
        app, lifespan="off", access_log=False, log_config=None, ws="none",  # no WebSocket upgrade past the limits
        timeout_graceful_shutdown=int(settings.shutdown_grace_s) or None,
        http=limited_http(settings.http_parser, settings.max_connections, settings.header_timeout_s,
                          settings.idle_timeout_s),
        ssl_certfile=settings.tls_cert, ssl_keyfile=settings.tls_key,
    )  # fmt: skip
    http = _Uvicorn(config)
    grpc_server, grpc_port = await start_grpc_server(core, settings)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    http_task = asyncio.create_task(http.serve(sockets=[sock]))
    while not http.started and not http_task.done():
        await asyncio.sleep(0.01)
    http_port = sock.getsockname()[1]
    scheme = "https" if settings.tls else "http"
    log.info("serving REST on %s://%s:%d and gRPC on %s:%d", scheme, settings.host, http_port, settings.host, grpc_port)
    log.info("event loop %s, HTTP parser %s, %d threads a batch", type(loop).__module__.split(".")[0],
             settings.http_parser, settings.threads)  # fmt: skip
    _log_access(settings)
    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait({http_task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    log.info("shutting down: no new requests, %.0f s for in-flight ones", settings.shutdown_grace_s)
    core.stopping = True
    http.should_exit = True
    await asyncio.gather(http_task, stop_grpc_server(grpc_server, settings.shutdown_grace_s), return_exceptions=True)
    await core.drain(settings.shutdown_grace_s)
    stopper.cancel()
    log.info("stopped")
    return 0


def _log_access(settings: ServeSettings) -> None:
    log.info(
        "access: TLS %s, bearer token %s, gRPC reflection %s, /docs %s", "on" if settings.tls else "off",
        "required (health open)" if settings.token else "off", "on" if settings.grpc_reflection else "off",
        "on" if settings.docs else "off",
    )  # fmt: skip
    loopback = settings.host in ("localhost", "::1") or settings.host.startswith("127.")
    if not loopback and not settings.token:
        log.warning("listening on %s without a bearer token: anyone who reaches it may use it", settings.host)


def main(settings: ServeSettings) -> int:
    logging.getLogger().setLevel(settings.log_level.upper())
    bound_heap()  # large request buffers go back to the system when freed (core/memory.py)
    if settings.event_loop == "uvloop":
        import uvloop

        return uvloop.run(run(settings))
    return asyncio.run(run(settings))
