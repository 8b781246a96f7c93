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


# Issue 26: far away (xf = 1e20) the classifier's float32 arithmetic gave NaN, served as null; beyond r_max(v0) and at a
# start that breaks the lateral limit at t = 0 (8 m/s, delta0 = -0.2: 4.99 m/s^2) the OCP provably has no solution.
IMPOSSIBLE = [[10.0, 0.0, 1e20, 2.0, 0.16], [10.0, 0.0, 3e38, -3e38, 0.0], [8.0, -0.2, 20.0, -6.0, -0.8],
              [10.0, 0.0, 200.0, 0.0, 0.0]]  # fmt: skip


def _outside_but_reachable(n: int) -> np.ndarray:
    """Domain queries turned to a final heading beyond the domain's 1.6 rad: in_domain false, nothing impossible."""
    q = sample_queries(n, seed=11)
    q[:, 4] = np.where(q[:, 4] >= 0, 2.2, -2.2)
    return q


def test_p_feasible_is_a_number_and_never_above_the_threshold_outside_the_domain(
    srv: Server, registry: Path, THRESHOLD: float
) -> None:
    outside = _outside_but_reachable(300)
    bare = _bare(registry / CLASSIFIER / "1" / "model.onnx", "p_feasible", outside)
    assert (bare >= THRESHOLD).sum() > 50  # the classifier alone calls many of them feasible
    cap = np.nextafter(np.float32(THRESHOLD), np.float32(0))
    body = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": IMPOSSIBLE}).json()
    assert body["p_feasible"] == [0.0] * len(IMPOSSIBLE) and body["in_domain"] == [False] * len(IMPOSSIBLE)
    with RestClient(srv.http_url, binary_threshold=100) as rest, GrpcClient(srv.grpc_target) as client:
        for r in (rest.predict(IMPOSSIBLE), client.predict(IMPOSSIBLE)):
            assert r.p_feasible is not None and r.p_feasible.tolist() == [0.0] * len(IMPOSSIBLE)
        for r in (rest.predict(outside), rest.predict(outside[:50]), client.predict(outside)):
            n = len(r.trajectories)
            assert r.p_feasible is not None and not r.in_domain.any() and (r.p_feasible < THRESHOLD).all()
            np.testing.assert_allclose(r.p_feasible, np.minimum(bare[:n], cap), atol=1e-6)  # below the cap: as is
            assert not r.feasible.any()
        # A grid with its out-of-domain points and feasible_only: none of them passes as feasible.
        grid = rest.grid(10.0, 0.0, xf=(3.0, 30.0, 3.0), yf=(-6.0, 6.0, 1.0), thetaf=(1.5, 2.3, 0.16),
                         in_domain_only=False, version=2)  # fmt: skip
        assert grid.p_feasible is not None and grid.queries is not None and not grid.in_domain.all()
        assert (grid.p_feasible[~grid.in_domain] < THRESHOLD).all()
        kept = rest.grid(10.0, 0.0, xf=(3.0, 30.0, 3.0), yf=(-6.0, 6.0, 1.0), thetaf=(1.5, 2.3, 0.16),
                         in_domain_only=False, feasible_only=True, version=2)  # fmt: skip
        assert kept.in_domain.all() and len(kept.trajectories) > 0
    oip = {"inputs": [{"name": "queries", "datatype": "FP32", "shape": [4, 5], "data": np.ravel(IMPOSSIBLE).tolist()}],
           "outputs": [{"name": "p_feasible"}]}  # fmt: skip
    assert httpx.post(f"{srv.http_url}/v2/models/{MODEL}/infer", json=oip).json()["outputs"][0]["data"] == [0.0] * 4


def test_a_classifier_whose_own_data_covers_a_query_keeps_its_answer_there(tmp_path: Path) -> None:
    """ "Unless the data shows it": a classifier whose manifest records its training data's support (final
    headings to 2.5 rad here) answers as it is where the trajectory model's domain ends (1.6 rad)."""
    from mp_rbfn.kernel.contract import steering_support
    from mp_rbfn.service.registry import publish

    from .conftest import small_classifier

    publish_small(tmp_path, seed=1)
    seen = sample_queries(2000, seed=3)
    support = {"rule": "data-support-v1", "thetaf_rad": [-2.5, 2.5], "steering_support": steering_support(seen),
               "data_extent": {"thetaf": [-2.5, 2.5]}}  # fmt: skip
    onnx_bytes = small_classifier(5)[0]
    manifest = {"kind": "feasibility", "threshold": 0.5, "architecture": {}, "time_grid_s": [], "state_order": [],
                "vehicle": {}, "ocp_weights": {}, "training_data": {}, "metrics": {}, "training_time_s": 0.0,
                "library_versions": {}, "input_domain": support}  # fmt: skip
    publish(tmp_path, CLASSIFIER, onnx_bytes, manifest)
    outside = _outside_but_reachable(200)
    bare = _bare(tmp_path / CLASSIFIER / "1" / "model.onnx", "p_feasible", outside)
    with start_server(tmp_path) as server, RestClient(server.http_url) as rest:
        r = rest.predict(outside)
        assert not r.in_domain.any() and r.p_feasible is not None
        np.testing.assert_allclose(r.p_feasible, bare, atol=1e-6)
        assert rest.predict(IMPOSSIBLE).p_feasible.tolist() == [0.0] * len(IMPOSSIBLE)  # a proof beats any data


def test_an_empty_grid_is_an_answer_with_its_reason(srv: Server) -> None:
    """No point in the domain (the start breaks the lateral limit) and every point dropped by feasible_only: both a
    200 with N = 0 and ``empty_reason``, on every route (issue 26: the first was a 400 that did not say why)."""
    impossible_start = {"v0": 25.0, "delta0": 0.5}
    all_dropped = {"v0": 10.0, "xf": (200.0, 210.0, 3.0), "yf": (0.0, 0.0, 1.0), "thetaf": (0.0, 0.0, 0.1),
                   "in_domain_only": False, "feasible_only": True}  # fmt: skip
    body = httpx.post(f"{srv.http_url}/v1/trajectories/grid", json=impossible_start)
    assert body.status_code == 200 and body.json()["queries"] == [] and body.json()["trajectories"] == []
    assert "breaks the lateral-acceleration limit at t = 0" in body.json()["empty_reason"]
    full = httpx.post(f"{srv.http_url}/v1/trajectories/grid", json={"v0": 10.0}).json()
    assert full["empty_reason"] is None and len(full["queries"]) > 0
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client, client.stream() as stream:
        for source in (rest, client, stream):
            r = source.grid(**impossible_start)
            assert len(r.trajectories) == 0 and r.empty_reason is not None
            assert "v0^2 tan|delta0| / wheelbase = 131 m/s^2 > 4.9 m/s^2" in r.empty_reason
            r = source.grid(**all_dropped)  # type: ignore[arg-type]
            assert len(r.trajectories) == 0 and r.dropped == {"p_feasible": 4, "kinematic_violation": 0}
            assert r.empty_reason is not None and "feasible_only dropped every one of the grid's 4 points" in (
                r.empty_reason
            )
            assert source.grid(10.0).empty_reason is None


def test_the_oip_carries_in_domain_as_a_bool_output(srv: Server) -> None:
    import tritonclient.grpc as tgrpc
    import tritonclient.http as thttp

    q = np.concatenate([sample_queries(10, seed=9), _outside_but_reachable(5)])
    with RestClient(srv.http_url) as rest:
        want = rest.predict(q).in_domain
    assert want.any() and not want.all()
    for module, url in ((thttp, srv.http_url.removeprefix("http://")), (tgrpc, srv.grpc_target)):
        client = module.InferenceServerClient(url)
        meta = client.get_model_metadata(MODEL)
        outputs = meta["outputs"] if isinstance(meta, dict) else [
            {"name": o.name, "datatype": o.datatype} for o in meta.outputs
        ]  # fmt: skip
        assert {"name": "in_domain", "datatype": "BOOL"} in [{k: o[k] for k in ("name", "datatype")} for o in outputs]
        inp = module.InferInput("queries", [15, 5], "FP32")
        inp.set_data_from_numpy(q)
        res = client.infer(MODEL, [inp], outputs=[module.InferRequestedOutput("in_domain")])
        got = res.as_numpy("in_domain")
        assert got.dtype == np.bool_ and got.tolist() == want.tolist()
    oip = {"inputs": [{"name": "queries", "datatype": "FP32", "shape": [15, 5], "data": q.ravel().tolist()}],
           "outputs": [{"name": "in_domain"}]}  # fmt: skip
    (out,) = httpx.post(f"{srv.http_url}/v2/models/{MODEL}/infer", json=oip).json()["outputs"]
    assert out["datatype"] == "BOOL" and out["data"] == want.tolist()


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
    assert (
        short.status_code == 400
        and short.json()["error"] == "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"
    )
    with RestClient(srv.http_url) as rest, GrpcClient(srv.grpc_target) as client:
        for r in (rest.predict(row), rest.predict(named), client.predict(row), client.predict([named])):
            assert r.trajectories.shape == (1, 31, 5)
            np.testing.assert_allclose(r.trajectories[0], a["trajectories"][0], atol=1e-6)
        with pytest.raises(ServiceError) as err:  # the width is the client's to check; the range the server's
            rest.predict([[1.0, 2.0, 3.0, 4.0, 5.0]], strict=True)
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
