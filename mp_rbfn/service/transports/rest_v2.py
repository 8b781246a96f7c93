"""The Open Inference Protocol v2 over REST: routes only, over ``InferenceCore`` and the v2 codec.

Health (``/v2/health/live``, ``/v2/health/ready``), server and model metadata, readiness and inference
with the binary tensor data extension (``core/v2.py`` decodes and encodes; nothing here knows tensors).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI, Request, Response

from mp_rbfn.kernel.contract import ACCELERATIONS_NAME
from mp_rbfn.service.core.dataplane import OFF_LOOP_ROWS, InferenceCore
from mp_rbfn.service.core.v2 import (
    HEADER_LENGTH,
    InferRequest,
    ModelInterface,
    decode_request,
    encode_reply,
    model_interface,
    model_metadata,
    output_tensors,
    parse_version,
    server_metadata,
    split_body,
)

_V2_BODY: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "description": "An Open Inference Protocol v2 request: one input 'queries' FP32 [N, F] (F: the model's query "
        "fields, 5 or 6 in the a0 variant; its metadata's input shape); outputs 'trajectories' (default), "
        "'accelerations' (FP32 [N, 31], models that have it), 'p_feasible', 'kinematic_violation' (FP32 [N]), "
        "'in_domain' (BOOL [N]). With the binary tensor extension the JSON header (Inference-Header-Content-Length "
        "bytes) is followed by the raw tensors.",
        "content": {
            "application/json": {
                "schema": {"type": "object", "required": ["inputs"]},
                "example": {
                    "inputs": [{"name": "queries", "datatype": "FP32", "shape": [1, 5], "data": [10, 0, 30, 2, 0.16]}],
                    "outputs": [
                        {"name": "trajectories"},
                        {"name": "p_feasible"},
                        {"name": "kinematic_violation"},
                        {"name": "in_domain"},
                    ],
                },
            },
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}


# Health and readiness answer with a status and no body (the protocol's HTTP/REST health API).
_EMPTY_200: dict[int | str, dict[str, Any]] = {200: {"description": "yes (no body)", "content": {}}}


_LARGE_BODY_BYTES = 64 * 1024  # from here on (~3 000 binary queries) a body is decoded off the event loop


def _decode(body: bytes, header_length: str | None, interface: ModelInterface) -> InferRequest:
    header, binary = split_body(body, header_length)
    return decode_request(header, binary, *interface)


def register_v2_routes(app: FastAPI, core: InferenceCore) -> None:
    """Add the v2 routes to ``app``; domain errors propagate to the app's one exception handler."""

    @app.get("/v2/health/live", summary="v2: the server process is up", responses=_EMPTY_200, response_class=Response)
    async def live() -> Response:
        return Response(status_code=200)

    @app.get(
        "/v2/health/ready", summary="v2: at least one model is loaded and the server is not draining",
        responses={**_EMPTY_200, 503: {"description": "not ready: no model loaded yet, or draining", "content": {}}},
        response_class=Response,
    )  # fmt: skip
    async def ready() -> Response:
        return Response(status_code=200 if core.ready else 503)

    @app.get("/v2", summary="v2: server metadata")
    async def metadata() -> dict[str, Any]:
        return server_metadata()

    @app.get("/v2/models/{name}", summary="v2: model metadata")
    async def model(name: str) -> dict[str, Any]:
        return model_metadata(core, name, None)

    @app.get("/v2/models/{name}/versions/{version}", summary="v2: model metadata of one version")
    async def model_version(name: str, version: str) -> dict[str, Any]:
        return model_metadata(core, name, parse_version(version))

    @app.get("/v2/models/{name}/ready", summary="v2: model readiness", responses=_EMPTY_200, response_class=Response)
    async def model_ready(name: str) -> Response:
        core.resolve(name)
        return Response(status_code=200)

    @app.get(
        "/v2/models/{name}/versions/{version}/ready",
        summary="v2: readiness of one version",
        responses=_EMPTY_200,
        response_class=Response,
    )
    async def version_ready(name: str, version: str) -> Response:
        core.resolve(name, parse_version(version))
        return Response(status_code=200)

    async def infer(request: Request, name: str, version: int | None) -> Response:
        core.resolve(name, version)  # an unknown model is NOT_FOUND whatever the body
        interface = model_interface(core, name, version)
        raw = await request.body()
        # Large bodies and answers are decoded and encoded on a codec thread, not on the event loop (issue 13).
        length = request.headers.get(HEADER_LENGTH)
        large = len(raw) >= _LARGE_BODY_BYTES
        decoded = await core.off_loop(_decode, raw, length, interface) if large else _decode(raw, length, interface)
        result = await core.predict(
            decoded.queries, model=name, version=version, strict=decoded.strict,
            accelerations=ACCELERATIONS_NAME in decoded.outputs, transport="rest-v2",
        )  # fmt: skip
        tensors = output_tensors(decoded.outputs, result)
        reply = (decoded.id, result.model, result.version, tensors, decoded.wants_binary)
        large_answer = len(result.trajectories) >= OFF_LOOP_ROWS
        body, head_length = await core.off_loop(encode_reply, *reply) if large_answer else encode_reply(*reply)
        if head_length is None:
            return Response(body, media_type="application/json")
        return Response(body, media_type="application/octet-stream", headers={HEADER_LENGTH: str(head_length)})

    @app.post("/v2/models/{name}/infer", summary="v2: inference on the default version", openapi_extra=_V2_BODY)
    async def infer_newest(request: Request, name: str) -> Response:
        return await infer(request, name, None)

    @app.post(
        "/v2/models/{name}/versions/{version}/infer", summary="v2: inference on one version", openapi_extra=_V2_BODY
    )
    async def infer_version(request: Request, name: str, version: str) -> Response:
        return await infer(request, name, parse_version(version))
