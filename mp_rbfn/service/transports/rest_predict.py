"""The mp-rbfn v1 prediction routes: ``POST /v1/trajectories`` and ``POST /v1/trajectories/grid``. They convert the
wire format (``rest_validation``, ``rest_encoding``) to ``InferenceCore`` calls and back."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

from fastapi import FastAPI, Request, Response

from mp_rbfn.kernel.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    UnsupportedMediaTypeError,
)
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.core.geometry import Pose
from mp_rbfn.service.transports import large
from mp_rbfn.service.transports.rest_encoding import decode_queries, negotiate, read_json_body, respond, timed
from mp_rbfn.service.transports.rest_validation import parse_body, validation_message
from mp_rbfn.service.transports.schemas import (
    JSON,
    NPY,
    RAW,
    GridBody,
    GridResponse,
    TrajectoriesBody,
    TrajectoriesResponse,
    json_body,
    prediction_responses,
)

# JSON bodies from this size on (~1 000 queries) are parsed on a codec thread, in pieces (transports.large).
_LARGE_BODY_BYTES = 64 * 1024


def register_prediction_routes(app: FastAPI, core: InferenceCore) -> None:
    """Add the v1 prediction routes to ``app``; domain errors propagate to the app's one exception handler."""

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
        if content_type not in (JSON, RAW, NPY):
            raise UnsupportedMediaTypeError(f"cannot read a {content_type!r} body; send {JSON}, {RAW} or {NPY}")
        limit = core.settings.max_queries
        queries: Any
        if content_type == JSON:
            body = await read_json_body(request, limit)
            if len(body) >= _LARGE_BODY_BYTES:
                req, queries = await core.off_loop(large.parse_queries_json, TrajectoriesBody, body, limit,
                                                   validation_message)  # fmt: skip
            else:
                req = parse_body(TrajectoriesBody, body)
                queries = req.rows()
            params = BinaryParams(req.model, req.version, req.origin.pose() if req.origin else None, req.strict,
                                  req.accelerations)  # fmt: skip
        else:
            params = binary_params(request)
            fields = core.query_fields(params.model, params.version)  # a raw body's width is the model's
            declared, row = request.headers.get("content-length", ""), 4 * len(fields)
            if content_type == RAW and declared.isdigit() and int(declared) > row * limit:
                raise BatchTooLargeError(
                    f"{int(declared)} bytes hold {int(declared) // row} queries; the limit is {limit}"
                )
            name = params.model or core.settings.default_model
            queries = decode_queries(await request.body(), content_type, fields, name)
        result = await core.predict(
            queries, model=params.model, version=params.version, origin=params.origin, strict=params.strict,
            accelerations=params.accelerations, transport="rest",
        )  # fmt: skip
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
            feasible_only=req.feasible_only, accelerations=req.accelerations, transport="rest",
        )  # fmt: skip
        return timed(await respond(core, result, media, with_queries=True), started)


@dataclass(frozen=True)
class BinaryParams:
    """The request's parameters beside its queries: from the JSON body, or a binary body's query string."""

    model: str | None
    version: int | None
    origin: Pose | None
    strict: bool | None
    accelerations: bool = False


def binary_params(request: Request) -> BinaryParams:
    """model, version, origin ("x,y,theta"), strict and accelerations from the query string of a binary request."""
    params = request.query_params
    usage = "query parameters: version=<int>, origin=<x>,<y>,<theta>, strict=true|false, accelerations=true|false"
    try:
        version = int(params["version"]) if "version" in params else None
        xyt = tuple(float(v) for v in params["origin"].split(",")) if "origin" in params else None
    except ValueError:
        raise MalformedRequestError(usage) from None
    if xyt is not None and len(xyt) != 3:
        raise MalformedRequestError(usage)
    flags: dict[str, bool | None] = {"strict": None, "accelerations": None}
    for name in flags:
        if name in params:
            flag = params[name].lower()
            if flag not in _TRUE + _FALSE:
                raise MalformedRequestError(f"{name}={params[name]!r}: {usage}")
            flags[name] = flag in _TRUE
    if version is not None and version < 1:
        raise MalformedRequestError(f"version must be >= 1, got {version}")
    origin = Pose(*xyt) if xyt is not None else None  # InvalidQueryError naming a non-finite or huge pose
    return BinaryParams(params.get("model"), version, origin, flags["strict"], bool(flags["accelerations"]))


_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")
