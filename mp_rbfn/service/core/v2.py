"""The Open Inference Protocol v2 (KServe / Triton): shared tensor and metadata logic, and its REST routes.

Tensor names are the ONNX model's (``queries`` FP32 [N, 5] -> ``trajectories`` FP32 [N, 31, 5]), so the
stock ``tritonclient`` works unchanged. The REST routes implement the binary tensor data extension: a
request whose ``Inference-Header-Content-Length`` header is n carries an n-byte JSON header followed by
the binary inputs; outputs asked for with ``binary_data`` come back the same way.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
import orjson
from fastapi import Request, Response

from mp_rbfn import __version__
from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, QUERY_FIELDS, STATE_ORDER
from mp_rbfn.kernel.errors import MalformedRequestError, ModelNotFoundError

if TYPE_CHECKING:
    from fastapi import FastAPI

    from mp_rbfn.service.core.dataplane import InferenceCore

PLATFORM = "onnxruntime_onnx"
HEADER_LENGTH = "Inference-Header-Content-Length"
_DTYPES: dict[str, np.dtype[Any]] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"), "FP16": np.dtype("<f2")}


def server_metadata() -> dict[str, Any]:
    return {"name": "mp-rbfn", "version": __version__, "extensions": ["binary_tensor_data"]}


def model_metadata(core: InferenceCore, name: str, version: int | None) -> dict[str, Any]:
    loaded = core.store.get(name, version)
    versions = [str(v) for v in sorted(core.store.snapshot.get(name, {}))]
    return {
        "name": name,
        "versions": versions if version is None else [str(loaded.version)],
        "platform": PLATFORM,
        "inputs": [{"name": INPUT_NAME, "datatype": "FP32", "shape": [-1, len(QUERY_FIELDS)]}],
        "outputs": [{"name": OUTPUT_NAME, "datatype": "FP32", "shape": [-1, N_NODES, len(STATE_ORDER)]}],
    }


def decode_input(name: str, datatype: str, shape: list[int], raw: bytes | None, data: Any) -> np.ndarray:
    """One input tensor (raw little-endian bytes or JSON ``data``) as float32 [N, 5]; names what is wrong."""
    if name != INPUT_NAME:
        raise MalformedRequestError(f"unknown input {name!r}; the model takes one input {INPUT_NAME!r} [N, 5]")
    dtype = _DTYPES.get(datatype)
    if dtype is None:
        raise MalformedRequestError(f"input {name!r}: datatype {datatype!r} unsupported; send FP32")
    shape = [int(d) for d in shape]
    if len(shape) != 2 or shape[1] != len(QUERY_FIELDS) or shape[0] < 1:
        raise MalformedRequestError(f"input {name!r}: shape must be [N, 5] with N >= 1, got {shape}")
    count = shape[0] * shape[1]
    if raw is not None:
        if len(raw) != count * dtype.itemsize:
            raise MalformedRequestError(
                f"input {name!r}: {len(raw)} bytes do not hold {shape} {datatype} ({count * dtype.itemsize} bytes)"
            )
        values = np.frombuffer(raw, dtype=dtype)
    else:
        try:
            values = np.asarray(data, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise MalformedRequestError(f"input {name!r}: data must be numbers") from None
        if values.size != count:
            raise MalformedRequestError(f"input {name!r}: {values.size} values do not fill shape {shape}")
    return values.reshape(shape).astype(np.float32, copy=False)


def check_output_name(name: object) -> None:
    """A requested output must be the model's one output."""
    if name != OUTPUT_NAME:
        raise MalformedRequestError(f"unknown output {name!r}; the model has {OUTPUT_NAME!r}")


def parse_version(version: str | None) -> int | None:
    if version in (None, ""):
        return None
    if not version.isdigit() or int(version) < 1:
        raise ModelNotFoundError(f"version {version!r} is not a positive integer")
    return int(version)


class V2Codec:
    """The v2 REST routes over one core."""

    def __init__(self, core: InferenceCore) -> None:
        self.core = core

    def register(self, app: FastAPI) -> None:
        core = self.core

        @app.get("/v2/health/live", summary="v2: the server process is up")
        async def live() -> Response:
            return Response(status_code=200)

        @app.get("/v2/health/ready", summary="v2: at least one model is loaded and the server is not draining")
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

        @app.get("/v2/models/{name}/ready", summary="v2: model readiness")
        async def model_ready(name: str) -> Response:
            core.store.get(name)
            return Response(status_code=200)

        @app.get("/v2/models/{name}/versions/{version}/ready", summary="v2: readiness of one version")
        async def version_ready(name: str, version: str) -> Response:
            core.store.get(name, parse_version(version))
            return Response(status_code=200)

        async def infer(request: Request, name: str, version: int | None) -> Response:
            core.store.get(name, version)  # an unknown model is NOT_FOUND whatever the body
            body = await request.body()
            header, binary = _split_body(body, request.headers.get(HEADER_LENGTH))
            queries, wants_binary = _decode_request(header, binary)
            strict = (header.get("parameters") or {}).get("strict")
            result = await core.predict(
                queries, model=name, version=version, strict=bool(strict) if strict is not None else None,
                transport="rest-v2",
            )  # fmt: skip
            out = result.trajectories
            tensor: dict[str, Any] = {"name": OUTPUT_NAME, "datatype": "FP32", "shape": list(out.shape)}
            reply: dict[str, Any] = {"model_name": result.model, "model_version": str(result.version),
                                     "outputs": [tensor]}  # fmt: skip
            if "id" in header:
                reply["id"] = header["id"]
            if not wants_binary:
                tensor["data"] = out.reshape(-1)
                return Response(orjson.dumps(reply, option=orjson.OPT_SERIALIZE_NUMPY), media_type="application/json")
            raw = out.astype("<f4", copy=False).tobytes()
            tensor["parameters"] = {"binary_data_size": len(raw)}
            head = orjson.dumps(reply)
            return Response(head + raw, media_type="application/octet-stream", headers={HEADER_LENGTH: str(len(head))})

        @app.post("/v2/models/{name}/infer", summary="v2: inference on the newest version")
        async def infer_newest(request: Request, name: str) -> Response:
            return await infer(request, name, None)

        @app.post("/v2/models/{name}/versions/{version}/infer", summary="v2: inference on one version")
        async def infer_version(request: Request, name: str, version: str) -> Response:
            return await infer(request, name, parse_version(version))


def _split_body(body: bytes, header_length: str | None) -> tuple[dict[str, Any], bytes]:
    if header_length is None:
        json_part, binary = body, b""
    else:
        if not header_length.isdigit() or int(header_length) > len(body):
            raise MalformedRequestError(f"{HEADER_LENGTH} {header_length!r} does not fit a {len(body)}-byte body")
        json_part, binary = body[: int(header_length)], body[int(header_length) :]
    try:
        header = orjson.loads(json_part)
    except orjson.JSONDecodeError as exc:
        raise MalformedRequestError(f"the inference request header is not valid JSON: {exc}") from None
    if not isinstance(header, dict) or not isinstance(header.get("inputs"), list) or not header["inputs"]:
        raise MalformedRequestError('the inference request needs "inputs": [{name, shape, datatype, data}]')
    return header, binary


def _decode_request(header: dict[str, Any], binary: bytes) -> tuple[np.ndarray, bool]:
    """The queries tensor and whether the output goes back as binary."""
    if len(header["inputs"]) != 1:
        raise MalformedRequestError(f"the model takes exactly one input ({INPUT_NAME!r}), got {len(header['inputs'])}")
    spec = header["inputs"][0]
    if not isinstance(spec, dict):
        raise MalformedRequestError("an input must be an object {name, shape, datatype, data}")
    size = (spec.get("parameters") or {}).get("binary_data_size")
    raw = None
    if size is not None:
        if not isinstance(size, int) or size != len(binary):
            raise MalformedRequestError(f"binary_data_size {size!r} does not match the {len(binary)} binary bytes")
        raw = binary
    elif "data" not in spec:
        raise MalformedRequestError(f"input {spec.get('name')!r} has neither data nor binary_data_size")
    try:
        queries = decode_input(str(spec.get("name")), str(spec.get("datatype")), list(spec.get("shape") or []),
                               raw, spec.get("data"))  # fmt: skip
    except (TypeError, ValueError) as exc:
        if isinstance(exc, MalformedRequestError):
            raise
        raise MalformedRequestError(f"input {spec.get('name')!r}: bad shape ({exc})") from None
    wants_binary = bool((header.get("parameters") or {}).get("binary_data_output", False))
    for out in header.get("outputs") or []:
        if isinstance(out, dict):
            check_output_name(out.get("name"))
            wants_binary = bool((out.get("parameters") or {}).get("binary_data", wants_binary))
    return queries, wants_binary
