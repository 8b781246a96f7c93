"""REST transport (FastAPI): the mp-rbfn v1 API, the Open Inference Protocol v2, /metrics.

Routes only convert between the wire and ``InferenceCore`` calls; every domain error is mapped to its
HTTP status once, in ``_domain_error``. Bodies are parsed with orjson and validated with pydantic
models; binary encodings (raw float32, .npy, .npz) are negotiated with Accept / Content-Type.
"""

from __future__ import annotations

import io
import logging
from typing import Annotated, Any, TypeVar

import numpy as np
import orjson
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from mp_rbfn import __version__
from mp_rbfn.kernel.atomic import npz_bytes
from mp_rbfn.kernel.errors import (
    MalformedRequestError,
    MpRbfnError,
    NotAcceptableError,
    PayloadTooLargeError,
    UnsupportedMediaTypeError,
)
from mp_rbfn.service.core.dataplane import InferenceCore, Prediction
from mp_rbfn.service.core.geometry import GridSpec, Pose, Range
from mp_rbfn.service.transports.rest_v2 import register_v2_routes

log = logging.getLogger(__name__)

JSON = "application/json"
RAW = "application/octet-stream"
NPY = "application/x-npy"
NPZ = "application/x-npz"
_RESPONSE_TYPES = (JSON, RAW, NPY, NPZ)


# ----------------------------------------------------------------------------------------------
# Request bodies (pydantic: validation at the edge, messages that name the field)
# ----------------------------------------------------------------------------------------------
class OriginBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    x: float
    y: float
    theta: float

    def pose(self) -> Pose:
        return Pose(self.x, self.y, self.theta)


class TrajectoriesBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    queries: list[Annotated[list[float], Field(min_length=5, max_length=5)]] = Field(
        description="[N, 5] rows (v0 [m/s], delta0 [rad], xf [m], yf [m], thetaf [rad]), vehicle frame"
    )
    model: str | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    origin: OriginBody | None = Field(None, description="return trajectories in the frame where the vehicle is here")
    strict: bool | None = Field(None, description="reject queries outside the model's input domain")


class RangeBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    min: float
    max: float
    step: Annotated[float, Field(gt=0)]


class GridBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    v0: float = Field(description="initial speed [m/s]")
    delta0: float = Field(0.0, description="initial steering angle [rad]")
    xf: RangeBody | None = Field(None, description="default: 0 .. r_max(v0), step 3 m")
    yf: RangeBody | None = Field(None, description="default: -r_max(v0) .. r_max(v0), step 1 m")
    thetaf: RangeBody | None = Field(None, description="default: -1.6 .. 1.6 rad, step 0.16 rad")
    in_domain_only: bool = Field(True, description="only the grid points in the model's input domain")
    model: str | None = None
    version: Annotated[int, Field(ge=1)] | None = None
    origin: OriginBody | None = None

    def spec(self) -> GridSpec:
        def rng(r: RangeBody | None) -> Range | None:
            return Range(r.min, r.max, r.step) if r else None

        return GridSpec(self.v0, self.delta0, rng(self.xf), rng(self.yf), rng(self.thetaf), self.in_domain_only)


BodyT = TypeVar("BodyT", bound=BaseModel)


def parse_body(model: type[BodyT], body: bytes) -> BodyT:
    try:
        raw = orjson.loads(body)
    except orjson.JSONDecodeError as exc:
        raise MalformedRequestError(f"the body is not valid JSON: {exc}") from None
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise MalformedRequestError(_validation_message(exc.errors())) from None


def _validation_message(errors: Any) -> str:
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
    raise NotAcceptableError(f"cannot answer in {accept!r}; use one of {', '.join(_RESPONSE_TYPES)}")


def decode_queries(body: bytes, content_type: str) -> np.ndarray:
    """A binary request body: raw little-endian float32 [N, 5] or a .npy array of shape [N, 5]."""
    if content_type == RAW:
        if len(body) == 0 or len(body) % 20:
            raise MalformedRequestError(
                f"a raw body holds float32 rows of 5 values (20 bytes each); got {len(body)} bytes"
            )
        return np.frombuffer(body, dtype="<f4").reshape(-1, 5)
    try:
        arr: np.ndarray = np.load(io.BytesIO(body), allow_pickle=False)
        return arr
    except (ValueError, OSError, EOFError) as exc:
        raise MalformedRequestError(f"the body is not a .npy array: {exc}") from None


def encode_prediction(result: Prediction, media: str, with_queries: bool) -> Response:
    headers = {
        "X-Model": result.model,
        "X-Model-Version": str(result.version),
        "X-Shape": ",".join(str(d) for d in result.trajectories.shape),
        "X-In-Domain-Count": str(int(result.in_domain.sum())),
    }
    if media == JSON:
        payload: dict[str, Any] = {"model": result.model, "version": result.version, **InferenceCore.contract()}
        del payload["query_fields"]
        if with_queries:
            payload["queries"] = result.queries
        payload["trajectories"] = result.trajectories
        payload["in_domain"] = result.in_domain
        body = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
        return Response(body, media_type=JSON, headers=headers)
    if media == RAW:
        # [queries float32 N x 5 (grid only)] [trajectories float32 N x 31 x 5] [in_domain uint8 N]
        parts = [result.trajectories, result.in_domain.view(np.uint8)]
        if with_queries:
            parts.insert(0, result.queries)
        headers["X-Layout"] = ("queries," if with_queries else "") + "trajectories,in_domain"
        return Response(_concat_bytes(parts), media_type=RAW, headers=headers)
    if media == NPY:
        buf = io.BytesIO()
        np.save(buf, result.trajectories)
        return Response(buf.getvalue(), media_type=media, headers=headers)
    arrays = {"trajectories": result.trajectories, "in_domain": result.in_domain, "queries": result.queries}
    return Response(npz_bytes(arrays), media_type=media, headers=headers)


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
def create_app(core: InferenceCore) -> FastAPI:
    app = FastAPI(
        title="mp-rbfn",
        version=__version__,
        description="Learned vehicle motion primitives (MP-RBFN): trajectories for (v0, delta0, xf, yf, thetaf).",
    )

    @app.exception_handler(MpRbfnError)
    async def _domain_error(request: Request, exc: MpRbfnError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=exc.http_status)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        # A bug, never the client's fault: logged with its traceback, answered as JSON, server keeps running.
        log.error("internal error on %s %s", request.method, request.url.path, exc_info=exc)
        return JSONResponse({"error": "internal server error (logged)"}, status_code=500)

    @app.exception_handler(RequestValidationError)
    async def _bad_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        return JSONResponse({"error": _validation_message(exc.errors())}, status_code=400)

    @app.post(
        "/v1/trajectories",
        summary="Trajectories for a batch of queries",
        openapi_extra={"requestBody": {"content": {JSON: {"schema": TrajectoriesBody.model_json_schema()}}}},
    )
    async def trajectories(request: Request) -> Response:
        media = negotiate(request.headers.get("accept"))
        content_type = (request.headers.get("content-type") or JSON).split(";")[0].strip().lower()
        body = await request.body()
        if content_type == JSON:
            req = parse_body(TrajectoriesBody, body)
            queries: Any = req.queries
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
        return encode_prediction(result, media, with_queries=False)

    @app.post(
        "/v1/trajectories/grid",
        summary="The planner's candidate set: a grid of end poses for one start state",
        openapi_extra={"requestBody": {"content": {JSON: {"schema": GridBody.model_json_schema()}}}},
    )
    async def grid(request: Request) -> Response:
        media = negotiate(request.headers.get("accept"))
        req = parse_body(GridBody, await request.body())
        result = await core.predict_grid(
            req.spec(), model=req.model, version=req.version, origin=req.origin.pose() if req.origin else None,
            transport="rest",
        )  # fmt: skip
        return encode_prediction(result, media, with_queries=True)

    @app.get("/v1/models", summary="Served models and their versions")
    async def models() -> dict[str, Any]:
        return {"models": core.describe_models()}

    @app.get("/v1/models/{name}", summary="A model's versions and the newest version's manifest")
    async def model(name: str) -> dict[str, Any]:
        return core.describe_model(name)

    @app.get("/v1/models/{name}/versions/{version}", summary="One version's manifest")
    async def model_version(name: str, version: int) -> dict[str, Any]:
        return core.manifest(name, version)

    @app.get("/metrics", summary="Prometheus metrics")
    async def metrics() -> Response:
        return Response(core.metrics.exposition(), media_type=core.metrics.content_type)

    register_v2_routes(app, core)
    return app


def _binary_params(request: Request) -> tuple[str | None, int | None, Pose | None, bool | None]:
    """model, version, origin ("x,y,theta") and strict from the query string of a binary request."""
    params = request.query_params
    try:
        version = int(params["version"]) if "version" in params else None
        origin = None
        if "origin" in params:
            x, y, theta = (float(v) for v in params["origin"].split(","))
            origin = Pose(x, y, theta)
        strict = None if "strict" not in params else params["strict"].lower() in ("1", "true", "yes")
    except ValueError:
        raise MalformedRequestError(
            "query parameters: version=<int>, origin=<x>,<y>,<theta>, strict=true|false"
        ) from None
    if version is not None and version < 1:
        raise MalformedRequestError(f"version must be >= 1, got {version}")
    return params.get("model"), version, origin, strict
