"""gRPC transport of the domain API (``mprbfn.v1.MotionPrimitives``): unary Predict and PredictGrid and the
bidirectional PredictStream, converted to ``InferenceCore`` calls; answers written straight in the wire format."""

from __future__ import annotations

import functools
import time

import grpc
import numpy as np

from mp_rbfn.kernel.contract import QUERY_FIELDS, QUERY_FIELDS_A0
from mp_rbfn.kernel.errors import MalformedRequestError, QueryWidthError
from mp_rbfn.service.core.dataplane import OFF_LOOP_ROWS, InferenceCore, Prediction
from mp_rbfn.service.core.geometry import GridSpec, Pose, Range
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.transports.grpc_common import (
    AnswerLimit,
    parse,
    status_of,
    stream_handler,
    unary_handler,
)


# ----------------------------------------------------------------------------------------------
# mprbfn.v1.MotionPrimitives (the domain API)
# ----------------------------------------------------------------------------------------------
class MotionPrimitivesServicer:
    def __init__(self, core: InferenceCore, limit: AnswerLimit) -> None:
        self.core = core
        self.limit = limit

    def handlers(self) -> dict[str, grpc.RpcMethodHandler]:
        return {
            "Predict": unary_handler(mppb.PredictRequest, self.predict),
            "PredictGrid": unary_handler(mppb.GridRequest, self.predict_grid),
            "PredictStream": stream_handler(self.stream_answer, self.core.closing),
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
        version = _version(request.version)
        model = request.model or self.core.settings.default_model
        queries = _queries(request, self.core.query_fields(model, version), model)
        self.limit.check(len(queries))
        return await self.core.predict(
            queries, model=model, version=version, origin=_origin(request),
            strict=request.strict if request.HasField("strict") else None, accelerations=request.accelerations,
            transport="grpc",
        )  # fmt: skip

    async def _predict_grid(self, request: mppb.GridRequest) -> Prediction:
        spec = GridSpec(
            request.v0, request.delta0, _range(request, "xf"), _range(request, "yf"), _range(request, "thetaf"),
            not request.include_out_of_domain, request.a0 if request.HasField("a0") else None,
        )  # fmt: skip
        return await self.core.predict_grid(
            spec, model=request.model or None, version=_version(request.version), origin=_origin(request),
            feasible_only=request.feasible_only, transport="grpc", check_size=self.limit.check_grid,
            accelerations=request.accelerations,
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


def _queries(request: mppb.PredictRequest, fields: tuple[str, ...], model: str) -> np.ndarray:
    """float32 [n, F] from the raw bytes (F: the ``model``'s query ``fields``); ``n`` and the byte count must agree.
    Bytes that hold n queries of another width are QueryWidthError, naming the model's fields."""
    n, size, row = request.n, len(request.queries), 4 * len(fields)
    if (
        n > 0
        and size != n * row
        and size % (4 * n) == 0
        and size // (4 * n) in (len(QUERY_FIELDS), len(QUERY_FIELDS_A0))
    ):
        raise QueryWidthError(model, fields, size // (4 * n))
    if n < 0 or size != n * row:
        raise MalformedRequestError(
            f"n = {n} queries need {max(n, 0) * row} bytes (float32 [n, {len(fields)}] for model {model}: "
            f"{', '.join(fields)}; {row} bytes a query), but queries holds {size} bytes"
        )
    return np.frombuffer(request.queries, dtype="<f4").reshape(n, len(fields))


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
    if result.accelerations is not None:
        arrays.append((_ACCELERATIONS_FIELD, result.accelerations))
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


_TRAJECTORIES_FIELD, _IN_DOMAIN_FIELD, _QUERIES_FIELD, _P_FEASIBLE_FIELD, _VIOLATION_FIELD, _ACCELERATIONS_FIELD = (
    mppb.PredictResponse.DESCRIPTOR.fields_by_name[name].number
    for name in ("trajectories", "in_domain", "queries", "p_feasible", "kinematic_violation", "accelerations")
)
_STREAM_RESULT_FIELD: int = mppb.StreamResponse.DESCRIPTOR.fields_by_name["result"].number


@functools.lru_cache(maxsize=4096)
def _key(number: int, size: int) -> bytes:
    """The key (field number, wire type 2) and the length of a length-delimited field (remembered: an answer has four
    to six, of the few sizes a client's batches have)."""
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
