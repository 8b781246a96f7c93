"""gRPC transport (grpc.aio): the Open Inference Protocol v2 (``inference.GRPCInferenceService``), the domain
API (``mprbfn.v1.MotionPrimitives``), ``grpc.health.v1.Health`` and server reflection, on one port.

The servicers only convert protobuf messages to ``InferenceCore`` calls and back. Every error becomes a
gRPC status in one place, ``status_of``: a domain error carries its code (``MpRbfnError.grpc_code``);
anything else is a bug, logged with its traceback and answered INTERNAL, never a crashed server.

The handlers take the request as raw bytes and parse it themselves: grpc's own deserialization answers
a body that is not a valid message with UNKNOWN, and in a stream would end the stream. Parsed here, it is
INVALID_ARGUMENT naming the message type, and inside a stream one error response.

One answer message carries at most ``--grpc-max-answer-queries`` queries (``AnswerLimit``): grpcio copies each
answer whole into its C core on the event-loop thread, holding the GIL, and every other call (health included)
waits for that copy; a larger batch is refused RESOURCE_EXHAUSTED before inference, naming the limit and the ways
around it (several messages, REST).

Streams answer their requests one at a time, in order: a planner sends one request per replanning step
and waits for it, so nothing is gained by running them concurrently, and the order is the simplest
contract for the client.
"""

from __future__ import annotations

import asyncio
import logging
import time
import weakref
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any, TypeVar

import grpc
import numpy as np
from google.protobuf.message import DecodeError, Message
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection, reflection_pb2

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, QUERY_FIELDS, STATE_ORDER
from mp_rbfn.kernel.errors import (
    BatchTooLargeError,
    MalformedRequestError,
    ModelNotFoundError,
    ModelNotReadyError,
    MpRbfnError,
)
from mp_rbfn.service.core.dataplane import OFF_LOOP_ROWS, InferenceCore, Prediction
from mp_rbfn.service.core.geometry import GridSpec, Pose, Range
from mp_rbfn.service.core.v2 import (
    check_output_name,
    datatype_of,
    decode_input,
    model_metadata,
    output_tensors,
    parse_version,
    server_metadata,
    tensor_bytes,
)
from mp_rbfn.service.grpc_gen._pool import POOL, add_file
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.inference import model_config_pb2 as configpb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.settings import ServeSettings
from mp_rbfn.service.transports.auth import GrpcBearerAuth
from mp_rbfn.service.transports.grpc_limits import GrpcCallLimit

log = logging.getLogger(__name__)

INFERENCE_SERVICE: str = v2pb.DESCRIPTOR.services_by_name["GRPCInferenceService"].full_name
MOTION_SERVICE: str = mppb.DESCRIPTOR.services_by_name["MotionPrimitives"].full_name
HEALTH_SERVICE: str = health.SERVICE_NAME
REFLECTION_SERVICE: str = reflection.SERVICE_NAME
SERVICES = (INFERENCE_SERVICE, MOTION_SERVICE, HEALTH_SERVICE, REFLECTION_SERVICE)

_HEALTH_POLL_S = 0.5  # readiness changes when a model loads or the server drains; a health poll is cheap
_QUERY_BYTES = len(QUERY_FIELDS) * 4

M = TypeVar("M", bound=Message)

# The largest answer per query [bytes], a grid's: trajectory float32 [31, 5], in_domain uint8, p_feasible and
# kinematic_violation float32, the query float32 [5] (649; Predict 629, ModelInfer of every output 629).
ANSWER_BYTES_PER_QUERY = N_NODES * len(STATE_ORDER) * 4 + 1 + 4 + 4 + _QUERY_BYTES
# Beyond the arrays: names, ids, field keys; a request_id is echoed, so a client's huge one is bounded by this.
_ANSWER_SLACK_BYTES = 1 << 20


def max_answer_bytes(settings: ServeSettings) -> int:
    """grpc's ``max_send_message_length``: the largest allowed answer and a little more, nothing larger is sent."""
    return settings.grpc_max_answer_queries * ANSWER_BYTES_PER_QUERY + _ANSWER_SLACK_BYTES


class AnswerLimit:
    """``--grpc-max-answer-queries``: the most queries one answer message carries, checked before inference."""

    def __init__(self, limit: int) -> None:
        self.limit = limit

    def _why(self) -> str:
        return (
            f"the limit is {self.limit} (--grpc-max-answer-queries, MPRBFN_GRPC_MAX_ANSWER_QUERIES: the server "
            "copies each answer whole on its event loop, and every other call waits meanwhile)"
        )

    def check(self, n: int) -> None:
        if n > self.limit:
            raise BatchTooLargeError(
                f"{n} queries in one gRPC answer; {self._why()}. Send at most {self.limit} queries a message "
                "(several Predict calls or PredictStream messages), or use REST (POST /v1/trajectories streams "
                "large answers)"
            )

    def check_grid(self, n: int) -> None:
        if n > self.limit:
            raise BatchTooLargeError(
                f"the grid has {n} points, more than one gRPC answer carries; {self._why()}. Narrow its ranges or "
                "split them over several PredictGrid calls or PredictStream messages, or use REST (POST "
                "/v1/trajectories/grid streams large answers)"
            )


# ----------------------------------------------------------------------------------------------
# Errors and parsing: the one mapping to gRPC status codes
# ----------------------------------------------------------------------------------------------
def status_of(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The gRPC status and message for an exception raised while answering a request."""
    if isinstance(exc, MpRbfnError):
        return grpc.StatusCode[exc.grpc_code], str(exc)
    # Must never happen: every client mistake is a domain error. Log it for the bug report, keep serving.
    log.error("internal error answering a gRPC request", exc_info=exc)
    return grpc.StatusCode.INTERNAL, f"internal server error ({type(exc).__name__}); see the server log"


def parse(message_type: type[M], data: bytes) -> M:
    message = message_type()
    try:
        message.ParseFromString(data)
    except DecodeError:
        raise MalformedRequestError(
            f"the request ({len(data)} bytes) is not a valid {message_type.DESCRIPTOR.full_name} message"
        ) from None
    return message


def _serialize(message: Message | bytes) -> bytes:
    return message if isinstance(message, bytes) else message.SerializeToString()


# Answers from this size on are serialized on a worker thread: a 100 000-query answer is 68 MB, and its copies
# (bytes fields, the serialized message) held the event loop ~100 ms while it served every other call.
_SERIALIZE_OFF_LOOP_BYTES = 1 << 20


async def _serialized(message: Message | bytes) -> Message | bytes:
    if isinstance(message, bytes) or message.ByteSize() < _SERIALIZE_OFF_LOOP_BYTES:
        return message
    return await asyncio.to_thread(message.SerializeToString)


_CONFIG_TYPES = {"FP32": configpb.TYPE_FP32, "BOOL": configpb.TYPE_BOOL}


Unary = Callable[[Any], Awaitable[Message | bytes]]
Answer = Callable[[bytes], Awaitable[Message | bytes]]


def _unary(message_type: type[Message], behavior: Unary) -> grpc.RpcMethodHandler:
    """A unary handler: parse, delegate, and turn any exception into the call's status."""

    async def handle(data: bytes, context: grpc.aio.ServicerContext) -> Message | bytes:
        try:
            return await _serialized(await behavior(parse(message_type, data)))
        except Exception as exc:
            code, message = status_of(exc)
        await context.abort(code, message)
        raise AssertionError("unreachable: abort raises")

    return grpc.unary_unary_rpc_method_handler(handle, response_serializer=_serialize)


def _stream(answer: Answer, closing: asyncio.Event) -> grpc.RpcMethodHandler:
    """A bidirectional handler: one answer per request, in order. ``answer`` turns failures into an error
    message of its protocol, so a bad request never ends the stream. Once ``closing`` is set (the server
    stops) a stream waiting for its next request ends (status OK), so idle planners' streams do not hold the
    shutdown for its whole grace period; a request being answered is finished first."""

    async def handle(
        requests: AsyncIterator[bytes], context: grpc.aio.ServicerContext
    ) -> AsyncIterator[Message | bytes]:
        stop = asyncio.ensure_future(closing.wait())
        it = aiter(requests)
        try:
            while True:
                data = asyncio.ensure_future(anext(it))
                await asyncio.wait((data, stop), return_when=asyncio.FIRST_COMPLETED)
                if not data.done():  # closing while idle
                    data.cancel()
                    return
                try:
                    message = data.result()
                except StopAsyncIteration:
                    return
                yield await _serialized(await answer(message))
        finally:
            stop.cancel()

    return grpc.stream_stream_rpc_method_handler(handle, response_serializer=_serialize)


# ----------------------------------------------------------------------------------------------
# inference.GRPCInferenceService (KServe v2 / Triton)
# ----------------------------------------------------------------------------------------------
class InferenceServicer:
    def __init__(self, core: InferenceCore, limit: AnswerLimit) -> None:
        self.core = core
        self.limit = limit

    def handlers(self) -> dict[str, grpc.RpcMethodHandler]:
        return {
            "ServerLive": _unary(v2pb.ServerLiveRequest, self.server_live),
            "ServerReady": _unary(v2pb.ServerReadyRequest, self.server_ready),
            "ModelReady": _unary(v2pb.ModelReadyRequest, self.model_ready),
            "ServerMetadata": _unary(v2pb.ServerMetadataRequest, self.server_metadata),
            "ModelMetadata": _unary(v2pb.ModelMetadataRequest, self.model_metadata),
            "ModelConfig": _unary(v2pb.ModelConfigRequest, self.model_config),
            "ModelInfer": _unary(v2pb.ModelInferRequest, self.model_infer),
            "ModelStreamInfer": _stream(self.stream_answer, self.core.closing),
        }

    async def server_live(self, request: v2pb.ServerLiveRequest) -> v2pb.ServerLiveResponse:
        return v2pb.ServerLiveResponse(live=True)

    async def server_ready(self, request: v2pb.ServerReadyRequest) -> v2pb.ServerReadyResponse:
        return v2pb.ServerReadyResponse(ready=self.core.ready)

    async def model_ready(self, request: v2pb.ModelReadyRequest) -> v2pb.ModelReadyResponse:
        # Triton answers an unknown model with ready = false, not an error (tritonclient relies on it).
        try:
            self.core.resolve(request.name, parse_version(request.version))
        except (ModelNotFoundError, ModelNotReadyError):
            return v2pb.ModelReadyResponse(ready=False)
        return v2pb.ModelReadyResponse(ready=True)

    async def server_metadata(self, request: v2pb.ServerMetadataRequest) -> v2pb.ServerMetadataResponse:
        return v2pb.ServerMetadataResponse(**server_metadata())

    async def model_metadata(self, request: v2pb.ModelMetadataRequest) -> v2pb.ModelMetadataResponse:
        meta = model_metadata(self.core, request.name, parse_version(request.version))
        tensor = v2pb.ModelMetadataResponse.TensorMetadata
        return v2pb.ModelMetadataResponse(
            name=meta["name"], versions=meta["versions"], platform=meta["platform"],
            inputs=[tensor(**t) for t in meta["inputs"]], outputs=[tensor(**t) for t in meta["outputs"]],
        )  # fmt: skip

    async def model_config(self, request: v2pb.ModelConfigRequest) -> v2pb.ModelConfigResponse:
        """A minimal configuration: enough for clients that read the tensor names, types and dims."""
        meta = model_metadata(self.core, request.name, parse_version(request.version))
        (inp,), outs = meta["inputs"], meta["outputs"]
        config = configpb.ModelConfig(
            name=meta["name"], platform=meta["platform"], backend="onnxruntime", max_batch_size=0,
            input=[configpb.ModelInput(name=inp["name"], data_type=configpb.TYPE_FP32, dims=inp["shape"])],
            output=[configpb.ModelOutput(name=o["name"], data_type=_CONFIG_TYPES[o["datatype"]], dims=o["shape"])
                    for o in outs],
            # the vehicle profile (the REST metadata's "parameters"): Triton's config parameters are strings
            parameters={k: configpb.ModelParameter(string_value=str(v)) for k, v in meta["parameters"].items()},
        )  # fmt: skip
        return v2pb.ModelConfigResponse(config=config)

    async def model_infer(self, request: v2pb.ModelInferRequest) -> v2pb.ModelInferResponse:
        version = parse_version(request.model_version)
        self.core.resolve(request.model_name, version)  # an unknown model is NOT_FOUND whatever the body
        queries = _infer_queries(request)
        self.limit.check(len(queries))
        names = [check_output_name(output.name) for output in request.outputs]
        result = await self.core.predict(
            queries, model=request.model_name, version=version, strict=_strict(request), transport="grpc-v2"
        )
        tensors = output_tensors(names, result)
        meta = v2pb.ModelInferResponse.InferOutputTensor
        return v2pb.ModelInferResponse(
            model_name=result.model, model_version=str(result.version), id=request.id,
            outputs=[meta(name=name, datatype=datatype_of(array), shape=array.shape) for name, array in tensors],
            raw_output_contents=[tensor_bytes(array) for _, array in tensors],
        )  # fmt: skip

    async def stream_answer(self, data: bytes) -> v2pb.ModelStreamInferResponse:
        """As Triton does: a failed request is a response with ``error_message``; the stream stays open."""
        request_id = ""
        try:
            request = parse(v2pb.ModelInferRequest, data)
            request_id = request.id
            return v2pb.ModelStreamInferResponse(infer_response=await self.model_infer(request))
        except Exception as exc:
            _, message = status_of(exc)
        # The id is not read by tritonclient on errors, but lets other clients match the error to its request.
        return v2pb.ModelStreamInferResponse(
            error_message=message, infer_response=v2pb.ModelInferResponse(id=request_id)
        )


def _infer_queries(request: v2pb.ModelInferRequest) -> np.ndarray:
    """The one input tensor, from ``raw_input_contents`` or the typed ``contents``, as float32 [N, 5]."""
    if len(request.inputs) != 1:
        raise MalformedRequestError(f"the model takes exactly one input ({INPUT_NAME!r}), got {len(request.inputs)}")
    tensor = request.inputs[0]
    raw: bytes | None = None
    data: Any = None
    if request.raw_input_contents:
        if len(request.raw_input_contents) != 1:
            raise MalformedRequestError(
                f"raw_input_contents holds {len(request.raw_input_contents)} buffers for 1 input"
            )
        raw = request.raw_input_contents[0]
    else:
        contents = tensor.contents.fp64_contents if tensor.datatype == "FP64" else tensor.contents.fp32_contents
        data = np.asarray(contents, dtype=np.float64)
    return decode_input(tensor.name, tensor.datatype, list(tensor.shape), raw, data)


def _strict(request: v2pb.ModelInferRequest) -> bool | None:
    """The optional ``strict`` request parameter (bool): reject queries outside the training domain."""
    if "strict" not in request.parameters:
        return None
    param = request.parameters["strict"]
    if param.WhichOneof("parameter_choice") != "bool_param":
        raise MalformedRequestError("parameter 'strict' must be a bool")
    return bool(param.bool_param)


# ----------------------------------------------------------------------------------------------
# mprbfn.v1.MotionPrimitives (the domain API)
# ----------------------------------------------------------------------------------------------
class MotionPrimitivesServicer:
    def __init__(self, core: InferenceCore, limit: AnswerLimit) -> None:
        self.core = core
        self.limit = limit

    def handlers(self) -> dict[str, grpc.RpcMethodHandler]:
        return {
            "Predict": _unary(mppb.PredictRequest, self.predict),
            "PredictGrid": _unary(mppb.GridRequest, self.predict_grid),
            "PredictStream": _stream(self.stream_answer, self.core.closing),
        }

    async def predict(self, request: mppb.PredictRequest) -> bytes:
        """The serialized ``PredictResponse``."""
        result = await self._predict(request)
        return await _encoded(self.core, result, request.request_id, with_queries=False)

    async def predict_grid(self, request: mppb.GridRequest) -> bytes:
        """The serialized ``PredictResponse``."""
        result = await self._predict_grid(request)
        return await _encoded(self.core, result, request.request_id, with_queries=True)

    async def _predict(self, request: mppb.PredictRequest) -> Prediction:
        queries = _queries(request)
        self.limit.check(len(queries))
        return await self.core.predict(
            queries, model=request.model or None, version=_version(request.version),
            origin=_origin(request), strict=request.strict if request.HasField("strict") else None, transport="grpc",
        )  # fmt: skip

    async def _predict_grid(self, request: mppb.GridRequest) -> Prediction:
        spec = GridSpec(
            request.v0, request.delta0, _range(request, "xf"), _range(request, "yf"), _range(request, "thetaf"),
            not request.include_out_of_domain,
        )  # fmt: skip
        return await self.core.predict_grid(
            spec, model=request.model or None, version=_version(request.version), origin=_origin(request),
            feasible_only=request.feasible_only, transport="grpc", check_size=self.limit.check_grid,
        )  # fmt: skip

    async def stream_answer(self, data: bytes) -> mppb.StreamResponse | bytes:
        """The serialized ``StreamResponse`` of an answer (with the server's own time for it, ``server_time_s``), or
        one with the error of a failed request."""
        started = time.perf_counter()
        request_id = ""
        try:
            request = parse(mppb.StreamRequest, data)
            kind = request.WhichOneof("kind")
            if kind == "predict":
                request_id = request.predict.request_id
                result = await self._predict(request.predict)
                return await _encoded(self.core, result, request_id, False, stream_id=request_id, started=started)
            if kind == "grid":
                request_id = request.grid.request_id
                result = await self._predict_grid(request.grid)
                return await _encoded(self.core, result, request_id, True, stream_id=request_id, started=started)
            raise MalformedRequestError("a StreamRequest must set one of predict or grid")
        except Exception as exc:
            code, message = status_of(exc)
        error = mppb.Error(code=code.value[0], message=message)
        return mppb.StreamResponse(error=error, request_id=request_id)


def _queries(request: mppb.PredictRequest) -> np.ndarray:
    """float32 [n, 5] from the raw bytes; ``n`` and the byte count must agree."""
    n, size = request.n, len(request.queries)
    if n < 0 or size != n * _QUERY_BYTES:
        raise MalformedRequestError(
            f"n = {n} queries need {max(n, 0) * _QUERY_BYTES} bytes (float32 [n, 5], {_QUERY_BYTES} bytes a query), "
            f"but queries holds {size} bytes"
        )
    return np.frombuffer(request.queries, dtype="<f4").reshape(n, len(QUERY_FIELDS))


def _version(version: int) -> int | None:
    if version < 0:
        raise MalformedRequestError(f"version must be a positive integer or 0 (the newest), got {version}")
    return version or None


def _origin(request: mppb.PredictRequest | mppb.GridRequest) -> Pose | None:
    if not request.HasField("origin"):
        return None
    pose = request.origin
    return Pose(pose.x, pose.y, pose.theta)  # checks its range (finite, not overflowing float32)


def _range(request: mppb.GridRequest, field: str) -> Range | None:
    if not request.HasField(field):
        return None  # unset: the paper's sampling grid
    r = getattr(request, field)
    return Range(r.min, r.max, r.step)


async def _encoded(
    core: InferenceCore,
    result: Prediction,
    request_id: str,
    with_queries: bool,
    stream_id: str | None = None,
    started: float | None = None,
) -> bytes:
    """``encode_prediction``, on a codec thread for large answers (the copy of the arrays into the message)."""
    if len(result.trajectories) < OFF_LOOP_ROWS:
        return encode_prediction(result, request_id, with_queries, stream_id, started)
    return await core.off_loop(encode_prediction, result, request_id, with_queries, stream_id, started)


def encode_prediction(
    result: Prediction, request_id: str, with_queries: bool, stream_id: str | None = None, started: float | None = None
) -> bytes:
    """The serialized ``PredictResponse`` of ``result`` (with ``stream_id``: the ``StreamResponse`` holding it, its
    ``server_time_s`` the time since ``started``, a ``time.perf_counter()`` value, when given).

    Written directly in the protobuf wire format: the scalar fields serialized by the message class, each array's
    little-endian bytes appended as its length-delimited field (fields may come in any order), all joined once,
    so the arrays are copied once instead of three times (``tobytes``, into the message, ``SerializeToString``).
    """
    info = result.feasibility
    head = mppb.PredictResponse(
        model=result.model, version=result.version, n=len(result.trajectories), request_id=request_id,
        feasibility_model=info.model if info else "", feasibility_version=info.version if info else 0,
        feasibility_threshold=info.threshold if info else 0.0,
        dropped_infeasible=result.dropped.get("p_feasible", 0),
        dropped_kinematic=result.dropped.get("kinematic_violation", 0), empty_reason=result.empty_reason or "",
    )  # fmt: skip
    arrays: list[tuple[int, np.ndarray]] = [
        (_TRAJECTORIES_FIELD, result.trajectories), (_IN_DOMAIN_FIELD, result.in_domain.astype(np.uint8, copy=False)),
        (_P_FEASIBLE_FIELD, result.p_feasible), (_VIOLATION_FIELD, result.kinematic_violation),
    ]  # fmt: skip
    if with_queries:
        arrays.append((_QUERIES_FIELD, result.queries))
    parts: list[bytes | memoryview] = [head.SerializeToString()]
    for number, array in arrays:
        data = _le_bytes(array)
        if data.nbytes:  # proto3 leaves empty bytes fields out
            parts += [_key(number, data.nbytes), data]
    if stream_id is None:
        return b"".join(parts)
    size = sum(len(p) if isinstance(p, bytes) else p.nbytes for p in parts)
    spent = time.perf_counter() - started if started is not None else 0.0
    tail = mppb.StreamResponse(request_id=stream_id, server_time_s=spent).SerializeToString()
    return b"".join([_key(_STREAM_RESULT_FIELD, size), *parts, tail])


_TRAJECTORIES_FIELD, _IN_DOMAIN_FIELD, _QUERIES_FIELD, _P_FEASIBLE_FIELD, _VIOLATION_FIELD = (
    mppb.PredictResponse.DESCRIPTOR.fields_by_name[name].number
    for name in ("trajectories", "in_domain", "queries", "p_feasible", "kinematic_violation")
)
_STREAM_RESULT_FIELD: int = mppb.StreamResponse.DESCRIPTOR.fields_by_name["result"].number


def _key(number: int, size: int) -> bytes:
    """The key (field number, wire type 2) and the length of a length-delimited field."""
    return _varint(number << 3 | 2) + _varint(size)


def _varint(value: int) -> bytes:
    out = bytearray()
    while value > 0x7F:
        out.append(value & 0x7F | 0x80)
        value >>= 7
    out.append(value)
    return bytes(out)


def _le_bytes(array: np.ndarray) -> memoryview:
    """The array's little-endian bytes, C order, without a copy when it is already so (the served arrays are)."""
    dtype = array.dtype.newbyteorder("<") if array.dtype.itemsize > 1 else array.dtype
    return np.ascontiguousarray(array, dtype=dtype).reshape(-1).view(np.uint8).data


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


def _parameter(value: str | float) -> v2pb.InferParameter:
    """A metadata parameter as the OIP's typed value: strings as string_param, numbers as double_param."""
    return (
        v2pb.InferParameter(string_param=value) if isinstance(value, str) else v2pb.InferParameter(double_param=value)
    )
