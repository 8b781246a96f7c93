"""The gRPC client of the domain API (``mprbfn.v1.MotionPrimitives``), returning numpy arrays.

``with GrpcClient("localhost:50051") as c: c.predict(q).trajectories`` for one-off requests, and for a
planner that replans in a loop, one long-lived bidirectional stream::

    with GrpcClient(target) as client, client.stream() as stream:
        for step in ...:
            candidates = stream.grid(v0, delta0)

An error answer raises ``ServiceError(code_name, message)`` (e.g. ``"INVALID_ARGUMENT"``); on a stream it
leaves the stream usable for the next request. Queries take every form ``RestClient`` takes (``[N, F]`` of the
model's query fields, one flat query ``[F]``, mappings with named fields), checked against the model's fields (read
once from its ModelConfig; for an unnamed model, the default's, once an answer named it); answers are the same
``Trajectories``, with ``p_feasible``, ``kinematic_violation``, for grids ``dropped`` and, asked for,
``accelerations``.

``predict`` sends a batch of more than ``max_answer_queries`` (the server's ``--grpc-max-answer-queries``, default
8 192) as several requests of at most that many queries, each pinned to the version that answered the first, and
joins the answers: the caller sees one answer. A grid's size is known only to the server, so a grid is sent whole;
refused for the cap, it is sent again as one request per ``xf`` value (xf is the grid's slowest axis, so the joined
answer holds the same points in the same order) and joined the same way.
"""

from __future__ import annotations

import dataclasses
import itertools
import queue
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from mp_rbfn.kernel.contract import HORIZON_S, N_NODES, QUERY_FIELDS, STATE_ORDER, SamplingGrid
from mp_rbfn.kernel.vehicle import DOMAIN_V_MAX_M_S, VehicleProfile, from_dict
from mp_rbfn.service.clients.rest_client import (
    ServiceError,
    Trajectories,
    as_queries,
    check_finite,
    check_model_width,
)
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2_grpc as v2grpc
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

Triple = tuple[float, float, float]
DEFAULT_MAX_MESSAGE_BYTES = 64 * 1024 * 1024  # the server's default receive limit (max_body_mb)
# The server's default --grpc-max-answer-queries (ServeSettings; a test holds them equal): the most queries one
# answer carries. Not imported from the settings, which would pull pydantic-settings into every client.
DEFAULT_MAX_ANSWER_QUERIES = 8192
_CODE_NAMES = {code.value[0]: code.name for code in grpc.StatusCode}
_MAX_GRID_PIECES = 1024  # a grid refused for the answer cap is split per xf value only up to this many values


def channel_options(max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES) -> list[tuple[str, int]]:
    """The server's limits mirrored: send what it receives at most, receive any size (large answers)."""
    return [("grpc.max_send_message_length", max_message_bytes), ("grpc.max_receive_message_length", -1)]


def open_channel(
    target: str, options: list[tuple[str, int]], root_cert: str | Path | None = None, tls: bool = False
) -> grpc.Channel:
    """A channel to ``target``: TLS trusting ``root_cert`` (a PEM file) or, with ``tls``, the system's CAs;
    else plaintext."""
    if root_cert is None and not tls:
        return grpc.insecure_channel(target, options=options)
    roots = Path(root_cert).read_bytes() if root_cert is not None else None
    return grpc.secure_channel(target, grpc.ssl_channel_credentials(root_certificates=roots), options=options)


def auth_metadata(token: str | None) -> tuple[tuple[str, str], ...] | None:
    """The call metadata that carries a bearer token (None without one)."""
    return (("authorization", f"Bearer {token}"),) if token else None


# ----------------------------------------------------------------------------------------------
# Messages
# ----------------------------------------------------------------------------------------------
def _pose(origin: Triple | None) -> mppb.Pose | None:
    return None if origin is None else mppb.Pose(x=origin[0], y=origin[1], theta=origin[2])


def _range(r: Triple | None) -> mppb.Range | None:
    return None if r is None else mppb.Range(min=r[0], max=r[1], step=r[2])


def predict_request(
    queries: Any,
    model: str | None = None,
    version: int | None = None,
    origin: Triple | None = None,
    strict: bool | None = None,
    request_id: str = "",
    accelerations: bool = False,
) -> mppb.PredictRequest:
    q = as_queries(queries)
    check_finite(origin=origin)
    request = mppb.PredictRequest(
        model=model or "", version=version or 0, queries=q.tobytes(), n=q.shape[0] if q.ndim else 0,
        origin=_pose(origin), request_id=request_id, accelerations=accelerations,
    )  # fmt: skip
    if strict is not None:  # unset: the server's default
        request.strict = strict
    return request


def grid_request(
    v0: float,
    delta0: float = 0.0,
    xf: Triple | None = None,
    yf: Triple | None = None,
    thetaf: Triple | None = None,
    in_domain_only: bool = True,
    model: str | None = None,
    version: int | None = None,
    origin: Triple | None = None,
    request_id: str = "",
    feasible_only: bool = False,
    a0: float | None = None,
    accelerations: bool = False,
) -> mppb.GridRequest:
    check_finite(v0=v0, delta0=delta0, a0=a0, xf=xf, yf=yf, thetaf=thetaf, origin=origin)
    return mppb.GridRequest(
        model=model or "", version=version or 0, v0=v0, delta0=delta0, xf=_range(xf), yf=_range(yf),
        thetaf=_range(thetaf), include_out_of_domain=not in_domain_only, origin=_pose(origin), request_id=request_id,
        feasible_only=feasible_only, a0=a0, accelerations=accelerations,
    )  # fmt: skip


def trajectories_of(response: mppb.PredictResponse, with_queries: bool) -> Trajectories:
    n = int(response.n)
    trajectories = np.frombuffer(response.trajectories, dtype="<f4").reshape(n, N_NODES, len(STATE_ORDER))
    in_domain = np.frombuffer(response.in_domain, dtype=np.uint8).astype(bool)
    width = len(response.queries) // (4 * n) if n else len(QUERY_FIELDS)  # the model's query fields
    queries = np.frombuffer(response.queries, dtype="<f4").reshape(n, width) if with_queries else None
    accelerations = np.frombuffer(response.accelerations, "<f4").reshape(n, N_NODES) if response.accelerations else None
    # Absent (an older server): NaN p_feasible, no violations; present and empty when n = 0.
    p_feasible = (
        np.frombuffer(response.p_feasible, "<f4") if response.p_feasible or not n else np.full(n, np.nan, "<f4")
    )
    violation = np.frombuffer(response.kinematic_violation, "<f4") if response.kinematic_violation or not n else None
    feasibility = None
    if response.feasibility_model:
        feasibility = (response.feasibility_model, int(response.feasibility_version), response.feasibility_threshold)
    dropped = None
    if with_queries:
        dropped = {
            "p_feasible": int(response.dropped_infeasible),
            "kinematic_violation": int(response.dropped_kinematic),
        }
    return Trajectories(response.model, int(response.version), trajectories, in_domain, queries, p_feasible,
                        violation, feasibility, dropped, response.empty_reason or None,
                        accelerations=accelerations)  # fmt: skip


def _error(exc: grpc.RpcError) -> ServiceError:
    return ServiceError(exc.code().name, exc.details() or "")


def in_pieces(
    queries: Any,
    limit: int,
    version: int | None,
    send: Callable[[np.ndarray, int | None], Trajectories],
    known: Callable[[], tuple[str, tuple[str, ...]] | None] | None = None,
) -> Trajectories:
    """``send(queries, version)`` of at most ``limit`` queries at a time, answers joined in order. Every piece
    after the first is pinned to the version that answered the first (a promotion meanwhile must not mix
    versions in one answer). An error names the piece, since the server counts queries within it. ``known``: the
    model's (name, query fields) (asked once the checks that need no model passed), checked before anything is sent."""
    q = as_queries(queries)
    if q.ndim == 2 and known is not None:
        check_model_width(q, known())
    if q.ndim != 2 or len(q) <= limit:
        return send(q, version)  # one request; other shapes go to the server, which names the problem
    answers: list[Trajectories] = []
    for start in range(0, len(q), limit):
        try:
            answer = send(q[start : start + limit], version)
        except ServiceError as exc:
            raise ServiceError(
                exc.status, f"{exc.message} (in the request of queries {start}..{min(start + limit, len(q)) - 1}: "
                f"the batch of {len(q)} went as requests of at most {limit}, the server's gRPC answer cap)",
            ) from None  # fmt: skip
        version = answer.version
        answers.append(answer)
    return _joined(answers)


def grid_in_pieces(request: mppb.GridRequest, send: Callable[[mppb.GridRequest], Trajectories]) -> Trajectories:
    """``send(request)``; refused for the server's answer cap, the same grid as one request per xf value (each
    pinned to the version that answered the first), answers joined in order (a piece whose points all lie outside
    the domain answers none)."""
    try:
        return send(request)
    except ServiceError as exc:
        pieces = _grid_pieces(request) if _over_answer_cap(exc) else []
        if not 2 <= len(pieces) <= _MAX_GRID_PIECES:
            raise
    answers: list[Trajectories] = []
    version = request.version
    for piece in pieces:
        piece.version = version
        try:
            answers.append(send(piece))
        except ServiceError as exc:
            raise ServiceError(
                exc.status, f"{exc.message} (in the request of xf = {piece.xf.min}: over the server's gRPC answer cap, "
                f"the grid went as one request per xf value)",
            ) from None  # fmt: skip
        version = answers[-1].version
    return _joined(answers, grid=True)


def _over_answer_cap(exc: ServiceError) -> bool:
    """The server's refusal of a grid for --grpc-max-answer-queries (transports/grpc_server.py, AnswerLimit)."""
    return exc.status == "RESOURCE_EXHAUSTED" and "--grpc-max-answer-queries" in exc.message


def _grid_pieces(request: mppb.GridRequest) -> list[mppb.GridRequest]:
    """``request`` once per xf value. Each value is computed as the server computes the whole range's
    (``min + step * i`` in float64, geometry.Range.values), so every piece holds exactly its points."""
    if request.HasField("xf"):
        lo, hi, step = request.xf.min, request.xf.max, request.xf.step
    else:  # the server's default: 0 .. r_max(v0) of the model's vehicle in the sampling grid's xf step
        # (geometry.GridSpec.queries). The client does not know that vehicle: no vehicle gets farther than v_max T,
        # so pieces up to there hold every point the server could keep (the ones beyond its r_max are skipped).
        lo, step = 0.0, SamplingGrid().xf_step
        hi = DOMAIN_V_MAX_M_S * HORIZON_S if np.isfinite(request.v0) else 0.0
    steps = (hi - lo) / step if step > 0 else float("nan")
    if not np.isfinite(steps) or not 0 <= steps < _MAX_GRID_PIECES:
        return []
    pieces = []
    for i in range(int(np.floor(steps + 1e-9)) + 1):  # geometry.Range.count
        piece = mppb.GridRequest()
        piece.CopyFrom(request)
        x = lo + step * i
        piece.xf.CopyFrom(mppb.Range(min=x, max=x, step=step))
        pieces.append(piece)
    return pieces


def _joined(answers: list[Trajectories], grid: bool = False) -> Trajectories:
    first = answers[0]

    def cat(arrays: list[np.ndarray | None]) -> np.ndarray | None:
        if any(a is None for a in arrays):
            return None
        full = [a for a in arrays if a is not None and len(a)] or [a for a in arrays if a is not None][:1]
        return np.concatenate(full)  # empty pieces left out: an empty answer does not say its queries' width

    trajectories = np.concatenate([a.trajectories for a in answers])
    in_domain = np.concatenate([a.in_domain for a in answers])
    dropped = None
    if grid:
        dropped = {reason: sum((a.dropped or {}).get(reason, 0) for a in answers)
                   for reason in ("p_feasible", "kinematic_violation")}  # fmt: skip
    empty_reason = None
    if grid and not len(trajectories):  # every piece empty: the first one's reason (feasible_only dropped them all)
        empty_reason = next((a.empty_reason for a in answers if a.empty_reason), None)
    spent = [a.server_s for a in answers]
    server_s = None if any(t is None for t in spent) else sum(t for t in spent if t is not None)
    return Trajectories(first.model, first.version, trajectories, in_domain,
                        cat([a.queries for a in answers]) if grid else None,
                        cat([a.p_feasible for a in answers]), cat([a.kinematic_violation for a in answers]),
                        first.feasibility, dropped, empty_reason, server_s,
                        _accelerations(answers))  # fmt: skip


def _accelerations(answers: list[Trajectories]) -> np.ndarray | None:
    """The pieces' accelerations joined, where asked (an empty piece carries none: proto3 leaves empty bytes out)."""
    if all(a.accelerations is None for a in answers):
        return None
    empty = np.zeros((0, N_NODES), "<f4")
    return np.concatenate([a.accelerations if a.accelerations is not None else empty for a in answers])


class ModelFields:
    """Each model's query fields, read once from its Open Inference Protocol ModelConfig (parameter
    ``query_fields``); the default model's (a request naming none) once an answer has named it."""

    def __init__(self, config: Callable[[str], dict[str, str]]) -> None:
        self._config = config
        self._known: dict[str | None, tuple[str, tuple[str, ...]] | None] = {}

    def get(self, model: str | None) -> tuple[str, tuple[str, ...]] | None:
        """(name, query fields) of ``model``; None where not known (the server checks the width then)."""
        if model is None:
            return self._known.get(None)
        if model not in self._known:
            try:
                fields = self._config(model).get("query_fields")
            except ServiceError as exc:  # the request itself gets the server's answer (NOT_FOUND naming the models)
                if exc.status == "UNIMPLEMENTED":  # a server without the inference service: the server checks
                    self._known[model] = None
                return None
            self._known[model] = (model, tuple(fields.split(","))) if fields else None
        return self._known[model]

    def answered(self, model: str | None, answer: Trajectories) -> Trajectories:
        """Note the default model's name from an answer to a request that named none."""
        if model is None and None not in self._known:
            self._known[None] = self.get(answer.model)
        return answer


# ----------------------------------------------------------------------------------------------
# The client
# ----------------------------------------------------------------------------------------------
def vehicle_of_parameters(params: dict[str, str], name: str) -> VehicleProfile:
    """The vehicle profile in a model's configuration ``parameters`` (``GrpcClient.config_parameters``):
    ``vehicle`` and ``vehicle.<field>``, Triton's string values."""
    if "vehicle" not in params:
        raise ServiceError("UNKNOWN", f"the configuration of model {name!r} names no vehicle (a server before "
                           "vehicle profiles)")  # fmt: skip
    numbers = {k.removeprefix("vehicle."): float(v) for k, v in params.items() if k.startswith("vehicle.")}
    return from_dict({"name": params["vehicle"], **numbers}, f"ModelConfig {name}")


class GrpcClient:
    """The domain API (``mprbfn.v1.MotionPrimitives``) over one channel, numpy in and out.

    ``target``: HOST:PORT; ``timeout_s``: the deadline of each unary call; ``max_message_bytes``: the largest
    request sent (the server's --max-body-mb); ``token``: the bearer token of a server started with one (sent
    as ``authorization`` metadata on every call); ``root_cert``: a PEM file of the CA (or the self-signed
    certificate) to trust: the channel uses TLS; ``tls``: TLS with the system's CAs; ``max_answer_queries``: the
    server's ``--grpc-max-answer-queries`` (``predict`` splits larger batches). For a planner that replans in
    a loop, ``stream()`` opens one long-lived bidirectional stream (the lowest latency per step; see
    ``docs/planner-guide.md``).

    >>> with GrpcClient("localhost:50051") as c:
    ...     r = c.predict([10, 0, 30, 2, 0.16])            # one flat query, or [N, 5], or dicts
    ...     with c.stream() as s:
    ...         fan = s.grid(15.0, 0.02, feasible_only=True, origin=(100.0, -3.5, 0.1))
    """

    def __init__(
        self,
        target: str = "localhost:50051",
        timeout_s: float = 30.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        token: str | None = None,
        root_cert: str | Path | None = None,
        tls: bool = False,
        max_answer_queries: int = DEFAULT_MAX_ANSWER_QUERIES,
    ) -> None:
        if max_answer_queries < 1:
            raise ValueError(f"max_answer_queries must be >= 1, got {max_answer_queries}")
        self._channel = open_channel(target, channel_options(max_message_bytes), root_cert, tls)
        self._stub = mpgrpc.MotionPrimitivesStub(self._channel)
        self.timeout_s = timeout_s
        self.max_answer_queries = max_answer_queries
        self._metadata = auth_metadata(token)
        self.fields = ModelFields(self.config_parameters)

    def __enter__(self) -> GrpcClient:
        return self

    def config_parameters(self, name: str) -> dict[str, str]:
        """The ``parameters`` of a model's Open Inference Protocol configuration (Triton's string values)."""
        stub = v2grpc.GRPCInferenceServiceStub(self._channel)
        try:
            answer = stub.ModelConfig(v2pb.ModelConfigRequest(name=name), timeout=self.timeout_s,
                                      metadata=self._metadata)  # fmt: skip
        except grpc.RpcError as exc:
            raise _error(exc) from None
        return {k: v.string_value for k, v in answer.config.parameters.items()}

    def query_fields(self, model: str) -> tuple[str, ...] | None:
        """The query fields of ``model`` (its ModelConfig's ``query_fields``; None from a server that does not say)."""
        known = self.fields.get(model)
        return known[1] if known else None

    def vehicle(self, name: str = "mp-rbfn") -> VehicleProfile:
        """The vehicle profile a model answers for, from its Open Inference Protocol model configuration
        (``parameters``: ``vehicle`` and ``vehicle.<field>``, Triton's string values)."""
        return vehicle_of_parameters(self.config_parameters(name), name)

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._channel.close()

    def predict(
        self,
        queries: Any,
        model: str | None = None,
        version: int | None = None,
        origin: Triple | None = None,
        strict: bool | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """Trajectories for ``queries``; the arguments are ``RestClient.predict``'s. A batch of more than
        ``max_answer_queries`` goes as several calls (``in_pieces``), each within ``timeout_s``."""

        def send(q: np.ndarray, pinned: int | None) -> Trajectories:
            request = predict_request(q, model, pinned, origin, strict, accelerations=accelerations)
            try:
                answer = self._stub.Predict(request, timeout=self.timeout_s, metadata=self._metadata)
            except grpc.RpcError as exc:
                raise _error(exc) from None
            return trajectories_of(answer, with_queries=False)

        answer = in_pieces(queries, self.max_answer_queries, version, send, lambda: self.fields.get(model))
        return self.fields.answered(model, answer)

    def grid(
        self,
        v0: float,
        delta0: float = 0.0,
        xf: Triple | None = None,
        yf: Triple | None = None,
        thetaf: Triple | None = None,
        in_domain_only: bool = True,
        model: str | None = None,
        version: int | None = None,
        origin: Triple | None = None,
        feasible_only: bool = False,
        a0: float | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """The candidate grid at (v0, delta0[, a0]); the arguments are ``RestClient.grid``'s. Over the server's answer
        cap it goes as one call per xf value (``grid_in_pieces``), each within ``timeout_s``."""

        def send(request: mppb.GridRequest) -> Trajectories:
            try:
                answer = self._stub.PredictGrid(request, timeout=self.timeout_s, metadata=self._metadata)
            except grpc.RpcError as exc:
                raise _error(exc) from None
            return trajectories_of(answer, with_queries=True)

        request = grid_request(v0, delta0, xf, yf, thetaf, in_domain_only, model, version, origin, "", feasible_only,
                               a0, accelerations)  # fmt: skip
        return grid_in_pieces(request, send)

    def stream(self, timeout_s: float | None = None) -> PredictStream:
        """A streaming session (a context manager); ``timeout_s`` bounds the whole stream (default: none)."""
        return PredictStream(self._stub, timeout_s, self._metadata, self.max_answer_queries, self.fields)


class PredictStream:
    """One open ``PredictStream`` call: each ``predict`` / ``grid`` sends one request and waits for its answer.

    One request is outstanding at a time (the methods block), so answers arrive in request order; the
    request_id of each answer is still checked. ``predict`` of more than ``max_answer_queries`` queries sends them
    as several messages and joins the answers (``in_pieces``). Not thread-safe: one session per thread.
    """

    def __init__(
        self,
        stub: mpgrpc.MotionPrimitivesStub,
        timeout_s: float | None = None,
        metadata: tuple[tuple[str, str], ...] | None = None,
        max_answer_queries: int = DEFAULT_MAX_ANSWER_QUERIES,
        fields: ModelFields | None = None,
    ) -> None:
        self.max_answer_queries = max_answer_queries
        self.fields = fields or ModelFields(lambda name: {})  # without a client: the server checks the width
        # grpc reads the request iterator on its own thread; a queue hands it one request at a time and
        # None ends the request stream (the client's half-close).
        self._requests: queue.Queue[mppb.StreamRequest | None] = queue.Queue()
        self._responses: Iterator[mppb.StreamResponse] = stub.PredictStream(
            iter(self._requests.get, None), timeout=timeout_s, metadata=metadata
        )
        self._ids = itertools.count(1)
        self._closed = False

    def __enter__(self) -> PredictStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def predict(
        self,
        queries: Any,
        model: str | None = None,
        version: int | None = None,
        origin: Triple | None = None,
        strict: bool | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """One predict request on the stream (several for more than ``max_answer_queries`` queries); the arguments
        are ``RestClient.predict``'s."""

        def send(q: np.ndarray, pinned: int | None) -> Trajectories:
            request_id = str(next(self._ids))
            message = predict_request(q, model, pinned, origin, strict, request_id, accelerations)
            return self._send(mppb.StreamRequest(predict=message), request_id, with_queries=False)

        answer = in_pieces(queries, self.max_answer_queries, version, send, lambda: self.fields.get(model))
        return self.fields.answered(model, answer)

    def grid(
        self,
        v0: float,
        delta0: float = 0.0,
        xf: Triple | None = None,
        yf: Triple | None = None,
        thetaf: Triple | None = None,
        in_domain_only: bool = True,
        model: str | None = None,
        version: int | None = None,
        origin: Triple | None = None,
        feasible_only: bool = False,
        a0: float | None = None,
        accelerations: bool = False,
    ) -> Trajectories:
        """One grid request on the stream (over the server's answer cap, one per xf value: ``grid_in_pieces``); the
        arguments are ``RestClient.grid``'s."""

        def send(message: mppb.GridRequest) -> Trajectories:
            message.request_id = str(next(self._ids))
            return self._send(mppb.StreamRequest(grid=message), message.request_id, with_queries=True)

        message = grid_request(v0, delta0, xf, yf, thetaf, in_domain_only, model, version, origin, "", feasible_only,
                               a0, accelerations)  # fmt: skip
        return grid_in_pieces(message, send)

    def _send(self, request: mppb.StreamRequest, request_id: str, with_queries: bool) -> Trajectories:
        if self._closed:
            raise ServiceError("CANCELLED", "the stream is closed; open a new one with GrpcClient.stream()")
        self._requests.put(request)
        try:
            response = next(self._responses)
        except StopIteration:
            self._closed = True
            raise ServiceError("UNAVAILABLE", "the server ended the stream") from None
        except grpc.RpcError as exc:  # the call itself failed (server gone, deadline): the stream is over
            self._closed = True
            raise _error(exc) from None
        if response.request_id != request_id:
            raise ServiceError("INTERNAL", f"expected the answer to request {request_id}, got {response.request_id!r}")
        if response.WhichOneof("kind") == "error":
            code = _CODE_NAMES.get(response.error.code, str(response.error.code))
            raise ServiceError(code, response.error.message)
        answer = trajectories_of(response.result, with_queries)
        return dataclasses.replace(answer, server_s=response.server_time_s) if response.server_time_s else answer

    def close(self) -> None:
        """Half-close the request stream and wait for the server to end the call."""
        if self._closed:
            return
        self._closed = True
        self._requests.put(None)
        try:
            for _ in self._responses:
                pass  # nothing is outstanding: the server ends the call right after our half-close
        except grpc.RpcError:
            pass
