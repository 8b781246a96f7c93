"""REST transport (FastAPI): the app, the mp-rbfn v1 API (``rest_predict``, ``rest_models``), the Open Inference
Protocol v2 (``rest_v2``), /metrics and the docs.

Routes only convert between the wire and ``InferenceCore`` calls; every domain error is mapped to its
HTTP status once, in ``_domain_error``. Bodies are parsed with orjson and validated with pydantic
models (``rest_validation``); binary encodings (raw float32, .npy, .npz) are negotiated with Accept / Content-Type
(``rest_encoding``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

from mp_rbfn import __version__
from mp_rbfn.kernel.errors import (
    MpRbfnError,
)
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.transports.rest_models import register_model_routes
from mp_rbfn.service.transports.rest_predict import register_prediction_routes
from mp_rbfn.service.transports.rest_v2 import register_v2_routes
from mp_rbfn.service.transports.rest_validation import validation_message
from mp_rbfn.service.transports.schemas import (
    openapi_document,
)

log = logging.getLogger(__name__)

DOCS_STATIC = "/docs-static"


# ----------------------------------------------------------------------------------------------
API_DESCRIPTION = """Learned vehicle motion primitives (MP-RBFN). A query is (v0 [m/s], delta0 [rad], xf [m], yf [m],
thetaf [rad]) in the vehicle frame at the rear axle at t = 0 (x forward, y left); a trajectory is 31 samples at
t = 0.0, 0.1, ..., 3.0 s of [x, y, v, delta, theta]. Every answer carries per query in_domain, p_feasible and
kinematic_violation. Guide: docs/planner-guide.md; contract: docs/spec.md."""


def _docs_assets() -> Path | None:
    """Swagger UI and ReDoc files shipped with the fastapi-offline wheel (no CDN), or None if not installed."""
    try:
        import fastapi_offline
    except ImportError:
        return None
    path = Path(fastapi_offline.__file__).parent / "static"
    return path if (path / "swagger-ui-bundle.js").is_file() else None


def create_app(core: InferenceCore) -> FastAPI:
    # redirect_slashes off: Starlette builds the redirect's Location from the Host header (Host: evil.example ->
    # 307 to it); a path with a trailing slash is a 404 like any unknown path.
    app = FastAPI(
        title="mp-rbfn", version=__version__, description=API_DESCRIPTION, docs_url=None, redoc_url=None,
        redirect_slashes=False, openapi_url="/openapi.json" if core.settings.docs else None,
    )  # fmt: skip
    bearer = core.settings.token is not None
    app.openapi = lambda: app.openapi_schema or _cache_openapi(app, bearer)  # type: ignore[method-assign]

    @app.exception_handler(MpRbfnError)
    async def _domain_error(request: Request, exc: MpRbfnError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=exc.http_status)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        # A bug, never the client's fault: logged with its traceback, answered as JSON, server keeps running.
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"error": "internal server error (logged)"}, status_code=500)

    @app.exception_handler(ClientDisconnect)
    async def _gone(request: Request, exc: ClientDisconnect) -> Response:
        # The client closed the connection before its body arrived: nobody reads an answer, and it is no bug.
        core.metrics.failures.labels("rest", "disconnected").inc()
        log.info("client %s went away during %s %s; dropped", _peer(request), request.method, request.url.path)
        return Response(status_code=400)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
        # The router's own 404 / 405 (and any HTTPException): {"error": ...} like every other error.
        if exc.status_code in (204, 304):
            return Response(status_code=exc.status_code, headers=exc.headers)
        message = {404: f"no route {request.url.path}", 405: f"{request.method} is not allowed on {request.url.path}"}
        text = message.get(exc.status_code, str(exc.detail))
        return JSONResponse({"error": text}, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"error": validation_message(exc.errors())}, status_code=400)

    register_prediction_routes(app, core)
    register_model_routes(app, core)
    if core.settings.docs:  # --no-docs: no /docs, /redoc, /openapi.json
        _register_docs(app)
    register_v2_routes(app, core)
    return app


def _peer(request: Request) -> str:
    client = request.client
    return f"{client.host}:{client.port}" if client else "?"


def _cache_openapi(app: FastAPI, bearer_auth: bool) -> dict[str, Any]:
    app.openapi_schema = openapi_document(app, bearer_auth)
    return app.openapi_schema


def _register_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from bundled files: they work without internet."""
    assets = _docs_assets()
    if assets is None:
        log.warning("fastapi-offline is not installed: /docs and /redoc are off (pip install fastapi-offline)")
        return
    app.mount(DOCS_STATIC, StaticFiles(directory=assets), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    async def docs(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        static = f"{root}{DOCS_STATIC}"
        return get_swagger_ui_html(
            openapi_url=f"{root}/openapi.json",
            title="mp-rbfn API",
            swagger_js_url=f"{static}/swagger-ui-bundle.js",
            swagger_css_url=f"{static}/swagger-ui.css",
            swagger_favicon_url=f"{static}/favicon.png",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "")
        static = f"{root}{DOCS_STATIC}"
        return get_redoc_html(
            openapi_url=f"{root}/openapi.json",
            title="mp-rbfn API",
            redoc_js_url=f"{static}/redoc.standalone.js",
            redoc_favicon_url=f"{static}/favicon.png",
            with_google_fonts=False,
        )
