# ruff: noqa: E501  (the reproduction tables read best one case a line)
"""The hostile inputs of issue 13 (item 5), each against the real server on loopback: every one is a clear
client error (HTTP 4xx with {"error": ...} / gRPC INVALID_ARGUMENT or NOT_FOUND), never a 500, INTERNAL, or a
200 carrying nulls; the server logs no internal error for any of them."""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator
from typing import Any

import grpc
import httpx
import numpy as np
import orjson
import pytest

from mp_rbfn.service.clients.grpc_client import channel_options
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2_grpc as v2grpc
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

from .conftest import MODEL, Server

GOOD = [10.0, 0.0, 30.0, 2.0, 0.16]
V = f"/v2/models/{MODEL}/infer"
INPUT = {"name": "queries", "datatype": "FP32", "shape": [1, 5], "data": GOOD}
RAW = {"Content-Type": "application/octet-stream"}
SPAN = {"min": -1e308, "max": 1e308, "step": 1e-300}  # the issue's grid
WIDE = {"min": -3e38, "max": 3e38, "step": 1e-300}  # within float32, its span overflows float64


def _npy_claiming(shape: tuple[int, ...], data: bytes, descr: str = "<f4") -> bytes:
    """A .npy header declaring ``shape`` of ``descr``, followed by ``data`` (not necessarily that many bytes)."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue() + data


REST_CASES = [
    ("superscript version: metadata", "GET", f"/v2/models/{MODEL}/versions/%C2%B2", {}, 404, "not a positive integer"),
    ("superscript version: ready", "GET", f"/v2/models/{MODEL}/versions/%C2%B2/ready", {}, 404, "not a positive integer"),
    ("superscript version: infer", "POST", f"/v2/models/{MODEL}/versions/%C2%B2/infer", {"json": {"inputs": [INPUT]}}, 404, "not a positive integer"),
    ("superscript version: v1 manifest", "GET", f"/v1/models/{MODEL}/versions/%C2%B2", {}, 400, "version"),
    ("grid span overflow", "POST", "/v1/trajectories/grid", {"json": {"v0": 0, "xf": SPAN}}, 400, "float32 range"),
    ("grid span overflow (float32 ends)", "POST", "/v1/trajectories/grid", {"json": {"v0": 0, "xf": WIDE}}, 413, "narrow it"),
    ("header length in latin-1", "POST", V, {"content": orjson.dumps({"inputs": [INPUT]}), "headers": {"Inference-Header-Content-Length": b"\xb2"}}, 400, "Inference-Header-Content-Length"),
    ("request parameters a list", "POST", V, {"json": {"inputs": [INPUT], "parameters": [1]}}, 400, "parameters: must be an object"),
    ("input parameters a list", "POST", V, {"json": {"inputs": [{**INPUT, "parameters": [1]}]}}, 400, "inputs.0.parameters: must be an object"),
    ("outputs a number", "POST", V, {"json": {"inputs": [INPUT], "outputs": 5}}, 400, "outputs"),
    ("an output not an object", "POST", V, {"json": {"inputs": [INPUT], "outputs": [5]}}, 400, "outputs.0"),
    ("npy header over 20 bytes", "POST", "/v1/trajectories", {"content": _npy_claiming((10**12, 5), b"\0" * 20), "headers": {"Content-Type": "application/x-npy"}}, 400, "declares shape [1000000000000, 5]"),
    ("npy of objects", "POST", "/v1/trajectories", {"content": _npy_claiming((1, 5), b"\0" * 40, "|O"), "headers": {"Content-Type": "application/x-npy"}}, 400, "npy"),
    ("binary origin nan", "POST", "/v1/trajectories?origin=nan,0,0", {"content": np.array([GOOD], "<f4").tobytes(), "headers": RAW}, 400, "must be finite"),
    ("binary origin of two numbers", "POST", "/v1/trajectories?origin=1,2", {"content": np.array([GOOD], "<f4").tobytes(), "headers": RAW}, 400, "origin=<x>,<y>,<theta>"),
    ("binary strict not a bool", "POST", "/v1/trajectories?strict=maybe", {"content": np.array([GOOD], "<f4").tobytes(), "headers": RAW}, 400, "strict"),
    ("json origin 1e39", "POST", "/v1/trajectories", {"json": {"queries": [GOOD], "origin": {"x": 1e39, "y": 0, "theta": 0}}}, 400, "origin"),
    ("grid origin 1e39", "POST", "/v1/trajectories/grid", {"json": {"v0": 10, "origin": {"x": 0, "y": 1e39, "theta": 0}}}, 400, "origin"),
    ("query overflowing float32", "POST", "/v1/trajectories", {"json": {"queries": [[10, 0, 1e39, 2, 0.16]]}}, 400, "float32 range"),
    ("v2 query overflowing float32", "POST", V, {"json": {"inputs": [{**INPUT, "datatype": "FP64", "data": [10, 0, 30, 1e39, 0]}]}}, 400, "must be finite"),
    ("strict as the string false", "POST", V, {"json": {"inputs": [INPUT], "parameters": {"strict": "false"}}}, 400, "parameters.strict"),
    ("binary_data as a string", "POST", V, {"json": {"inputs": [INPUT], "outputs": [{"name": "trajectories", "parameters": {"binary_data": "yes"}}]}}, 400, "binary_data"),
    ("shape 1.9", "POST", V, {"json": {"inputs": [{**INPUT, "shape": [1.9, 5]}]}}, 400, "inputs.0.shape.0"),
    ("shape true", "POST", V, {"json": {"inputs": [{**INPUT, "shape": [True, 5]}]}}, 400, "inputs.0.shape.0"),
    ("shape a string", "POST", V, {"json": {"inputs": [{**INPUT, "shape": "1,5"}]}}, 400, "inputs.0.shape"),
    # issue 26: a bool or a string where a number belongs names the field; one message per mistake; NaN said so
    ("json bool as v0", "POST", "/v1/trajectories", {"json": {"queries": [[True, 0, 30, 2, 0.16]]}}, 400, "queries.0.v0: Input should be a valid number, got true"),
    ("json string as v0", "POST", "/v1/trajectories", {"json": {"queries": [["10", 0, 30, 2, 0.16]]}}, 400, 'queries.0.v0: Input should be a valid number, got "10"'),
    ("json bool in a named query", "POST", "/v1/trajectories", {"json": {"queries": [{"v0": 10, "delta0": False, "xf": 30, "yf": 2, "thetaf": 0}]}}, 400, "queries.0.delta0: Input should be a valid number, got false"),
    ("json strict as a string", "POST", "/v1/trajectories", {"json": {"queries": [GOOD], "strict": "yes"}}, 400, 'strict: Input should be a valid boolean, got "yes"'),
    ("json version as a string", "POST", "/v1/trajectories", {"json": {"queries": [GOOD], "version": "1"}}, 400, "version: Input should be a valid integer"),
    ("json origin as strings", "POST", "/v1/trajectories", {"json": {"queries": [GOOD], "origin": {"x": "1", "y": 0, "theta": 0}}}, 400, "origin.x: Input should be a valid number"),
    ("json flat query", "POST", "/v1/trajectories", {"json": {"queries": GOOD}}, 400, "queries: a list of queries"),
    ("json query of 4 numbers", "POST", "/v1/trajectories", {"json": {"queries": [GOOD[:4]]}}, 400, "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"),
    ("json NaN", "POST", "/v1/trajectories", {"content": b'{"queries": [[NaN, 0, 30, 2, 0.16]]}', "headers": {"Content-Type": "application/json"}}, 400, "NaN at character 14 is not a JSON number"),
    ("json -Infinity", "POST", "/v1/trajectories", {"content": b'{"queries": [[10, -Infinity, 30, 2, 0.16]]}', "headers": {"Content-Type": "application/json"}}, 400, "-Infinity at character 18 is not a JSON number"),
    ("grid v0 as a string", "POST", "/v1/trajectories/grid", {"json": {"v0": "10"}}, 400, 'v0: Input should be a valid number, got "10"'),
    ("grid feasible_only as a string", "POST", "/v1/trajectories/grid", {"json": {"v0": 10, "feasible_only": "yes"}}, 400, "feasible_only: Input should be a valid boolean"),
    ("grid range bound a bool", "POST", "/v1/trajectories/grid", {"json": {"v0": 10, "xf": {"min": 0, "max": True, "step": 3}}}, 400, "xf.max: Input should be a valid number, got true"),
    ("v2 data with a bool", "POST", V, {"json": {"inputs": [{**INPUT, "data": [True, 0, 30, 2, 0.16]}]}}, 400, "data[0] (v0 of query 0) is true, not a number"),
    ("v2 data with a string", "POST", V, {"json": {"inputs": [{**INPUT, "data": [10, 0, "30", 2, 0.16]}]}}, 400, 'data[2] (xf of query 0) is "30", not a number'),
    ("v2 header with NaN", "POST", V, {"content": b'{"inputs": [{"name": "queries", "datatype": "FP32", "shape": [1, 5], "data": [NaN, 0, 30, 2, 0.16]}]}'}, 400, "the inference request header is not valid JSON: NaN"),
    ("npy answer", "POST", "/v1/trajectories", {"json": {"queries": [GOOD]}, "headers": {"Accept": "application/x-npy"}}, 406, "ask for application/x-npz"),
    ("router 404", "GET", "/no/such/route", {}, 404, "no route /no/such/route"),
    ("router 405", "DELETE", "/v1/models", {}, 405, "DELETE is not allowed"),
]  # fmt: skip


@pytest.fixture(scope="module")
def http(server: Server) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=server.http_url, timeout=30) as client:
        yield client


@pytest.mark.parametrize(
    ("case", "method", "path", "kwargs", "status", "message"), REST_CASES, ids=[c[0] for c in REST_CASES]
)
def test_rest_answers_each_reproduction_with_a_clear_4xx(
    http: httpx.Client, case: str, method: str, path: str, kwargs: dict[str, Any], status: int, message: str
) -> None:
    r = http.request(method, path, **kwargs)
    assert r.status_code == status, r.text
    error = orjson.loads(r.content)["error"]
    assert message in error, error


def test_v2_strict_false_really_is_false(http: httpx.Client) -> None:
    far = {**INPUT, "data": [10.0, 0.0, 500.0, 0.0, 0.0]}  # outside the annulus
    assert http.post(V, json={"inputs": [far], "parameters": {"strict": False}}).status_code == 200
    refused = http.post(V, json={"inputs": [far], "parameters": {"strict": True}})
    assert refused.status_code == 400 and "outside the input domain" in refused.json()["error"]


def test_a_405_names_the_allowed_methods(http: httpx.Client) -> None:
    assert http.delete("/v1/models").headers["allow"] == "GET"


def test_no_redirect_built_from_the_host_header(http: httpx.Client) -> None:
    r = http.get("/v1/models/", headers={"Host": "evil.example"}, follow_redirects=False)
    assert r.status_code == 404 and "location" not in r.headers, r.headers
    assert "no route" in r.json()["error"]


def test_answers_never_carry_nulls_for_numbers(http: httpx.Client) -> None:
    """The far-out but finite queries the server answers: every number in the answer is a number."""
    for query in ([10, 0, 1e30, 2, 0.16], [10, 0, 3e38, -3e38, 1e30]):
        r = http.post("/v1/trajectories", json={"queries": [query]})
        assert r.status_code in (200, 400), r.text
        if r.status_code == 200:
            body = r.json()
            assert None not in np.ravel(body["trajectories"]).tolist() and None not in body["kinematic_violation"]
        else:
            assert "overflows" in r.json()["error"], r.text


# ---------------------------------------------------------------------------------------------- gRPC
@pytest.fixture(scope="module")
def channel(server: Server) -> Iterator[grpc.Channel]:
    with grpc.insecure_channel(server.grpc_target, options=channel_options()) as ch:
        yield ch


def _code(call: Callable[[], object]) -> tuple[grpc.StatusCode, str]:
    with pytest.raises(grpc.RpcError) as info:
        call()
    return info.value.code(), info.value.details() or ""


def test_grpc_superscript_versions_are_client_errors(channel: grpc.Channel) -> None:
    stub = v2grpc.GRPCInferenceServiceStub(channel)
    assert stub.ModelReady(v2pb.ModelReadyRequest(name=MODEL, version="²")).ready is False
    for call in (
        lambda: stub.ModelMetadata(v2pb.ModelMetadataRequest(name=MODEL, version="²")),
        lambda: stub.ModelConfig(v2pb.ModelConfigRequest(name=MODEL, version="²")),
        lambda: stub.ModelInfer(v2pb.ModelInferRequest(model_name=MODEL, model_version="²")),
    ):
        code, details = _code(call)
        assert code == grpc.StatusCode.NOT_FOUND and "not a positive integer" in details, details


def _grid(xf: dict[str, float]) -> mppb.GridRequest:
    return mppb.GridRequest(v0=0.0, xf=mppb.Range(**xf))


@pytest.mark.parametrize(("xf", "code", "message"), [
    (SPAN, grpc.StatusCode.INVALID_ARGUMENT, "float32 range"),
    (WIDE, grpc.StatusCode.RESOURCE_EXHAUSTED, "narrow it"),
])  # fmt: skip
def test_grpc_grid_span_overflow_unary_and_stream(
    channel: grpc.Channel, xf: dict[str, float], code: grpc.StatusCode, message: str
) -> None:
    stub = mpgrpc.MotionPrimitivesStub(channel)
    got, details = _code(lambda: stub.PredictGrid(_grid(xf), timeout=30))
    assert got == code and message in details, details
    (answer,) = list(stub.PredictStream(iter([mppb.StreamRequest(grid=_grid(xf))]), timeout=30))
    assert answer.WhichOneof("kind") == "error" and answer.error.code == code.value[0], answer
    assert message in answer.error.message


@pytest.mark.parametrize("pose", [(1e308, 0.0, 0.0), (0.0, -1e39, 0.0), (0.0, 0.0, 1e30), (float("nan"), 0.0, 0.0)])
def test_grpc_origin_out_of_range_is_invalid_argument(channel: grpc.Channel, pose: tuple[float, float, float]) -> None:
    stub = mpgrpc.MotionPrimitivesStub(channel)
    origin = mppb.Pose(x=pose[0], y=pose[1], theta=pose[2])
    request = mppb.PredictRequest(queries=np.array([GOOD], "<f4").tobytes(), n=1, origin=origin)
    code, details = _code(lambda: stub.Predict(request, timeout=30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "origin" in details, details
    grid = mppb.GridRequest(v0=10.0, origin=origin)
    code, details = _code(lambda: stub.PredictGrid(grid, timeout=30))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "origin" in details, details


def test_none_of_them_was_an_internal_error(server: Server, http: httpx.Client, channel: grpc.Channel) -> None:
    """Runs last in this module: the log holds no internal error and no traceback from the cases above."""
    text = server.log_text()
    assert "internal error" not in text and "Traceback" not in text, text[-3000:]
