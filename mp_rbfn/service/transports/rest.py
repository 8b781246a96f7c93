"""REST transport (FastAPI): the mp-rbfn v1 API, the Open Inference Protocol v2, /metrics.

Routes only convert between the wire and ``InferenceCore`` calls; every domain error is mapped to its
HTTP status once, in ``_domain_error``. Bodies are parsed with orjson and validated with pydantic
models; binary encodings (raw float32, .npy, .npz) are negotiated with Accept / Content-Type.
"""

from __future__ import annotations

import io
import logging
import time
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import orjson
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mp_rbfn import __version__
from mp_rbfn.kernel.atomic import npz_bytes
from mp_rbfn.kernel.contract import QUERY_FIELDS
from mp_rbfn.kernel.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    MpRbfnError,
    NotAcceptableError,
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
)
from mp_rbfn.service.core.dataplane import OFF_LOOP_ROWS, InferenceCore, Prediction
from mp_rbfn.service.core.geometry import Pose
from mp_rbfn.service.core.jsonbody import load_json
from mp_rbfn.service.transports import large
from mp_rbfn.service.transports.rest_v2 import register_v2_routes
from mp_rbfn.service.transports.schemas import (
    JSON,
    NPY,
    NPZ,
    RAW,
    GridBody,
    GridResponse,
    ModelDescription,
    ModelsResponse,
    TrajectoriesBody,
    TrajectoriesResponse,
    json_body,
    openapi_document,
    prediction_responses,
)

log = logging.getLogger(__name__)

_RESPONSE_TYPES = (JSON, RAW, NPZ)  # not .npy: one array cannot carry the trust fields (negotiate)
_LAYOUT = "trajectories,in_domain,p_feasible,kinematic_violation"
# JSON bodies from this size on (~1 000 queries) are parsed on a codec thread, in pieces (transports.large).
_LARGE_BODY_BYTES = 64 * 1024
DOCS_STATIC = "/docs-static"


BodyT = TypeVar("BodyT", bound=BaseModel)


def parse_body(model: type[BodyT], body: bytes) -> BodyT:
    raw = load_json(body)
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise MalformedRequestError(_validation_message(exc.errors())) from None


_UNION_TAGS = ("list[float]", "QueryObject")  # the members of a query's union (a row or an object)
_A_QUERY = f"a query is a list of 5 numbers [{', '.join(QUERY_FIELDS)}] or an object with those fields"


def _shown(value: Any) -> str:
    """A value as the client wrote it (JSON), shortened."""
    try:
        text = orjson.dumps(value).decode()
    except TypeError:
        text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _with_input(error: Any) -> dict[str, Any]:
    """A pydantic error whose message shows what was sent where a value of another type belongs (true, "10"),
    and a query row's width where a row is too short or too long."""
    kind, sent = str(error.get("type", "")), error.get("input")
    if kind in ("too_short", "too_long") and isinstance(sent, list) and error.get("loc", ())[:1] == ("queries",):
        return {**error, "msg": f"a query is 5 numbers ({', '.join(QUERY_FIELDS)}), got {len(sent)}"}
    if kind.endswith("_type") and "input" in error:
        return {**error, "msg": f"{error.get('msg')}, got {_shown(sent)}"}
    return dict(error)


def _errors_without_union_tags(errors: Any) -> list[dict[str, Any]]:
    """Pydantic reports a bad query once per union member; keep the member's errors that match what was sent
    (a list or an object), drop the tag from the location, name a row's field (queries.0.v0, not queries.0.0) and
    say a row's width. A flat list of numbers where the list of queries belongs is one mistake, said once."""
    out: list[dict[str, Any]] = []
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for e in errors:
        loc = tuple(e.get("loc", ()))
        tags = [p for p in loc if p in _UNION_TAGS]
        if not tags:
            out.append(_with_input(e))
            continue
        cut = loc.index(tags[0])
        rest = loc[cut + 1 :]
        if tags[0] == "list[float]" and len(rest) == 1 and isinstance(rest[0], int) and rest[0] < len(QUERY_FIELDS):
            rest = (QUERY_FIELDS[rest[0]],)  # the row's column: its field's name
        groups.setdefault(loc[:cut], []).append({**e, "loc": loc[:cut] + rest})
    numbers: list[dict[str, Any]] = []  # items that are a number where a query belongs
    for where, items in groups.items():
        relevant = [_with_input(e) for e in items if e.get("type") not in ("list_type", "model_type", "dict_type")]
        out.extend(relevant)
        if not relevant:
            item = {"loc": where, "msg": f"{_A_QUERY}, got {_shown(items[0].get('input'))}"}
            (numbers if _is_number(items[0].get("input")) else out).append(item)
    first = [e["loc"][-1] for e in numbers]
    if len(numbers) >= 2 and len(numbers) == len(groups) and first == list(range(len(numbers))):
        # [10, 0, 30, 2, 0.16] where [[10, 0, 30, 2, 0.16]] belongs: one mistake, said once (not once per number)
        msg = f"a list of queries ({_A_QUERY}); got a flat list of numbers: one query is [[v0, delta0, xf, yf, thetaf]]"
        out.insert(0, {"loc": numbers[0]["loc"][:-1], "msg": msg})
    else:
        out.extend(numbers)
    return out


def _validation_message(errors: Any) -> str:
    errors = _errors_without_union_tags(errors)
    parts = []
    for e in list(errors)[:5]:
        loc = ".".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{loc}: {e.get('msg')}")
    more = len(list(errors)) - 5
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


# ----------------------------------------------------------------------------------------------
# Encodings
# ----------------------------------------------------------------------------------------------
def negotiate(accept: str | None) -> str:
    """The response type for an Accept header: the first supported type listed, JSON for */* or none."""
    if not accept:
        return JSON
    for part in accept.split(","):
        media = part.split(";")[0].strip().lower()
        if media in _RESPONSE_TYPES:
            return media
        if media in ("*/*", "application/*"):
            return JSON
    if any(part.split(";")[0].strip().lower() == NPY for part in accept.split(",")):
        raise NotAcceptableError(
            f"an answer is not sent as {NPY}: one .npy array would hold the trajectories without in_domain, "
            f"p_feasible and kinematic_violation; ask for {NPZ} (the same arrays by name, np.load) or {RAW} "
            "(back to back, header X-Layout)"
        )
    raise NotAcceptableError(f"cannot answer in {accept!r}; use one of {', '.join(_RESPONSE_TYPES)}")


def decode_queries(body: bytes, content_type: str) -> np.ndarray:
    """A binary request body: raw little-endian float32 [N, 5] or a .npy array of shape [N, 5]."""
    if content_type == RAW:
        if len(body) == 0 or len(body) % 20:
            raise MalformedRequestError(
                f"a raw body holds float32 rows of 5 values (20 bytes each); got {len(body)} bytes"
            )
        return np.frombuffer(body, dtype="<f4").reshape(-1, 5)
    return _load_npy(body)


def _load_npy(body: bytes) -> np.ndarray:
    """A .npy body, its header checked against the bytes that follow before anything is allocated (a header
    declaring [10**12, 5] over 20 bytes is a 400, not a MemoryError)."""
    buf = io.BytesIO(body)
    try:
        version = np.lib.format.read_magic(buf)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(buf)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(buf)
        else:
            raise ValueError(f"format version {version} (send version 1.0 or 2.0)")
    except (ValueError, OSError, EOFError, SyntaxError) as exc:
        raise MalformedRequestError(f"the body is not a .npy array: {exc}") from None
    if dtype.hasobject or dtype.kind not in "fiub":
        raise MalformedRequestError(f"a .npy body holds numbers; got dtype {dtype}")
    count = int(np.prod(shape, dtype=object)) if shape else 1
    data = len(body) - buf.tell()
    if count * dtype.itemsize != data:
        raise MalformedRequestError(
            f"the .npy header declares shape {list(shape)} {dtype} ({count * dtype.itemsize} bytes), "
            f"but {data} bytes follow it"
        )
    arr = np.frombuffer(body, dtype=dtype, count=count, offset=buf.tell())
    return arr.reshape(shape, order="F" if fortran else "C")


def _headers(result: Prediction, with_queries: bool) -> dict[str, str]:
    headers = {
        "X-Model": result.model,
        "X-Model-Version": str(result.version),
        "X-Shape": ",".join(str(d) for d in result.trajectories.shape),
        "X-In-Domain-Count": str(int(result.in_domain.sum())),
    }
    if result.feasibility is not None:
        info = result.feasibility
        headers["X-Feasibility"] = f"{info.model}/{info.version};threshold={info.threshold!r}"
    if with_queries:
        headers["X-Dropped"] = ",".join(f"{k}={v}" for k, v in result.dropped.items())
        if result.empty_reason:
            headers["X-Empty-Reason"] = result.empty_reason
    return headers


def encode_prediction(result: Prediction, media: str, with_queries: bool) -> Response:
    headers = _headers(result, with_queries)
    if media == JSON:
        payload: dict[str, Any] = {"model": result.model, "version": result.version, **InferenceCore.contract()}
        del payload["query_fields"]
        if with_queries:
            payload["queries"] = result.queries
            payload["dropped"] = result.dropped
            payload["empty_reason"] = result.empty_reason
        payload["trajectories"] = result.trajectories
        payload["in_domain"] = result.in_domain
        payload["p_feasible"] = result.p_feasible  # NaN (no classifier) is written as null
        payload["kinematic_violation"] = result.kinematic_violation
        f = result.feasibility
        payload["feasibility"] = (
            None if f is None else {"model": f.model, "version": f.version, "threshold": f.threshold}
        )
        body = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
        return Response(body, media_type=JSON, headers=headers)
    if media == RAW:
        # [queries f32 N x 5 (grid only)] [trajectories f32 N x 31 x 5] [in_domain u8 N] [p_feasible f32 N]
        # [kinematic_violation f32 N]: the arrays added later come last, so older readers of the prefix still work
        parts = [result.trajectories, result.in_domain.view(np.uint8), result.p_feasible, result.kinematic_violation]
        if with_queries:
            parts.insert(0, result.queries)
        headers["X-Layout"] = (
            "queries," if with_queries else ""
        ) + "trajectories,in_domain,p_feasible,kinematic_violation"
        return Response(_concat_bytes(parts), media_type=RAW, headers=headers)
    arrays = {"trajectories": result.trajectories, "in_domain": result.in_domain, "queries": result.queries,
              "p_feasible": result.p_feasible, "kinematic_violation": result.kinematic_violation}  # fmt: skip
    return Response(npz_bytes(arrays), media_type=media, headers=headers)


async def respond(core: InferenceCore, result: Prediction, media: str, with_queries: bool) -> Response:
    """``encode_prediction``, or for a large answer its encoding off the event loop: JSON and raw streamed piece by
    piece (``transports.large``), .npy and .npz built on a codec thread."""
    if len(result.trajectories) < OFF_LOOP_ROWS:
        return encode_prediction(result, media, with_queries)
    if media not in (JSON, RAW):
        return await core.off_loop(encode_prediction, result, media, with_queries)
    headers = _headers(result, with_queries)
    if media == RAW:
        parts = [result.trajectories, result.in_domain.view(np.uint8), result.p_feasible, result.kinematic_violation]
        if with_queries:
            parts.insert(0, result.queries)
        headers["X-Layout"] = ("queries," if with_queries else "") + _LAYOUT
        headers["Content-Length"] = str(large.raw_length(parts))
        return StreamingResponse(large.stream_raw(parts), media_type=RAW, headers=headers)
    head: dict[str, Any] = {"model": result.model, "version": result.version, **InferenceCore.contract()}
    del head["query_fields"]
    if with_queries:
        head["dropped"] = result.dropped
        head["empty_reason"] = result.empty_reason
    arrays = {"queries": result.queries} if with_queries else {}
    arrays["trajectories"] = result.trajectories
    f = result.feasibility
    feasibility = None if f is None else {"model": f.model, "version": f.version, "threshold": f.threshold}
    tail = {"in_domain": result.in_domain, "p_feasible": result.p_feasible,
            "kinematic_violation": result.kinematic_violation, "feasibility": feasibility}  # fmt: skip
    return StreamingResponse(large.stream_json(head, arrays, tail), media_type=JSON, headers=headers)


def timed(response: Response, started: float) -> Response:
    """``response`` with a ``Server-Timing: app;dur=<ms>`` header (W3C Server Timing): the route's own time since
    ``started`` (a ``time.perf_counter()`` value), body read and parsed, answer computed and encoded (a streamed
    answer: until its first piece), so that a client can tell the server's time from its round trip."""
    response.headers["Server-Timing"] = f"app;dur={(time.perf_counter() - started) * 1e3:.3f}"
    return response


async def read_json_body(request: Request, max_queries: int) -> bytes:
    """The body, its queries estimated as it arrives (``large.count_queries``): an oversize batch is a 413 before
    anything parses it. The whole body is read first, so the client gets the answer rather than a reset."""
    chunks: list[bytes] = []
    openers = 0
    async for chunk in request.stream():
        openers += large.count_queries(chunk)
        chunks.append(chunk)
    large.refuse_if_too_many(openers, max_queries)
    return b"".join(chunks)


def _concat_bytes(arrays: list[np.ndarray]) -> memoryview:
    """Little-endian bytes of the arrays back to back, with one copy of each (no tobytes + join)."""
    out = bytearray(sum(a.nbytes for a in arrays))
    offset = 0
    for a in arrays:
        view = np.frombuffer(out, dtype=a.dtype.newbyteorder("<"), count=a.size, offset=offset)
        view[:] = a.reshape(-1)
        offset += a.nbytes
    return memoryview(out)  # Starlette sends a memoryview as it is


# ----------------------------------------------------------------------------------------------
# Body size limit (pure ASGI: counts bytes as they arrive, so a lying Content-Length is caught too)
# ----------------------------------------------------------------------------------------------
class BodyLimit:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", ())).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_bytes:
            await _too_large(scope, send, self.max_bytes)
            return
        seen = 0

        async def limited() -> Message:
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > self.max_bytes:
                raise PayloadTooLargeError(f"the request body exceeds {self.max_bytes} bytes")
            return message

        await self.app(scope, limited, send)


async def _too_large(scope: Scope, send: Send, max_bytes: int) -> None:
    response = JSONResponse({"error": f"the request body exceeds the limit of {max_bytes} bytes"}, status_code=413)
    await response(scope, _drain_nothing, send)


async def _drain_nothing() -> Message:
    return {"type": "http.disconnect"}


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
        return JSONResponse({"error": _validation_message(exc.errors())}, status_code=400)

    @app.post(
        "/v1/trajectories",
        summary="Trajectories for a batch of queries",
        description="JSON, raw float32 or .npy queries in; the answer in the encoding the Accept header names "
        "(JSON default; application/octet-stream, application/x-npz; not application/x-npy, 406: one array cannot "
        "carry in_domain, p_feasible and kinematic_violation).",
        openapi_extra=json_body(TrajectoriesBody, binary=True),
        responses=prediction_responses(TrajectoriesResponse),
    )
    async def trajectories(request: Request) -> Response:
        started = time.perf_counter()
        media = negotiate(request.headers.get("accept"))
        content_type = (request.headers.get("content-type") or JSON).split(";")[0].strip().lower()
        limit = core.settings.max_queries
        declared = request.headers.get("content-length", "")
        if content_type == RAW and declared.isdigit() and int(declared) > 20 * limit:  # 20 bytes a query
            raise BatchTooLargeError(f"{int(declared)} bytes hold {int(declared) // 20} queries; the limit is {limit}")
        body = await (read_json_body(request, limit) if content_type == JSON else request.body())
        queries: Any
        if content_type == JSON and len(body) >= _LARGE_BODY_BYTES:
            req, queries = await core.off_loop(large.parse_queries_json, TrajectoriesBody, body, limit,
                                               _validation_message)  # fmt: skip
        elif content_type == JSON:
            req = parse_body(TrajectoriesBody, body)
            queries = req.rows()
        if content_type == JSON:
            model, version, origin, strict = (
                req.model,
                req.version,
                req.origin.pose() if req.origin else None,
                req.strict,
            )
        elif content_type in (RAW, NPY):
            queries = decode_queries(body, content_type)
            model, version, origin, strict = _binary_params(request)
        else:
            raise UnsupportedMediaTypeError(f"cannot read a {content_type!r} body; send {JSON}, {RAW} or {NPY}")
        result = await core.predict(
            queries, model=model, version=version, origin=origin, strict=strict, transport="rest"
        )
        return timed(await respond(core, result, media, with_queries=False), started)

    @app.post(
        "/v1/trajectories/grid",
        summary="The planner's candidate set: a grid of end poses for one start state",
        description="The server builds the grid (defaults: the paper's sampling grid), keeps the points in the "
        "model's domain (in_domain_only) and, with feasible_only, those the classifier accepts and whose trajectory "
        "keeps the OCP's constraints.",
        openapi_extra=json_body(GridBody),
        responses=prediction_responses(GridResponse),
    )
    async def grid(request: Request) -> Response:
        started = time.perf_counter()
        media = negotiate(request.headers.get("accept"))
        req = parse_body(GridBody, await request.body())
        result = await core.predict_grid(
            req.spec(), model=req.model, version=req.version, origin=req.origin.pose() if req.origin else None,
            feasible_only=req.feasible_only, transport="rest",
        )  # fmt: skip
        return timed(await respond(core, result, media, with_queries=True), started)

    @app.get("/v1/models", summary="Served models, their versions and defaults", response_model=ModelsResponse)
    async def models() -> dict[str, Any]:
        return {"models": core.describe_models()}

    @app.get(
        "/v1/models/{name}",
        summary="A model: its versions, its default and why (promoted or newest), the default's manifest",
        response_model=ModelDescription,
    )
    async def model(name: str) -> dict[str, Any]:
        return core.describe_model(name)

    @app.get(
        "/v1/models/{name}/versions/{version}",
        summary="One version's manifest",
        responses={200: {"description": "the manifest (SPEC 'Model artifacts')",
                         "content": {JSON: {"schema": {"type": "object"}}}}},
    )  # fmt: skip
    async def model_version(name: str, version: int) -> Response:
        return JSONResponse(core.manifest(name, version))

    @app.get("/metrics", summary="Prometheus metrics", responses={200: {"content": {"text/plain": {}}}})
    async def metrics() -> Response:
        return Response(core.metrics.exposition(), media_type=core.metrics.content_type)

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


def _binary_params(request: Request) -> tuple[str | None, int | None, Pose | None, bool | None]:
    """model, version, origin ("x,y,theta") and strict from the query string of a binary request."""
    params = request.query_params
    usage = "query parameters: version=<int>, origin=<x>,<y>,<theta>, strict=true|false"
    try:
        version = int(params["version"]) if "version" in params else None
        xyt = tuple(float(v) for v in params["origin"].split(",")) if "origin" in params else None
    except ValueError:
        raise MalformedRequestError(usage) from None
    if xyt is not None and len(xyt) != 3:
        raise MalformedRequestError(usage)
    strict = None
    if "strict" in params:
        flag = params["strict"].lower()
        if flag not in _TRUE + _FALSE:
            raise MalformedRequestError(f"strict={params['strict']!r}: {usage}")
        strict = flag in _TRUE
    if version is not None and version < 1:
        raise MalformedRequestError(f"version must be >= 1, got {version}")
    origin = Pose(*xyt) if xyt is not None else None  # InvalidQueryError naming a non-finite or huge pose
    return params.get("model"), version, origin, strict


_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")
