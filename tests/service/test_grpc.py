# ruff: noqa: E501  (the bad-input table reads best one case a line)
"""gRPC against the real server on loopback: the domain API (unary, grid, origin, bidirectional streaming,
version pinning), the v2 inference protocol with the stock tritonclient.grpc (unary and streaming), health,
reflection, and every kind of bad input."""

from __future__ import annotations

import queue
import re
import signal
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import pytest
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from mp_rbfn.service.clients.grpc_client import GrpcClient, channel_options, predict_request
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

from .conftest import MODEL, Server, publish_small, sample_queries, start_server

WIDTH_4 = "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"  # a 4-wide query's one message

Reference = Callable[[np.ndarray], np.ndarray]
INFERENCE = "inference.GRPCInferenceService"
MOTION = "mprbfn.v1.MotionPrimitives"
GOOD = [10.0, 0.0, 30.0, 0.0, 0.0]
SERVING = health_pb2.HealthCheckResponse.SERVING
NOT_SERVING = health_pb2.HealthCheckResponse.NOT_SERVING


@pytest.fixture(scope="module")
def client(server: Server) -> Iterator[GrpcClient]:
    with GrpcClient(server.grpc_target) as c:
        yield c


@pytest.fixture(scope="module")
def channel(server: Server) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(server.grpc_target, options=channel_options()) as ch:
        yield ch


def _same_bytes(a: np.ndarray, b: np.ndarray) -> None:
    assert a.shape == b.shape and a.astype("<f4").tobytes() == b.astype("<f4").tobytes()


# ---------------------------------------------------------------------------------------------- domain API
def test_predict_matches_bare_onnxruntime_exactly(
    client: GrpcClient, channel: grpc.Channel, reference: Reference
) -> None:
    q = sample_queries(50)
    result = client.predict(q)
    assert result.model == MODEL and result.version == 1 and result.queries is None
    _same_bytes(result.trajectories, reference(q))
    np.testing.assert_array_equal(result.in_domain, InputDomain().contains(q))
    raw = mpgrpc.MotionPrimitivesStub(channel).Predict(predict_request(q, request_id="step-7"))
    assert raw.request_id == "step-7" and raw.n == 50 and set(raw.in_domain) <= {0, 1}


def test_a_batch_at_the_answer_cap_in_one_unary_call(client: GrpcClient, reference: Reference) -> None:
    q = sample_queries(13_000, seed=5)
    result = client.predict(q[:8192])  # one call: 164 kB up, 5.2 MB down (above grpc's default 4 MiB receive limit)
    _same_bytes(result.trajectories, reference(q[:8192]))
    result = client.predict(q)  # over the cap (8 192): two calls, one answer
    _same_bytes(result.trajectories, reference(q))
    assert len(result.in_domain) == 13_000


def test_the_grid_request_builds_the_papers_grid(server: Server, client: GrpcClient, reference: Reference) -> None:
    """The paper's grid at 5 m/s (~40 000 points) is over the gRPC answer cap (8 192): the client sends it as one
    request per xf value and joins the answers, which hold REST's answer of the whole grid, point for point."""
    grid = client.grid(v0=5.0, delta0=0.1)
    with RestClient(server.http_url) as rest:
        whole = rest.grid(v0=5.0, delta0=0.1)
    assert whole.queries is not None and grid.queries is not None and len(grid.queries) > 8192
    assert grid.queries.tobytes() == whole.queries.tobytes()
    assert grid.trajectories.tobytes() == whole.trajectories.tobytes()
    narrow = client.grid(v0=5.0, delta0=0.1, xf=(0, 90, 3), yf=(-5, 5, 1), thetaf=(0, 0, 1), in_domain_only=False)
    assert grid.queries is not None and narrow.queries is not None
    q = grid.queries
    assert (q[:, 0] == 5.0).all() and np.allclose(q[:, 1], 0.1) and grid.in_domain.all() and len(q) > 1000
    assert np.allclose(np.unique(np.round(q[:, 4], 4)), np.round(np.linspace(-1.6, 1.6, 21), 4))
    _same_bytes(grid.trajectories, reference(q))
    assert len(narrow.queries) == 31 * 11 and not narrow.in_domain.all() and narrow.in_domain.any()


def test_an_origin_pose_returns_global_trajectories(client: GrpcClient, reference: Reference) -> None:
    q = sample_queries(10, seed=3)
    x0, y0, th0 = 100.0, -20.0, 0.7
    world = client.predict(q, origin=(x0, y0, th0)).trajectories
    ref = reference(q).astype(np.float64)
    c, s = np.cos(th0), np.sin(th0)
    np.testing.assert_allclose(world[..., 0], x0 + c * ref[..., 0] - s * ref[..., 1], atol=1e-4)
    np.testing.assert_allclose(world[..., 1], y0 + s * ref[..., 0] + c * ref[..., 1], atol=1e-4)
    np.testing.assert_allclose(world[..., 4], ref[..., 4] + th0, atol=1e-5)
    np.testing.assert_allclose(world[..., 2:4], ref[..., 2:4], atol=1e-6)
    grid = client.grid(v0=5.0, xf=(30, 30, 1), yf=(0, 0, 1), thetaf=(0, 0, 1), origin=(x0, y0, th0))
    assert grid.queries is not None
    np.testing.assert_allclose(grid.trajectories[0, 0, :2], [x0, y0], atol=1e-4)


def test_a_planning_loop_of_50_steps_on_one_stream(client: GrpcClient, reference: Reference) -> None:
    with client.stream() as stream:
        for step in range(50):
            if step == 25:  # a bad request in the middle: an error answer, the stream goes on
                with pytest.raises(
                    ServiceError, match=r"INVALID_ARGUMENT: query 0: v0 = -5\.0 m/s is negative"
                ) as info:
                    stream.predict(np.array([[-5.0, 0.0, 30.0, 0.0, 0.0]]))  # NaN: the client's own check refuses it
                assert info.value.status == "INVALID_ARGUMENT"
                continue
            if step % 10 == 9:
                grid = stream.grid(v0=float(step % 20), delta0=0.0, thetaf=(0, 0, 1))
                assert grid.queries is not None and len(grid.queries) > 0
                _same_bytes(grid.trajectories, reference(grid.queries))
            else:
                q = sample_queries(20, seed=100 + step)
                result = stream.predict(q)
                assert result.model == MODEL and result.version == 1
                _same_bytes(result.trajectories, reference(q))
        with pytest.raises(ServiceError, match="NOT_FOUND: unknown model 'nope'"):
            stream.predict(np.array([GOOD]), model="nope")
        _same_bytes(stream.predict(np.array([GOOD])).trajectories, reference(np.array([GOOD])))
    with pytest.raises(ServiceError, match="the stream is closed"):
        stream.predict(np.array([GOOD]))


def test_the_stream_answers_malformed_messages_and_keeps_going(channel: grpc.Channel) -> None:
    good = mppb.StreamRequest(predict=predict_request([GOOD], request_id="a")).SerializeToString()
    nan_queries = np.full(5, np.nan, "<f4").tobytes()  # built by hand: the client's predict_request refuses NaN
    nan = mppb.StreamRequest(predict=mppb.PredictRequest(queries=nan_queries, n=1, request_id="b")).SerializeToString()
    empty = mppb.StreamRequest().SerializeToString()
    call = channel.stream_stream(f"/{MOTION}/PredictStream")
    responses = [
        mppb.StreamResponse.FromString(r) for r in call(iter([good, b"\xff\xff", nan, empty, good]), timeout=30)
    ]
    assert [r.WhichOneof("kind") for r in responses] == ["result", "error", "error", "error", "result"]
    assert [r.request_id for r in responses] == ["a", "", "b", "", "a"]
    assert responses[1].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "not a valid mprbfn.v1.StreamRequest" in responses[1].error.message
    assert "v0 is nan (must be finite)" in responses[2].error.message
    assert "one of predict or grid" in responses[3].error.message
    assert responses[4].result.n == 1


@pytest.fixture(scope="module")
def two_versions(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Path]]:
    root = tmp_path_factory.mktemp("two-versions")
    publish_small(root, seed=1)
    publish_small(root, seed=2)
    srv = start_server(root)
    yield srv, root
    assert srv.stop() == 0


def _onnx(root: Path, version: int, q: np.ndarray) -> np.ndarray:
    import onnxruntime as ort

    session = ort.InferenceSession((root / MODEL / str(version) / "model.onnx").read_bytes())
    out: np.ndarray = session.run(None, {"queries": q})[0]
    return out


def test_version_pinning(two_versions: tuple[Server, Path]) -> None:
    import tritonclient.grpc as triton

    srv, root = two_versions
    q = sample_queries(30, seed=8)
    with GrpcClient(srv.grpc_target) as client:
        newest, v1, v2 = client.predict(q), client.predict(q, version=1), client.predict(q, version=2)
        assert (newest.version, v1.version, v2.version) == (2, 1, 2)
        _same_bytes(v1.trajectories, _onnx(root, 1, q))
        _same_bytes(v2.trajectories, _onnx(root, 2, q))
        _same_bytes(newest.trajectories, v2.trajectories)
        assert not np.array_equal(v1.trajectories, v2.trajectories)
        assert client.grid(v0=5.0, version=1).version == 1
        with client.stream() as stream:
            assert [stream.predict(q, version=v).version for v in (1, 2, 0, 1)] == [1, 2, 2, 1]
        with pytest.raises(ServiceError, match=r"NOT_FOUND: model 'mp-rbfn' has no version 3 \(versions: \[1, 2\]\)"):
            client.predict(q, version=3)
    triton_client = triton.InferenceServerClient(srv.grpc_target)
    assert triton_client.get_model_metadata(MODEL).versions == ["1", "2"]
    inp = triton.InferInput("queries", list(q.shape), "FP32")
    inp.set_data_from_numpy(q)
    result = triton_client.infer(MODEL, [inp], model_version="1")
    assert result.get_response().model_version == "1"
    _same_bytes(result.as_numpy("trajectories"), _onnx(root, 1, q))


# ---------------------------------------------------------------------------------------------- v2 (Triton)
def test_v2_with_the_stock_tritonclient(server: Server, reference: Reference) -> None:
    import tritonclient.grpc as triton

    client = triton.InferenceServerClient(server.grpc_target)
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert (
        client.is_model_ready(MODEL, "1")
        and not client.is_model_ready("nope")
        and not client.is_model_ready(MODEL, "9")
    )
    meta = client.get_model_metadata(MODEL, as_json=True)
    assert meta["inputs"] == [{"name": "queries", "datatype": "FP32", "shape": ["-1", "5"]}]
    assert meta["outputs"][0]["shape"] == ["-1", "31", "5"] and meta["platform"] == "onnxruntime_onnx"
    assert "binary_tensor_data" in client.get_server_metadata().extensions
    config = client.get_model_config(MODEL).config
    assert config.input[0].name == "queries" and list(config.output[0].dims) == [-1, 31, 5]
    q = sample_queries(200, seed=4)
    inp = triton.InferInput("queries", list(q.shape), "FP32")
    inp.set_data_from_numpy(q)
    result = client.infer(MODEL, [inp], outputs=[triton.InferRequestedOutput("trajectories")], request_id="r1")
    assert result.get_response().id == "r1" and result.get_response().model_version == "1"
    _same_bytes(result.as_numpy("trajectories"), reference(q))
    bad = triton.InferInput("queries", [2, 4], "FP32")
    bad.set_data_from_numpy(np.zeros((2, 4), np.float32))
    with pytest.raises(triton.InferenceServerException, match=re.escape(WIDTH_4)) as info:
        client.infer(MODEL, [bad])
    assert info.value.status() == "StatusCode.INVALID_ARGUMENT"
    with pytest.raises(triton.InferenceServerException, match="unknown model 'nope'") as info:
        client.infer("nope", [inp])
    assert info.value.status() == "StatusCode.NOT_FOUND"
    client.close()


def test_v2_streaming_with_the_stock_tritonclient(server: Server, reference: Reference) -> None:
    import tritonclient.grpc as triton

    answers: queue.Queue[tuple[Any, Any]] = queue.Queue()
    client = triton.InferenceServerClient(server.grpc_target)
    client.start_stream(callback=lambda result, error: answers.put((result, error)))
    batches = [sample_queries(10, seed=200 + i) for i in range(10)]
    for i, q in enumerate(batches):
        inp = triton.InferInput("queries", [2, 4] if i == 4 else list(q.shape), "FP32")
        inp.set_data_from_numpy(np.zeros((2, 4), np.float32) if i == 4 else q)
        client.async_stream_infer(MODEL, [inp], request_id=str(i))
    got = [answers.get(timeout=30) for _ in batches]
    client.stop_stream()
    client.close()
    errors = [e for _, e in got if e is not None]
    assert len(errors) == 1 and WIDTH_4 in errors[0].message()
    results = {r.get_response().id: r for r, e in got if e is None}
    assert sorted(results, key=int) == [str(i) for i in range(10) if i != 4]
    for rid, result in results.items():
        _same_bytes(result.as_numpy("trajectories"), reference(batches[int(rid)]))


def test_v2_typed_contents_and_the_strict_parameter(channel: grpc.Channel, reference: Reference) -> None:
    infer = channel.unary_unary(f"/{INFERENCE}/ModelInfer")
    q = sample_queries(5, seed=9)
    tensor = v2pb.ModelInferRequest.InferInputTensor(name="queries", datatype="FP32", shape=[5, 5])
    tensor.contents.fp32_contents.extend(q.ravel().tolist())
    response = v2pb.ModelInferResponse.FromString(
        infer(v2pb.ModelInferRequest(model_name=MODEL, inputs=[tensor]).SerializeToString())
    )
    assert list(response.outputs[0].shape) == [5, 31, 5]
    _same_bytes(np.frombuffer(response.raw_output_contents[0], "<f4").reshape(5, 31, 5), reference(q))
    far = v2pb.ModelInferRequest(
        model_name=MODEL, inputs=[tensor], raw_input_contents=[np.array([[10, 0, 500, 0, 0]], "<f4").tobytes()]
    )
    far.inputs[0].ClearField("contents")
    far.inputs[0].shape[:] = [1, 5]
    assert len(infer(far.SerializeToString())) > 0  # out of domain, flagged only
    far.parameters["strict"].bool_param = True
    with pytest.raises(grpc.RpcError) as info:
        infer(far.SerializeToString())
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "outside the input domain" in (
        info.value.details() or ""
    )


# ---------------------------------------------------------------------------------------------- health, reflection
def test_health(channel: grpc.Channel) -> None:
    stub = health_pb2_grpc.HealthStub(channel)
    for name in ("", INFERENCE, MOTION):
        assert stub.Check(health_pb2.HealthCheckRequest(service=name), timeout=10).status == SERVING
    with pytest.raises(grpc.RpcError) as info:
        stub.Check(health_pb2.HealthCheckRequest(service="no.such.Service"), timeout=10)
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


def test_health_turns_not_serving_on_shutdown(models_dir: Path) -> None:
    srv = start_server(models_dir, "--shutdown-grace-s", "2")
    try:
        with grpc.insecure_channel(srv.grpc_target) as ch:
            watch = health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service=MOTION), timeout=30)
            assert next(watch).status == SERVING
            srv.proc.send_signal(signal.SIGTERM)
            assert next(watch).status == NOT_SERVING
    finally:
        assert srv.stop() == 0


def test_health_follows_readiness_when_a_model_is_published_later(tmp_path: Path) -> None:
    srv = start_server(tmp_path)  # an empty registry: up, but nothing to serve
    try:
        with grpc.insecure_channel(srv.grpc_target) as ch:
            stub = health_pb2_grpc.HealthStub(ch)
            assert stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status == NOT_SERVING
            assert stub.Check(health_pb2.HealthCheckRequest(service=INFERENCE), timeout=10).status == NOT_SERVING
            watch = stub.Watch(health_pb2.HealthCheckRequest(service=MOTION), timeout=60)
            assert next(watch).status == NOT_SERVING
            publish_small(tmp_path, seed=1)
            assert next(watch).status == SERVING  # the registry scan loads it, the health poll reports it
            watch.cancel()
            assert stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=10).status == SERVING
    finally:
        assert srv.stop() == 0


def test_reflection_lists_and_describes_every_service(channel: grpc.Channel) -> None:
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    (answer,) = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10)
    names = {s.name for s in answer.list_services_response.service}
    assert names == {INFERENCE, MOTION, "grpc.health.v1.Health", "grpc.reflection.v1alpha.ServerReflection"}
    pool = DescriptorPool(ProtoReflectionDescriptorDatabase(channel))
    assert {m.name for m in pool.FindServiceByName(MOTION).methods} == {"Predict", "PredictGrid", "PredictStream"}
    assert "ModelStreamInfer" in {m.name for m in pool.FindServiceByName(INFERENCE).methods}
    assert pool.FindServiceByName("grpc.health.v1.Health").methods_by_name["Check"]
    assert pool.FindMessageTypeByName("inference.ModelInferRequest").fields_by_name["raw_input_contents"].number == 7


# ---------------------------------------------------------------------------------------------- bad input
def _predict(queries: Any = (GOOD,), **fields: Any) -> bytes:
    q = np.asarray(queries, "<f4")
    message = mppb.PredictRequest(queries=q.tobytes(), n=len(q))
    for name, value in fields.items():
        if name == "origin":
            message.origin.CopyFrom(mppb.Pose(x=value[0], y=value[1], theta=value[2]))
        else:
            setattr(message, name, value)
    return message.SerializeToString()


def _grid(**fields: Any) -> bytes:
    message = mppb.GridRequest(v0=5.0)
    for name, value in fields.items():
        if name in ("xf", "yf", "thetaf"):
            getattr(message, name).CopyFrom(mppb.Range(min=value[0], max=value[1], step=value[2]))
        else:
            setattr(message, name, value)
    return message.SerializeToString()


def _infer(
    shape: Any = (1, 5),
    raw: bytes | None = None,
    name: str = "queries",
    datatype: str = "FP32",
    model: str = MODEL,
    version: str = "",
    outputs: tuple[str, ...] = (),
) -> bytes:
    tensor = v2pb.ModelInferRequest.InferInputTensor(name=name, datatype=datatype, shape=list(shape))
    message = v2pb.ModelInferRequest(model_name=model, model_version=version, inputs=[tensor],
                                     raw_input_contents=[np.array([GOOD], "<f4").tobytes() if raw is None else raw],
                                     outputs=[v2pb.ModelInferRequest.InferRequestedOutputTensor(name=o) for o in outputs])  # fmt: skip
    return message.SerializeToString()


PREDICT, GRID, INFER = f"/{MOTION}/Predict", f"/{MOTION}/PredictGrid", f"/{INFERENCE}/ModelInfer"
INVALID, NOT_FOUND, EXHAUSTED = (
    grpc.StatusCode.INVALID_ARGUMENT,
    grpc.StatusCode.NOT_FOUND,
    grpc.StatusCode.RESOURCE_EXHAUSTED,
)


@pytest.mark.parametrize(
    ("method", "body", "code", "message"),
    [
        (PREDICT, mppb.PredictRequest(queries=np.zeros(5, "<f4").tobytes(), n=2).SerializeToString(), INVALID, "n = 2 queries need 40 bytes (float32 [n, 5] for model mp-rbfn: v0, delta0, xf, yf, thetaf; 20 bytes a query), but queries holds 20 bytes"),
        (PREDICT, mppb.PredictRequest(queries=np.zeros(8, "<f4").tobytes(), n=2).SerializeToString(), INVALID, "n = 2 queries need 40 bytes"),
        (PREDICT, mppb.PredictRequest(queries=b"\x00" * 21, n=1).SerializeToString(), INVALID, "holds 21 bytes"),
        (PREDICT, mppb.PredictRequest(n=-1).SerializeToString(), INVALID, "n = -1 queries"),
        (PREDICT, mppb.PredictRequest().SerializeToString(), INVALID, "the batch is empty"),
        (PREDICT, _predict([[np.nan, 0, 30, 0, 0]]), INVALID, "query 0: v0 is nan (must be finite)"),
        (PREDICT, _predict([GOOD, [5, 0, np.inf, 0, 0]]), INVALID, "query 1: xf is inf (must be finite)"),
        (PREDICT, _predict([[-1, 0, 30, 0, 0]]), INVALID, "v0 = -1.0 m/s is negative"),
        (PREDICT, _predict([[10, 3, 30, 0, 0]]), INVALID, "exceeds the steering limit"),
        (PREDICT, _predict([[10, 0, 500, 0, 0]], strict=True), INVALID, "outside the input domain"),
        (PREDICT, _predict(origin=(0, np.nan, 0)), INVALID, "origin (0.0, nan, 0.0) must be finite"),
        (PREDICT, _predict(model="nope"), NOT_FOUND, "unknown model 'nope' (models: mp-rbfn)"),
        (PREDICT, _predict(version=9), NOT_FOUND, "has no version 9"),
        (PREDICT, _predict(version=-1), INVALID, "version must be a positive integer or 0"),
        (PREDICT, _predict([GOOD] * 50_001), EXHAUSTED, "50001 queries in one gRPC answer; the limit is 8192 (--grpc-max-answer-queries"),
        (PREDICT, _predict(np.zeros((4 * 1024 * 1024 // 20 + 1, 5))), EXHAUSTED, "larger than max"),
        (PREDICT, b"\xff\xff\xff", INVALID, "the request (3 bytes) is not a valid mprbfn.v1.PredictRequest message"),
        (GRID, _grid(xf=(0, 10, 0)), INVALID, "xf: need step > 0"),
        (GRID, _grid(yf=(0, np.nan, 1)), INVALID, "yf: min, max and step must be finite"),
        (GRID, _grid(v0=50.0), INVALID, "exceeds v_max"),
        (GRID, _grid(v0=np.nan), INVALID, "v0 is nan"),
        (GRID, _grid(xf=(0, 1e7, 0.01)), EXHAUSTED, "narrow the ranges"),
        (GRID, _grid(model="nope"), NOT_FOUND, "unknown model 'nope'"),
        (GRID, b"\x08", INVALID, "not a valid mprbfn.v1.GridRequest"),
        (INFER, _infer(model="nope"), NOT_FOUND, "unknown model 'nope'"),
        (INFER, _infer(version="x"), NOT_FOUND, "version 'x' is not a positive integer"),
        (INFER, _infer(version="7"), NOT_FOUND, "has no version 7"),
        (INFER, _infer(shape=(2, 4)), INVALID, "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"),
        (INFER, _infer(shape=(2, 5)), INVALID, "20 bytes do not hold [2, 5] FP32 (40 bytes)"),
        (INFER, _infer(name="q"), INVALID, "unknown input 'q'"),
        (INFER, _infer(datatype="INT8"), INVALID, "datatype 'INT8' unsupported"),
        (INFER, _infer(outputs=("velocity",)), INVALID, "unknown output 'velocity'"),
        (INFER, _infer(raw=np.array([[np.nan] * 5], "<f4").tobytes()), INVALID, "v0 is nan (must be finite)"),
        (INFER, _infer(shape=(50_001, 5), raw=np.tile(np.array(GOOD, "<f4"), 50_001).tobytes()), EXHAUSTED, "50001 queries"),
        (INFER, v2pb.ModelInferRequest(model_name=MODEL).SerializeToString(), INVALID, "exactly one input ('queries'), got 0"),
        (INFER, b"\x0a\x05ab", INVALID, "not a valid inference.ModelInferRequest"),
    ],
)  # fmt: skip
def test_bad_input_gets_the_right_status_and_a_clear_message(
    channel: grpc.Channel, method: str, body: bytes, code: grpc.StatusCode, message: str
) -> None:
    with pytest.raises(grpc.RpcError) as info:
        channel.unary_unary(method)(body, timeout=30)
    assert info.value.code() == code, info.value.details()
    assert message in (info.value.details() or ""), info.value.details()


def test_the_client_raises_service_errors(server: Server, client: GrpcClient) -> None:
    with pytest.raises(ServiceError, match="NOT_FOUND: unknown model") as info:
        client.predict(np.array([GOOD]), model="nope")
    assert info.value.status == "NOT_FOUND"
    # One request (a client told the cap is higher: the default one splits the batch): 6 MB, over this server's
    # 4 MiB receive limit.
    with GrpcClient(server.grpc_target, max_answer_queries=1_000_000) as whole, pytest.raises(ServiceError) as info:
        whole.predict(np.zeros((300_000, 5)))
    assert info.value.status == "RESOURCE_EXHAUSTED" and "larger than max" in info.value.message, info.value.message
    assert client.predict(np.array(GOOD)).trajectories.shape == (1, 31, 5)  # one query of shape [5]


def test_no_request_hit_an_internal_error(server: Server) -> None:
    log = server.log_text()
    assert "internal error" not in log and "Traceback" not in log, log[-5000:]
