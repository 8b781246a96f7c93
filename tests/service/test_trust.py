"""Answers a planner can trust (SPEC): p_feasible and kinematic_violation on every prediction route, feasible_only
grids, the version policy as the server shows it, and the API as a planner reads it (OpenAPI, /docs offline,
queries as objects, flat single queries in the clients). Real servers on loopback, real onnxruntime."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.clients.grpc_client import GrpcClient
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError
from mp_rbfn.service.core.kinematics import KINEMATIC_TOLERANCE, kinematic_violation
from mp_rbfn.service.registry import PromotionRefused, Registry, promote

from .conftest import CLASSIFIER, MODEL, Server, publish_classifier_small, publish_small, sample_queries, start_server


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("trust-models")
    good = {"position_m": 0.1, "velocity_m_s": 0.1, "heading_rad": 0.01}
    publish_small(root, seed=1, test_metrics=good)  # version 1: random trajectories that break the constraints
    publish_small(root, seed=1, test_metrics=good, weight_std=0.0)  # version 2: kinematic_violation 0
    promote(root, MODEL, 1)
    publish_classifier_small(root, seed=5, feasible_accepted=0.99, infeasible_rejected=0.9)
    return root


@pytest.fixture(scope="module")
def THRESHOLD(registry: Path) -> float:
    return float(Registry(registry).load(CLASSIFIER).manifest["threshold"])


@pytest.fixture(scope="module")
def srv(registry: Path) -> Iterator[Server]:
    server = start_server(registry, "--poll-interval-s", "0.2")
    yield server
    assert server.stop() == 0


def _bare(path: Path, output: str, q: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(path.read_bytes(), providers=["CPUExecutionProvider"])
    out: np.ndarray = session.run([output], {"queries": np.asarray(q, np.float32)})[0]
    return out


def test_every_prediction_route_carries_p_feasible_and_kinematic_violation(
    srv: Server, registry: Path, THRESHOLD: float
) -> None:
    q = sample_queries(400, seed=7)
    want_p = _bare(registry / CLASSIFIER / "1" / "model.onnx", "p_feasible", q)
    want_v = kinematic_violation(_bare(registry / MODEL / "1" / "model.onnx", "trajectories", q), vehicle=PAPER)
    assert want_v.max() > KINEMATIC_TOLERANCE  # random weights: some trajectories break the constraints
    with RestClient(srv.http_url, binary_threshold=100) as rest:
        for r in (rest.predict(q), rest.predict(q[:50])):  # raw and JSON request bodies
            n = len(r.trajectories)
            np.testing.assert_allclose(r.p_feasible, want_p[:n], atol=1e-6)
            np.testing.assert_allclose(r.kinematic_violation, want_v[:n], atol=1e-6)
            assert r.feasibility == (CLASSIFIER, 1, THRESHOLD)
    body = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": q[:3].tolist()}).json()
    np.testing.assert_allclose(body["p_feasible"], want_p[:3], atol=1e-6)
    np.testing.assert_allclose(body["kinematic_violation"], want_v[:3], atol=1e-6)
    assert body["feasibility"] == {"model": CLASSIFIER, "version": 1, "threshold": THRESHOLD}
    with GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for r in (client.predict(q), stream.predict(q)):
            np.testing.assert_allclose(r.p_feasible, want_p, atol=1e-6)
            np.testing.assert_allclose(r.kinematic_violation, want_v, atol=1e-6)
            assert r.feasibility == (CLASSIFIER, 1, THRESHOLD)


def test_the_oip_returns_the_extra_outputs_only_when_asked(srv: Server, registry: Path) -> None:
    import tritonclient.grpc as tgrpc
    import tritonclient.http as thttp

    q = sample_queries(20, seed=8)
    want_p = _bare(registry / CLASSIFIER / "1" / "model.onnx", "p_feasible", q)
    plain = {"inputs": [{"name": "queries", "datatype": "FP32", "shape": [20, 5], "data": q.ravel().tolist()}]}
    r = httpx.post(f"{srv.http_url}/v2/models/{MODEL}/infer", json=plain).json()
    assert [o["name"] for o in r["outputs"]] == ["trajectories"]
    asked = {**plain, "outputs": [{"name": "p_feasible"}, {"name": "trajectories"}, {"name": "kinematic_violation"}]}
    r = httpx.post(f"{srv.http_url}/v2/models/{MODEL}/infer", json=asked).json()
    assert [o["name"] for o in r["outputs"]] == ["p_feasible", "trajectories", "kinematic_violation"]
    np.testing.assert_allclose(r["outputs"][0]["data"], want_p, atol=1e-6)
    bad = {**plain, "outputs": [{"name": "nope"}]}
    r2 = httpx.post(f"{srv.http_url}/v2/models/{MODEL}/infer", json=bad)
    assert r2.status_code == 400 and "p_feasible" in r2.json()["error"]
    # The stock clients: binary over HTTP and gRPC.
    for module, url in ((thttp, srv.http_url.removeprefix("http://")), (tgrpc, srv.grpc_target)):
        client = module.InferenceServerClient(url)
        inp = module.InferInput("queries", [20, 5], "FP32")
        inp.set_data_from_numpy(q)
        outs = [module.InferRequestedOutput("trajectories"), module.InferRequestedOutput("p_feasible")]
        res = client.infer(MODEL, [inp], outputs=outs)
        np.testing.assert_allclose(res.as_numpy("p_feasible"), want_p, atol=1e-6)
        assert res.as_numpy("kinematic_violation") is None
        assert res.as_numpy("trajectories").shape == (20, 31, 5)


def test_feasible_only_grids_drop_what_the_classifier_rejects_and_what_breaks_the_constraints(
    srv: Server, THRESHOLD: float
) -> None:
    kwargs: dict[str, Any] = {"v0": 12.0, "delta0": 0.02, "origin": (5.0, -2.0, 0.3), "xf": (0.0, 45.0, 3.0),
                              "yf": (-12.0, 12.0, 1.0), "thetaf": (-0.8, 0.8, 0.16)}  # fmt: skip
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for version, kinematic_drops in ((2, False), (1, True)):
            everything = rest.grid(**kwargs, version=version)
            assert everything.p_feasible is not None and everything.kinematic_violation is not None
            accepted = everything.p_feasible >= THRESHOLD
            keep = accepted & (everything.kinematic_violation <= KINEMATIC_TOLERANCE)
            assert 0 < accepted.sum() < len(accepted)  # the classifier drops some and keeps some
            assert (keep.sum() < accepted.sum()) == kinematic_drops  # version 1 breaks the constraints
            for r in (rest.grid(**kwargs, version=version, feasible_only=True),
                      stream.grid(**kwargs, version=version, feasible_only=True)):  # fmt: skip
                assert r.queries is not None and r.p_feasible is not None and r.kinematic_violation is not None
                np.testing.assert_array_equal(r.queries, everything.queries[keep])
                np.testing.assert_array_equal(r.trajectories, everything.trajectories[keep])
                assert (r.p_feasible >= THRESHOLD).all() and (r.kinematic_violation <= KINEMATIC_TOLERANCE).all()
                assert r.dropped == {"p_feasible": int((~accepted).sum()),
                                     "kinematic_violation": int((accepted & ~keep).sum())}  # fmt: skip
    body = {"v0": 12.0, "delta0": 0.02, "feasible_only": True, "version": 2}
    r = httpx.post(f"{srv.http_url}/v1/trajectories/grid", json=body)
    assert r.status_code == 200 and r.json()["dropped"]["p_feasible"] > 0
    assert min(r.json()["p_feasible"]) >= THRESHOLD


def test_publishing_never_changes_the_default_promote_does_and_refuses_worse(srv: Server, registry: Path) -> None:
    def described() -> dict[str, Any]:
        return httpx.get(f"{srv.http_url}/v1/models/{MODEL}").json()

    assert described()["default"]["version"] == 1 and described()["default"]["why"] == "promoted"
    worse = publish_small(registry, seed=2, test_metrics={"position_m": 0.5, "velocity_m_s": 0.1, "heading_rad": 0.01})
    _wait(lambda: described()["versions"] == [1, 2, worse])
    r = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]]}).json()
    assert r["version"] == 1  # published, loaded, not the default
    with pytest.raises(PromotionRefused, match="position_m"):
        promote(registry, MODEL, worse)
    cli = [sys.executable, "-m", "mp_rbfn.cli", "promote", MODEL, str(worse), "--models-dir", str(registry)]
    refused = subprocess.run(cli, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "--force" in refused.stderr and len(refused.stderr.splitlines()) == 1
    assert subprocess.run([*cli, "--force"], capture_output=True, text=True, timeout=60).returncode == 0
    _wait(lambda: described()["default"]["version"] == worse)
    d = described()
    assert d["default"]["forced"] and d["default"]["previous"] == 1 and d["manifest"]["version"] == worse
    r = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]]}).json()
    assert r["version"] == worse
    promote(registry, MODEL, 1)  # the rollback: promote the earlier version (better metrics: no force needed)
    _wait(lambda: described()["default"]["version"] == 1)
    assert Registry(registry).default(MODEL).previous == worse
    assert "default of mp-rbfn: version 1 (promoted)" in srv.log_text()


def test_the_openapi_document_resolves_and_documents_every_status(srv: Server) -> None:
    doc = httpx.get(f"{srv.http_url}/openapi.json").json()
    refs: list[str] = []

    def walk(node: object) -> None:
        if isinstance(node, dict):
            if isinstance(node.get("$ref"), str):
                refs.append(node["$ref"])
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    assert refs and all(ref.startswith("#/components/schemas/") for ref in refs)
    assert all(ref.removeprefix("#/components/schemas/") in doc["components"]["schemas"] for ref in refs)
    post = doc["paths"]["/v1/trajectories"]["post"]
    assert post["requestBody"]["required"] is True
    assert {"200", "400", "404", "406", "413", "415", "503"} <= set(post["responses"]) and "422" not in post[
        "responses"
    ]
    grid = doc["paths"]["/v1/trajectories/grid"]["post"]
    assert grid["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/GridResponse")
    schemas = doc["components"]["schemas"]
    assert "feasible_only" in schemas["GridBody"]["properties"]
    assert "[m/s]" in schemas["QueryObject"]["properties"]["v0"]["description"]
    assert schemas["QueryObject"]["properties"]["v0"]["maximum"] == 28.0
    assert "p_feasible" in schemas["TrajectoriesResponse"]["properties"]
    for path, methods in doc["paths"].items():
        for op in methods.values():
            assert "200" in op["responses"] and "422" not in op["responses"], path


def test_docs_are_served_from_bundled_assets(srv: Server) -> None:
    html = httpx.get(f"{srv.http_url}/docs").text
    assert "cdn." not in html and "http://" not in html.replace("http://www.w3.org", "")
    assert "https://" not in html
    for asset in ("/docs-static/swagger-ui-bundle.js", "/docs-static/swagger-ui.css"):
        assert asset in html
        r = httpx.get(srv.http_url + asset)
        assert r.status_code == 200 and len(r.content) > 10_000
    assert "/docs-static/redoc.standalone.js" in httpx.get(f"{srv.http_url}/redoc").text


def test_queries_as_objects_and_flat_single_queries(srv: Server) -> None:
    row = [10.0, 0.0, 30.0, 2.0, 0.16]
    named = dict(zip(("v0", "delta0", "xf", "yf", "thetaf"), row, strict=True))
    url = f"{srv.http_url}/v1/trajectories"
    a = httpx.post(url, json={"queries": [row]}).json()
    b = httpx.post(url, json={"queries": [{**named}, row]}).json()
    assert b["trajectories"][0] == a["trajectories"][0] == b["trajectories"][1]
    bad = httpx.post(url, json={"queries": [{"v0": 10.0, "delta0": 0.0, "xf": 30.0, "yf": 2.0}]})
    assert bad.status_code == 400 and "thetaf" in bad.json()["error"] and "list" not in bad.json()["error"]
    short = httpx.post(url, json={"queries": [[1, 2, 3, 4]]})
    assert short.status_code == 400 and short.json()["error"].startswith("queries.0: List should have at least 5")
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client:
        for r in (rest.predict(row), rest.predict(named), client.predict(row), client.predict([named])):
            assert r.trajectories.shape == (1, 31, 5)
            np.testing.assert_allclose(r.trajectories[0], a["trajectories"][0], atol=1e-6)
        with pytest.raises(ServiceError) as err:
            rest.predict([[1.0, 2.0]])
        assert err.value.status == 400


def test_predict_cli_without_a_server_prints_one_line() -> None:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "predict", "10", "0", "30", "2", "0.16", "--url", "http://127.0.0.1:9"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and done.stdout == ""
    assert len(done.stderr.strip().splitlines()) == 1 and "mp-rbfn serve" in done.stderr


def test_predict_cli_prints_no_httpx_lines_and_the_new_fields(srv: Server) -> None:
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "predict", "10", "0", "30", "2", "0.16", "--url", srv.http_url]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert "httpx" not in done.stderr and "HTTP Request" not in done.stderr
    assert "p_feasible" in done.stdout and "kinematic violation" in done.stdout


def _wait(predicate: Any, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("timed out")
        time.sleep(0.05)
