"""The Open Inference Protocol v2 (KServe / Triton): the transport-neutral tensor and metadata codec.

Tensor names are the ONNX model's (``queries`` FP32 [N, F] -> ``trajectories`` FP32 [N, 31, 5], F the model's query
fields: 5, or 6 in the a0 variant), so the stock ``tritonclient`` works unchanged. ``accelerations`` FP32 [N, 31]
(models that have it) and three extra outputs [N] are returned only when a request names them in ``outputs``:
``p_feasible`` and ``kinematic_violation`` (FP32) and ``in_domain`` (BOOL, one byte each in binary form) (SPEC
"Answers a planner can trust"); a request without ``outputs`` gets ``trajectories`` alone.
The REST routes implement the binary tensor data extension: a request whose ``Inference-Header-Content-Length``
header is n carries an n-byte JSON header followed by the binary inputs; outputs asked for with ``binary_data``
come back the same way. The REST routes are in ``transports/rest_v2.py``, the gRPC servicer in
``transports/grpc_v2.py``; both use this codec, which imports no web framework.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, StrictStr, ValidationError

from mp_rbfn import __version__
from mp_rbfn.kernel.contract import ACCELERATIONS_NAME, INPUT_NAME, N_NODES, OUTPUT_NAME, QUERY_FIELDS, STATE_ORDER
from mp_rbfn.kernel.errors import MalformedRequestError, ModelNotFoundError, OutputNotAvailableError, QueryWidthError
from mp_rbfn.service.core.jsonbody import load_json

if TYPE_CHECKING:
    from mp_rbfn.service.core.dataplane import InferenceCore

PLATFORM = "onnxruntime_onnx"
HEADER_LENGTH = "Inference-Header-Content-Length"
EXTRA_OUTPUTS = ("p_feasible", "kinematic_violation", "in_domain")
# Every output a model may have (a model's own: model_outputs).
OUTPUTS = (OUTPUT_NAME, ACCELERATIONS_NAME, *EXTRA_OUTPUTS)
# Each output's protocol datatype and numpy dtype (BOOL travels as one byte per element, as in Triton).
OUTPUT_DATATYPES = {OUTPUT_NAME: "FP32", ACCELERATIONS_NAME: "FP32", "p_feasible": "FP32",
                    "kinematic_violation": "FP32", "in_domain": "BOOL"}  # fmt: skip
_OUTPUT_SHAPES = {OUTPUT_NAME: [-1, N_NODES, len(STATE_ORDER)], ACCELERATIONS_NAME: [-1, N_NODES]}
_OUTPUT_DTYPES: dict[str, np.dtype[Any]] = {"FP32": np.dtype("<f4"), "BOOL": np.dtype(np.bool_)}
_DTYPES: dict[str, np.dtype[Any]] = {"FP32": np.dtype("<f4"), "FP64": np.dtype("<f8"), "FP16": np.dtype("<f2")}


def server_metadata() -> dict[str, Any]:
    return {"name": "mp-rbfn", "version": __version__, "extensions": ["binary_tensor_data"]}


def model_outputs(graph_outputs: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The outputs a request may name for a model whose graph has ``graph_outputs``: those, then the trust fields."""
    return (*graph_outputs, *EXTRA_OUTPUTS)


ModelInterface = tuple[tuple[str, ...], str, tuple[str, ...]]  # query fields, model name, outputs a request may name


def model_interface(core: InferenceCore, name: str, version: int | None) -> ModelInterface:
    """What a request to ``name`` (``version``) is checked against: its query fields and its outputs."""
    interface = core.interface(name, version)
    return tuple(interface["query_fields"]), name, model_outputs(interface["outputs"])


def model_metadata(core: InferenceCore, name: str, version: int | None) -> dict[str, Any]:
    _, served = core.resolve(name, version)
    versions = [str(v) for v in core.versions(name)]
    vehicle = core.vehicle_of(name, version)
    interface = core.interface(name, version)
    fields, graph_outputs = interface["query_fields"], interface["outputs"]
    return {
        "name": name,
        "versions": versions if version is None else [str(served)],
        "platform": PLATFORM,
        "inputs": [{"name": INPUT_NAME, "datatype": "FP32", "shape": [-1, len(fields)]}],
        "outputs": [
            *({"name": n, "datatype": "FP32", "shape": _OUTPUT_SHAPES[n]} for n in graph_outputs
              if n in _OUTPUT_SHAPES),
            *({"name": n, "datatype": OUTPUT_DATATYPES[n], "shape": [-1]} for n in EXTRA_OUTPUTS),
        ],
        # mp-rbfn's own: the vehicle profile the model was trained for (SPEC "Vehicle profiles"), and its query
        # fields, OCP variant and graph outputs (comma-separated: Triton's config parameters are strings)
        "parameters": {
            "vehicle": vehicle.name, **{f"vehicle.{k}": v for k, v in vehicle.numbers().items()},
            "query_fields": ",".join(fields), "ocp_variant": interface["ocp_variant"],
            "outputs": ",".join(graph_outputs),
        },
    }  # fmt: skip


def decode_input(
    name: str,
    datatype: str,
    shape: list[int],
    raw: bytes | None,
    data: Any,
    fields: tuple[str, ...] = QUERY_FIELDS,
    model: str | None = None,
) -> np.ndarray:
    """One input tensor (raw little-endian bytes or JSON ``data``) as float32 [N, F]; names what is wrong. ``fields``:
    the answering ``model``'s query fields (F of them); a tensor of another width is refused naming them."""
    width = len(fields)
    if name != INPUT_NAME:
        raise MalformedRequestError(f"unknown input {name!r}; the model takes one input {INPUT_NAME!r} [N, {width}]")
    dtype = _DTYPES.get(datatype)
    if dtype is None:
        raise MalformedRequestError(f"input {name!r}: datatype {datatype!r} unsupported; send FP32")
    shape = [int(d) for d in shape]
    if len(shape) == 2 and shape[0] >= 1 and shape[1] != width and model is not None:
        raise QueryWidthError(model, fields, shape[1])
    if len(shape) != 2 or shape[1] != width or shape[0] < 1:
        raise MalformedRequestError(f"input {name!r}: shape must be [N, {width}] with N >= 1, got {shape}")
    count = shape[0] * shape[1]
    if raw is not None:
        if len(raw) != count * dtype.itemsize:
            raise MalformedRequestError(
                f"input {name!r}: {len(raw)} bytes do not hold {shape} {datatype} ({count * dtype.itemsize} bytes)"
            )
        values = np.frombuffer(raw, dtype=dtype)
    else:
        values = _numbers(name, data, fields)
        if values.size != count:
            raise MalformedRequestError(f"input {name!r}: {values.size} values do not fill shape {shape}")
    return values.reshape(shape).astype(np.float32, copy=False)


_NUMBER_TYPES = {int, float}


def _numbers(name: str, data: Any, fields: tuple[str, ...] = QUERY_FIELDS) -> np.ndarray:
    """An input's ``data`` as float64 [n]: JSON numbers (flat or nested lists), never a bool or a string, which
    ``np.asarray(data, float)`` turned into 1.0 or parsed. gRPC's typed contents arrive as an array already."""
    if isinstance(data, np.ndarray) and data.dtype.kind == "f":
        return data.reshape(-1).astype(np.float64, copy=False)
    try:
        flat = np.asarray(data, dtype=object).reshape(-1)
    except ValueError:
        raise MalformedRequestError(f"input {name!r}: data must be numbers") from None
    if not set(map(type, flat)) <= _NUMBER_TYPES:
        index, value = next((i, v) for i, v in enumerate(flat) if type(v) not in _NUMBER_TYPES)
        if isinstance(value, list):  # nested rows of different lengths: numpy kept the rows as objects
            raise MalformedRequestError(f"input {name!r}: data must be numbers: rows of different lengths")
        field = f" ({fields[index % len(fields)]} of query {index // len(fields)})"
        shown = orjson.dumps(value).decode() if isinstance(value, bool | str | None) else type(value).__name__
        raise MalformedRequestError(f"input {name!r}: data[{index}]{field} is {shown}, not a number")
    return flat.astype(np.float64)


def check_output_name(name: object, outputs: tuple[str, ...] = OUTPUTS, model: str | None = None) -> str:
    """A requested output must be one the answering model has (``outputs``: ``model_outputs`` of its graph)."""
    if name in outputs:
        return str(name)
    whose = f"model {model}'s outputs" if model else "the outputs"
    if name in OUTPUTS:  # another model's (accelerations of a model published before them)
        raise OutputNotAvailableError(f"model {model} has no output {name!r}; {whose} are {', '.join(outputs)}")
    raise MalformedRequestError(f"unknown output {name!r}; {whose} are {', '.join(outputs)}")


def output_tensors(names: list[str], result: Any) -> list[tuple[str, np.ndarray]]:
    """(name, array) of each requested output of a ``Prediction``, in request order (none: trajectories); each
    array of its output's dtype (``OUTPUT_DATATYPES``)."""
    return [
        (name, np.asarray(getattr(result, name), dtype=_OUTPUT_DTYPES[OUTPUT_DATATYPES[name]]))
        for name in (names or [OUTPUT_NAME])
    ]


def tensor_bytes(array: np.ndarray) -> bytes:
    """An output's raw contents: little-endian FP32, or one byte (0 / 1) per BOOL."""
    return array.tobytes() if array.dtype == np.bool_ else array.astype("<f4", copy=False).tobytes()


def datatype_of(array: np.ndarray) -> str:
    return "BOOL" if array.dtype == np.bool_ else "FP32"


def decimal(text: str | None) -> int | None:
    """A non-negative integer written in ASCII digits only (``str.isdigit`` accepts "²", which ``int`` refuses)."""
    if text is None or not text or not text.isascii() or not text.isdigit():
        return None
    return int(text)


def parse_version(version: str | None) -> int | None:
    if version in (None, ""):
        return None
    number = decimal(version)
    if number is None or number < 1:
        raise ModelNotFoundError(f"version {version!r} is not a positive integer")
    return number


# The request header's structure, checked before anything is read from it (a list where an object belongs,
# a shape of 1.9 or true, a strict of "false": 400 naming the field, never a 500 or a silent coercion).
class _InputParameters(BaseModel):
    model_config = ConfigDict(extra="allow")
    binary_data_size: StrictInt | None = Field(None, ge=0)


class _Input(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: StrictStr
    datatype: StrictStr
    shape: list[StrictInt]
    data: Any = None
    parameters: _InputParameters | None = None


class _OutputParameters(BaseModel):
    model_config = ConfigDict(extra="allow")
    binary_data: StrictBool | None = None


class _Output(BaseModel):
    model_config = ConfigDict(extra="allow")
    name: StrictStr
    parameters: _OutputParameters | None = None


class _RequestParameters(BaseModel):
    model_config = ConfigDict(extra="allow")
    binary_data_output: StrictBool | None = None
    strict: StrictBool | None = None


class _Header(BaseModel):
    model_config = ConfigDict(extra="allow")
    id: StrictStr | None = None
    inputs: list[_Input] = Field(min_length=1)
    outputs: list[_Output] | None = None
    parameters: _RequestParameters | None = None


def _problems(exc: ValidationError) -> str:
    def message(e: Any) -> str:
        return "must be an object" if e["type"] == "model_type" else str(e["msg"])

    parts = [f"{'.'.join(str(p) for p in e['loc']) or 'header'}: {message(e)}" for e in exc.errors()[:5]]
    more = len(exc.errors()) - 5
    return "; ".join(parts) + (f"; and {more} more" if more > 0 else "")


@dataclass(frozen=True)
class InferRequest:
    """A decoded REST inference request: the queries, the outputs asked for ([]: trajectories), whether they go
    back as binary, the ``strict`` parameter (None: the server's default) and the request id to echo."""

    queries: np.ndarray
    outputs: list[str]
    wants_binary: bool
    strict: bool | None
    id: str | None


def split_body(body: bytes, header_length: str | None) -> tuple[dict[str, Any], bytes]:
    if header_length is None:
        json_part, binary = body, b""
    else:
        length = decimal(header_length)
        if length is None or length > len(body):
            raise MalformedRequestError(f"{HEADER_LENGTH} {header_length!r} does not fit a {len(body)}-byte body")
        json_part, binary = body[:length], body[length:]
    header = load_json(json_part, "the inference request header")
    if not isinstance(header, dict) or not isinstance(header.get("inputs"), list) or not header["inputs"]:
        raise MalformedRequestError('the inference request needs "inputs": [{name, shape, datatype, data}]')
    return header, binary


def decode_request(
    header: dict[str, Any],
    binary: bytes,
    fields: tuple[str, ...] = QUERY_FIELDS,
    model: str | None = None,
    outputs: tuple[str, ...] = OUTPUTS,
) -> InferRequest:
    """The request header (``split_body``) checked and decoded, with its binary tensor data, for ``model`` (its query
    ``fields`` and the ``outputs`` a request may name)."""
    try:
        parsed = _Header.model_validate(header)
    except ValidationError as exc:
        raise MalformedRequestError(f"the inference request header: {_problems(exc)}") from None
    if len(parsed.inputs) != 1:
        raise MalformedRequestError(f"the model takes exactly one input ({INPUT_NAME!r}), got {len(parsed.inputs)}")
    spec = parsed.inputs[0]
    size = spec.parameters.binary_data_size if spec.parameters else None
    raw = None
    if size is not None:
        if size != len(binary):
            raise MalformedRequestError(f"binary_data_size {size!r} does not match the {len(binary)} binary bytes")
        raw = binary
    elif "data" not in spec.model_fields_set:
        raise MalformedRequestError(f"input {spec.name!r} has neither data nor binary_data_size")
    queries = decode_input(spec.name, spec.datatype, spec.shape, raw, spec.data, fields, model)
    params = parsed.parameters or _RequestParameters()
    wants_binary = bool(params.binary_data_output)
    names: list[str] = []
    for out in parsed.outputs or []:
        names.append(check_output_name(out.name, outputs, model))
        if out.parameters is not None and out.parameters.binary_data is not None:
            wants_binary = out.parameters.binary_data
    return InferRequest(queries, names, wants_binary, params.strict, parsed.id)


def encode_reply(
    request_id: str | None, model: str, version: int, tensors: list[tuple[str, np.ndarray]], wants_binary: bool
) -> tuple[bytes, int | None]:
    """The inference response body, and the JSON header's length when binary tensor data follow it."""
    reply: dict[str, Any] = {"model_name": model, "model_version": str(version), "outputs": []}
    if request_id is not None:
        reply["id"] = request_id
    raws: list[bytes] = []
    for name, array in tensors:
        tensor: dict[str, Any] = {"name": name, "datatype": datatype_of(array), "shape": list(array.shape)}
        if wants_binary:
            raws.append(tensor_bytes(array))
            tensor["parameters"] = {"binary_data_size": len(raws[-1])}
        else:
            tensor["data"] = array.reshape(-1)
        reply["outputs"].append(tensor)
    if not wants_binary:
        return orjson.dumps(reply, option=orjson.OPT_SERIALIZE_NUMPY), None
    head = orjson.dumps(reply)
    return head + b"".join(raws), len(head)
