"""Per-model query fields and accelerations in the answer (issue 25, items 3 and 4), on a real server on loopback.

Three trajectory models: ``mp-rbfn`` (the paper's five fields, with accelerations, as models are published now),
``mp-rbfn-old`` (five fields, no accelerations, a manifest from before query_fields) and ``mp-rbfn-a0`` (the a0
variant's six fields, with accelerations), and the paper's five-field feasibility classifier.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import io
import re
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import httpx
import numpy as np
import pytest

from mp_rbfn.kernel.contract import QUERY_FIELDS, QUERY_FIELDS_A0, initial_gg_use
from mp_rbfn.kernel.errors import InvalidQueryError
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.clients.grpc_client import GrpcClient
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.core.sessions import DynamicBatcher
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2 as v2pb
from mp_rbfn.service.grpc_gen.inference import grpc_service_pb2_grpc as v2grpc
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from tests.service.conftest import (
    CLASSIFIER,
    Server,
    publish_classifier_small,
    publish_small,
    sample_queries,
    start_server,
)

A0, OLD, PAPER_MODEL = "mp-rbfn-a0", "mp-rbfn-old", "mp-rbfn"
A0_FIELDS = "v0, delta0, a0, xf, yf, thetaf"
WRONG_5_FOR_A0 = f"model {A0} takes 6 fields ({A0_FIELDS}), got 5"
WRONG_6_FOR_PAPER = "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 6"
PREDICT = "/mprbfn.v1.MotionPrimitives/Predict"
STREAM = "/mprbfn.v1.MotionPrimitives/PredictStream"


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("fields")
    publish_small(root, seed=1, name=PAPER_MODEL)
    publish_small(root, seed=2, name=OLD, accelerations=False, interface=False)
    publish_small(root, seed=3, name=A0, variant="a0")
    publish_classifier_small(root, seed=4)
    return root


@pytest.fixture(scope="module")
def srv(registry: Path) -> Iterator[Server]:
    server = start_server(registry)
    yield server
    assert server.stop() == 0


def bare(registry: Path, name: str, queries: np.ndarray) -> list[np.ndarray]:
    """Every output of the published graph through bare onnxruntime: what each route must reproduce."""
    import onnxruntime as ort

    session = ort.InferenceSession((registry / name / "1" / "model.onnx").read_bytes())
    out: list[np.ndarray] = session.run(None, {"queries": np.asarray(queries, np.float32)})
    return out


def a0_queries(n: int, seed: int = 0) -> np.ndarray:
    return sample_queries(n, seed, variant="a0")


def _post(srv: Server, path: str, **kwargs: Any) -> httpx.Response:
    return httpx.post(f"{srv.http_url}{path}", timeout=30, **kwargs)


# ----------------------------------------------------------------------------------------------
# What a model declares
# ----------------------------------------------------------------------------------------------
def test_each_model_declares_its_query_fields_variant_and_outputs(srv: Server) -> None:
    listed = {m["name"]: m for m in httpx.get(f"{srv.http_url}/v1/models").json()["models"]}
    want = {
        PAPER_MODEL: (list(QUERY_FIELDS), "free-a0", ["trajectories", "accelerations"]),
        OLD: (list(QUERY_FIELDS), "free-a0", ["trajectories"]),  # a manifest from before: the paper's, its graph's
        A0: (list(QUERY_FIELDS_A0), "a0", ["trajectories", "accelerations"]),
    }
    for name, (fields, variant, outputs) in want.items():
        one = httpx.get(f"{srv.http_url}/v1/models/{name}").json()
        for entry in (listed[name], one):
            assert (entry["query_fields"], entry["ocp_variant"], entry["outputs"]) == (fields, variant, outputs)
        meta = httpx.get(f"{srv.http_url}/v2/models/{name}").json()
        assert meta["inputs"][0]["shape"] == [-1, len(fields)]
        assert [o["name"] for o in meta["outputs"]] == [*outputs, "p_feasible", "kinematic_violation", "in_domain"]
        assert meta["parameters"]["query_fields"] == ",".join(fields)
    with grpc.insecure_channel(srv.grpc_target) as channel:
        stub = v2grpc.GRPCInferenceServiceStub(channel)
        meta = stub.ModelMetadata(v2pb.ModelMetadataRequest(name=A0), timeout=10)
        assert list(meta.inputs[0].shape) == [-1, 6]
        assert [o.name for o in meta.outputs][:2] == ["trajectories", "accelerations"]
        assert [list(o.shape) for o in meta.outputs][1] == [-1, 31]
        old = stub.ModelMetadata(v2pb.ModelMetadataRequest(name=OLD), timeout=10)
        assert "accelerations" not in [o.name for o in old.outputs]
        config = stub.ModelConfig(v2pb.ModelConfigRequest(name=A0), timeout=10).config
        assert list(config.input[0].dims) == [-1, 6] and config.parameters["ocp_variant"].string_value == "a0"
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client:
        assert rest.query_fields(A0) == client.query_fields(A0) == QUERY_FIELDS_A0
        assert rest.query_fields() == QUERY_FIELDS  # the server's default model


# ----------------------------------------------------------------------------------------------
# The wrong width: one message naming the model's fields, on every route
# ----------------------------------------------------------------------------------------------
def test_a_query_of_the_wrong_width_names_the_models_fields_on_every_route(srv: Server) -> None:
    five, six = sample_queries(2), a0_queries(2)
    cases = [
        _post(srv, "/v1/trajectories", json={"queries": five.tolist(), "model": A0}),
        _post(
            srv,
            "/v1/trajectories",
            json={"queries": [dict(zip(QUERY_FIELDS, five[0].tolist(), strict=True))], "model": A0},
        ),
        _post(srv, f"/v1/trajectories?model={A0}", content=_npy(five), headers={"Content-Type": "application/x-npy"}),
        _post(srv, "/v2/models/mp-rbfn-a0/infer", json=_v2_body(five)),
    ]
    for response in cases:
        assert response.status_code == 400 and response.json()["error"] == WRONG_5_FOR_A0, response.text
    six_to_paper = _post(srv, "/v1/trajectories", json={"queries": six.tolist()})
    assert six_to_paper.status_code == 400 and six_to_paper.json()["error"] == WRONG_6_FOR_PAPER
    raw = _post(srv, f"/v1/trajectories?model={A0}", content=five[:1].tobytes(),
                headers={"Content-Type": "application/octet-stream"})  # fmt: skip
    assert raw.status_code == 400
    assert raw.json()["error"] == (f"model {A0} takes 6 fields ({A0_FIELDS}): a raw body holds float32 rows of 6 "
                                   "values (24 bytes each); got 20 bytes")  # fmt: skip
    mixed = _post(srv, "/v1/trajectories", json={"queries": [six[0].tolist(), five[0].tolist()], "model": A0})
    assert mixed.status_code == 400 and mixed.json()["error"] == f"query 1: {WRONG_5_FOR_A0}"
    with grpc.insecure_channel(srv.grpc_target) as channel:
        request = mppb.PredictRequest(model=A0, queries=five.tobytes(), n=2).SerializeToString()
        with pytest.raises(grpc.RpcError) as info:
            channel.unary_unary(PREDICT)(request, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and info.value.details() == WRONG_5_FOR_A0
        stream = mppb.StreamRequest(predict=mppb.PredictRequest(model=A0, queries=five.tobytes(), n=2, request_id="x"))
        (answer,) = channel.stream_stream(STREAM)(iter([stream.SerializeToString()]), timeout=10)
        response = mppb.StreamResponse.FromString(answer)
        assert response.error.message == WRONG_5_FOR_A0 and response.request_id == "x"
        infer = v2pb.ModelInferRequest(
            model_name=A0, inputs=[v2pb.ModelInferRequest.InferInputTensor(name="queries", datatype="FP32",
                                                                           shape=[2, 5])],
            raw_input_contents=[five.tobytes()],
        )  # fmt: skip
        with pytest.raises(grpc.RpcError) as info:
            v2grpc.GRPCInferenceServiceStub(channel).ModelInfer(infer, timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT and info.value.details() == WRONG_5_FOR_A0
    # the clients: the same message, raised before the query is sent (InvalidQueryError, not the server's answer)
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream_:
        for predict in (rest.predict, client.predict, stream_.predict):
            with pytest.raises(InvalidQueryError) as err:
                predict(five, model=A0)
            assert not isinstance(err.value, ServiceError) and str(err.value) == WRONG_5_FOR_A0
            with pytest.raises(InvalidQueryError, match=re.escape(WRONG_6_FOR_PAPER)):
                predict(six, model=PAPER_MODEL)
        with pytest.raises(ServiceError, match=re.escape(WRONG_6_FOR_PAPER)):  # unnamed: the server's check, once
            client.predict(six)
        client.predict(five)  # now the client knows the default model's fields
        with pytest.raises(InvalidQueryError) as err:
            client.predict(six)
        assert not isinstance(err.value, ServiceError) and str(err.value) == WRONG_6_FOR_PAPER


def _npy(q: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, q.astype(np.float32))
    return buf.getvalue()


def _v2_body(q: np.ndarray, outputs: list[str] | None = None) -> dict[str, Any]:
    body: dict[str, Any] = {"inputs": [{"name": "queries", "datatype": "FP32", "shape": list(q.shape),
                                        "data": q.reshape(-1).tolist()}]}  # fmt: skip
    if outputs is not None:
        body["outputs"] = [{"name": name} for name in outputs]
    return body


# ----------------------------------------------------------------------------------------------
# The a0 model on every route
# ----------------------------------------------------------------------------------------------
def test_the_a0_model_answers_six_field_queries_on_every_route(srv: Server, registry: Path) -> None:
    q = a0_queries(40, seed=5)
    want, acc = bare(registry, A0, q)
    json_answer = _post(srv, "/v1/trajectories", json={"queries": q.tolist(), "model": A0}).json()
    np.testing.assert_allclose(json_answer["trajectories"], want, atol=1e-5)
    assert json_answer["model"] == A0 and "accelerations" not in json_answer
    p = np.asarray(json_answer["p_feasible"], dtype=np.float64)
    assert (
        np.isfinite(p).all() and ((p >= 0) & (p <= 1)).all()
    )  # the paper's classifier on (v0, delta0, xf, yf, thetaf)
    assert json_answer["feasibility"]["model"] == CLASSIFIER
    named = [dict(zip(QUERY_FIELDS_A0, row.tolist(), strict=True)) for row in q[:3]]
    by_name = _post(srv, "/v1/trajectories", json={"queries": named, "model": A0}).json()
    np.testing.assert_allclose(by_name["trajectories"], want[:3], atol=1e-5)
    raw = _post(srv, f"/v1/trajectories?model={A0}", content=q.tobytes(),
                headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})  # fmt: skip
    assert raw.status_code == 200 and raw.headers["X-Query-Fields"] == ",".join(QUERY_FIELDS_A0)
    np.testing.assert_allclose(np.frombuffer(raw.content, "<f4", count=q.shape[0] * 155).reshape(-1, 31, 5), want,
                               atol=1e-5)  # fmt: skip
    v2 = _post(srv, "/v2/models/mp-rbfn-a0/infer", json=_v2_body(q, ["trajectories", "p_feasible"])).json()
    np.testing.assert_allclose(np.reshape(v2["outputs"][0]["data"], (-1, 31, 5)), want, atol=1e-5)
    np.testing.assert_allclose(v2["outputs"][1]["data"], p, atol=1e-6)
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for answer in (rest.predict(q, model=A0), client.predict(q, model=A0), stream.predict(q, model=A0)):
            np.testing.assert_allclose(answer.trajectories, want, atol=1e-5)
            assert answer.p_feasible is not None and np.isfinite(answer.p_feasible).all()
            assert answer.accelerations is None
        for answer in (rest.predict(q, model=A0, accelerations=True), client.predict(q, model=A0, accelerations=True),
                       stream.predict(q, model=A0, accelerations=True)):  # fmt: skip
            assert answer.accelerations is not None
            np.testing.assert_allclose(answer.accelerations, acc, atol=1e-5)


def test_the_a0_variants_domain_holds_the_gg_ellipse_at_t0(srv: Server) -> None:
    # 20 m/s, delta0 0.028 rad: lateral use 0.88 of 4.9 m/s^2, inside the lateral limit; with a0 = 4.2 m/s^2 (of
    # a_long_bar = 11.5 * 7.4 / 20 = 4.26) the whole ellipse is broken, with a0 = 0 it holds
    inside = np.array([20.0, 0.028, 0.0, 45.0, 0.0, 0.0], np.float32)
    outside = np.array([20.0, 0.028, 4.2, 45.0, 0.0, 0.0], np.float32)
    assert initial_gg_use(*outside[:3], PAPER) > 1 >= initial_gg_use(*inside[:3], PAPER)
    domain = InputDomain.of_vehicle(PAPER)
    a0_domain = InputDomain(vehicle=PAPER, fields=QUERY_FIELDS_A0)
    assert domain.contains(np.delete(np.stack([inside, outside]), 2, axis=1)).tolist() == [True, True]
    assert a0_domain.contains(np.stack([inside, outside])).tolist() == [True, False]
    answer = _post(srv, "/v1/trajectories", json={"queries": [inside.tolist(), outside.tolist()], "model": A0}).json()
    assert answer["in_domain"] == [True, False]
    assert answer["p_feasible"][1] == 0.0  # the start breaks the g-g ellipse at t = 0: provably no solution


def test_grid_requests_to_the_a0_model_take_a0(srv: Server) -> None:
    body = {"v0": 10.0, "delta0": 0.0, "model": A0, "xf": {"min": 20, "max": 26, "step": 3},
            "yf": {"min": -1, "max": 1, "step": 1}, "thetaf": {"min": 0, "max": 0, "step": 1}}  # fmt: skip
    missing = _post(srv, "/v1/trajectories/grid", json=body)
    assert missing.status_code == 400 and missing.json()["error"] == (
        f"model {A0} takes 6 fields ({A0_FIELDS}): a grid request to it needs a0, the initial acceleration [m/s^2] "
        "(there is no default: send the vehicle's own)"
    )
    grid = _post(srv, "/v1/trajectories/grid", json={**body, "a0": 1.5, "accelerations": True}).json()
    queries = np.asarray(grid["queries"])
    assert queries.shape == (9, 6) and (queries[:, 2] == 1.5).all() and np.shape(grid["accelerations"]) == (9, 31)
    refused = _post(srv, "/v1/trajectories/grid", json={**body, "model": PAPER_MODEL, "a0": 1.5})
    assert refused.status_code == 400 and "takes 5 fields (v0, delta0, xf, yf, thetaf), no a0" in refused.text
    broken = _post(srv, "/v1/trajectories/grid", json={**body, "v0": 20.0, "delta0": 0.028, "a0": 4.2}).json()
    assert broken["queries"] == [] and "breaks the g-g ellipse at t = 0" in broken["empty_reason"]
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for fan in (rest.grid(10.0, 0.0, model=A0, a0=1.5, accelerations=True),
                    client.grid(10.0, 0.0, model=A0, a0=1.5, accelerations=True),
                    stream.grid(10.0, 0.0, model=A0, a0=1.5, accelerations=True)):  # fmt: skip
            assert fan.queries is not None and fan.queries.shape[1] == 6 and (fan.queries[:, 2] == 1.5).all()
            assert fan.accelerations is not None and fan.accelerations.shape == (len(fan.queries), 31)
        with pytest.raises(ServiceError, match="needs a0"):
            client.grid(10.0, 0.0, model=A0)


# ----------------------------------------------------------------------------------------------
# Accelerations: only when asked, on every route; a model without them says what it has
# ----------------------------------------------------------------------------------------------
def test_accelerations_come_only_when_asked_on_every_route(srv: Server, registry: Path) -> None:
    q = sample_queries(30, seed=7)
    _, acc = bare(registry, PAPER_MODEL, q)
    assert np.abs(acc[:, -1]).max() == 0.0  # a(T) = 0 exactly, by construction
    plain = _post(srv, "/v1/trajectories", json={"queries": q.tolist()}).json()
    asked = _post(srv, "/v1/trajectories", json={"queries": q.tolist(), "accelerations": True}).json()
    assert "accelerations" not in plain and plain["trajectories"] == asked["trajectories"]
    np.testing.assert_allclose(asked["accelerations"], acc, atol=1e-5)
    raw_headers = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}
    raw_plain = _post(srv, "/v1/trajectories", content=q.tobytes(), headers=raw_headers)
    raw = _post(srv, "/v1/trajectories?accelerations=true", content=q.tobytes(), headers=raw_headers)
    assert raw.headers["X-Layout"] == raw_plain.headers["X-Layout"] + ",accelerations"
    assert raw.content[: len(raw_plain.content)] == raw_plain.content  # the older prefix unchanged
    np.testing.assert_allclose(np.frombuffer(raw.content[len(raw_plain.content) :], "<f4").reshape(-1, 31), acc,
                               atol=1e-5)  # fmt: skip
    npz = _post(srv, "/v1/trajectories", json={"queries": q.tolist(), "accelerations": True},
                headers={"Accept": "application/x-npz"})  # fmt: skip
    np.testing.assert_allclose(np.load(io.BytesIO(npz.content))["accelerations"], acc, atol=1e-5)
    npz_plain = _post(srv, "/v1/trajectories", json={"queries": q.tolist()}, headers={"Accept": "application/x-npz"})
    assert "accelerations" not in np.load(io.BytesIO(npz_plain.content)).files
    v2 = _post(srv, "/v2/models/mp-rbfn/infer", json=_v2_body(q, ["accelerations", "trajectories"])).json()
    assert [(o["name"], o["shape"]) for o in v2["outputs"]] == [("accelerations", [30, 31]), ("trajectories",
                                                                                              [30, 31, 5])]  # fmt: skip
    np.testing.assert_allclose(np.reshape(v2["outputs"][0]["data"], (30, 31)), acc, atol=1e-5)
    v2_plain = _post(srv, "/v2/models/mp-rbfn/infer", json=_v2_body(q)).json()
    assert [o["name"] for o in v2_plain["outputs"]] == ["trajectories"]
    with grpc.insecure_channel(srv.grpc_target) as channel:
        tensor = v2pb.ModelInferRequest.InferInputTensor(name="queries", datatype="FP32", shape=list(q.shape))
        infer = v2pb.ModelInferRequest(model_name=PAPER_MODEL, inputs=[tensor], raw_input_contents=[q.tobytes()],
                                       outputs=[v2pb.ModelInferRequest.InferRequestedOutputTensor(
                                           name="accelerations")])  # fmt: skip
        got = v2grpc.GRPCInferenceServiceStub(channel).ModelInfer(infer, timeout=10)
        assert [o.name for o in got.outputs] == ["accelerations"] and list(got.outputs[0].shape) == [30, 31]
        np.testing.assert_allclose(np.frombuffer(got.raw_output_contents[0], "<f4").reshape(30, 31), acc, atol=1e-5)
        unary = mppb.PredictResponse.FromString(channel.unary_unary(PREDICT)(
            mppb.PredictRequest(queries=q.tobytes(), n=30).SerializeToString(), timeout=10))  # fmt: skip
        assert unary.accelerations == b""
    binary = RestClient(srv.http_url, binary_threshold=10)  # raw float32 both ways
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream, binary:
        for answer in (rest.predict(q, accelerations=True), client.predict(q, accelerations=True),
                       stream.predict(q, accelerations=True), binary.predict(q, accelerations=True)):  # fmt: skip
            assert answer.accelerations is not None
            np.testing.assert_allclose(answer.accelerations, acc[: len(answer.accelerations)], atol=1e-5)
        assert rest.predict(q).accelerations is None and client.predict(q).accelerations is None


def test_accelerations_asked_of_a_model_without_them_name_its_outputs(srv: Server) -> None:
    q = sample_queries(2, seed=8)
    has = "its outputs are trajectories"
    json_answer = _post(srv, "/v1/trajectories", json={"queries": q.tolist(), "model": OLD, "accelerations": True})
    assert json_answer.status_code == 400 and has in json_answer.json()["error"]
    assert json_answer.json()["error"].startswith(f"model {OLD} version 1 has no accelerations output")
    grid = _post(srv, "/v1/trajectories/grid", json={"v0": 10.0, "model": OLD, "accelerations": True})
    assert grid.status_code == 400 and has in grid.json()["error"]
    v2 = _post(srv, f"/v2/models/{OLD}/infer", json=_v2_body(q, ["accelerations"]))
    assert v2.status_code == 400 and v2.json()["error"] == (
        f"model {OLD} has no output 'accelerations'; model {OLD}'s outputs are trajectories, p_feasible, "
        "kinematic_violation, in_domain"
    )
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for predict in (rest.predict, client.predict, stream.predict):
            with pytest.raises(ServiceError, match=has):
                predict(q, model=OLD, accelerations=True)
        with pytest.raises(ServiceError, match="INVALID_ARGUMENT"):
            client.predict(q, model=OLD, accelerations=True)
        assert rest.predict(q, model=OLD).trajectories.shape == (2, 31, 5)  # unasked: served as before


def test_the_batcher_runs_the_second_output_only_for_batches_that_asked() -> None:
    calls: list[tuple[int, bool]] = []

    def run_outputs(batch: np.ndarray, both: bool) -> tuple[np.ndarray, np.ndarray | None]:
        calls.append((len(batch), both))
        trajectories = np.repeat(batch[:, None, :5], 31, axis=1)
        return trajectories, (batch[:, :1] * np.ones((1, 31), np.float32) if both else None)

    async def scenario() -> list[tuple[np.ndarray, np.ndarray | None]]:
        with cf.ThreadPoolExecutor(2) as pool:
            batcher = DynamicBatcher(lambda b: run_outputs(b, False)[0], pool, runners=1, max_batch=1000,
                                     max_delay_s=0.0, run_outputs=run_outputs)  # fmt: skip
            requests = [np.full((i + 1, 5), float(i), np.float32) for i in range(12)]
            asks = [i % 3 == 0 for i in range(12)]
            answers = await asyncio.gather(*(batcher.submit_outputs(r, a) for r, a in zip(requests, asks, strict=True)))
            for r, a, (traj, acc) in zip(requests, asks, answers, strict=True):
                np.testing.assert_array_equal(traj, np.repeat(r[:, None, :], 31, axis=1))
                assert (acc is not None) == a
                if acc is not None:
                    np.testing.assert_array_equal(acc, np.full((len(r), 31), r[0, 0]))
            alone = await batcher.submit_outputs(np.ones((3, 5), np.float32), False)
            assert alone[1] is None
            return list(answers)

    asyncio.run(scenario())
    assert calls[-1] == (3, False)  # a batch nobody asked for: trajectories only
    assert any(both for _, both in calls[:-1]) and len(calls) < 12  # coalesced, and run with both where asked


# ----------------------------------------------------------------------------------------------
# mp-rbfn predict
# ----------------------------------------------------------------------------------------------
def test_predict_cli_takes_six_numbers_for_an_a0_model_and_prints_accelerations(srv: Server) -> None:
    q = a0_queries(1, seed=9)[0]
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "predict", *map(str, q.tolist()), "--model", A0, "--accelerations",
           "--url", srv.http_url]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    header = done.stdout.splitlines()[1].split()
    assert header == ["t", "x", "y", "v", "delta", "theta", "a"]
    assert len(done.stdout.splitlines()[-1].split()) == 7 and float(done.stdout.splitlines()[-1].split()[-1]) == 0.0
    five = subprocess.run([*cmd[:4], *map(str, np.delete(q, 2).tolist()), *cmd[10:]], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert five.returncode == 2 and five.stderr.strip() == f"mp-rbfn predict: error: {WRONG_5_FOR_A0}"
