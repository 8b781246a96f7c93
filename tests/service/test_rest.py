# ruff: noqa: E501  (the bad-input table reads best one case a line)
"""REST against the real server on loopback: v1 (JSON and binary), grid, models, v2 with tritonclient, metrics,
and every kind of bad input."""

from __future__ import annotations

import io
import re
from collections.abc import Callable

import httpx
import numpy as np
import orjson
import pytest

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.clients.rest_client import RestClient, ServiceError
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.core.kinematics import kinematic_violation

from .conftest import MODEL, Server, sample_queries

WIDTH_4 = "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"  # a 4-wide query's one message

Reference = Callable[[np.ndarray], np.ndarray]


def test_json_predict_matches_bare_onnxruntime(server: Server, reference: Reference) -> None:
    q = sample_queries(50)
    r = httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": q.tolist()})
    assert r.status_code == 200
    body = r.json()
    assert body["model"] == MODEL and body["version"] == 1
    assert body["states"] == ["x", "y", "v", "delta", "theta"] and len(body["time"]) == 31 and body["time"][-1] == 3.0
    # float32 numbers written in their shortest form: they read back to the same float32 values
    np.testing.assert_array_equal(np.array(body["trajectories"], dtype=np.float32), reference(q))
    assert body["in_domain"] == InputDomain().contains(q).tolist()


@pytest.mark.parametrize("accept", ["application/octet-stream", "application/x-npz"])
@pytest.mark.parametrize("send", ["json", "raw", "npy"])
def test_binary_encodings_carry_the_same_numbers(server: Server, reference: Reference, accept: str, send: str) -> None:
    q = sample_queries(300, seed=2)
    url = f"{server.http_url}/v1/trajectories"
    if send == "json":
        r = httpx.post(url, json={"queries": q.tolist()}, headers={"Accept": accept})
    elif send == "raw":
        r = httpx.post(url, content=q.tobytes(), headers={"Accept": accept, "Content-Type": "application/octet-stream"})
    else:
        buf = io.BytesIO()
        np.save(buf, q)
        r = httpx.post(url, content=buf.getvalue(), headers={"Accept": accept, "Content-Type": "application/x-npy"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == accept and r.headers["x-shape"] == "300,31,5"
    if accept == "application/octet-stream":
        assert r.headers["x-layout"] == "trajectories,in_domain,p_feasible,kinematic_violation"
        assert len(r.content) == 300 * (155 * 4 + 1 + 4 + 4)
        traj = np.frombuffer(r.content, "<f4", count=300 * 155).reshape(300, 31, 5)
        in_domain = np.frombuffer(r.content, np.uint8, count=300, offset=300 * 155 * 4).astype(bool)
        violation = np.frombuffer(r.content, "<f4", offset=300 * (155 * 4 + 1 + 4))
        np.testing.assert_array_equal(violation, kinematic_violation(reference(q), vehicle=PAPER))
    else:
        with np.load(io.BytesIO(r.content)) as z:
            traj, in_domain = z["trajectories"], z["in_domain"]
            assert {"p_feasible", "kinematic_violation"} <= set(z.files)
    np.testing.assert_array_equal(traj, reference(q))
    np.testing.assert_array_equal(in_domain, InputDomain().contains(q))


def test_an_npy_answer_is_refused_with_a_pointer_to_npz_and_raw(server: Server) -> None:
    """One .npy array would carry the trajectories without the trust fields (issue 26): 406 naming the two encodings
    that carry them all; an Accept list naming npz after npy gets npz."""
    url = f"{server.http_url}/v1/trajectories"
    r = httpx.post(url, json={"queries": [[10, 0, 30, 2, 0.16]]}, headers={"Accept": "application/x-npy"})
    assert r.status_code == 406 and "application/x-npz" in r.json()["error"]
    assert "application/octet-stream" in r.json()["error"] and "p_feasible" in r.json()["error"]
    both = httpx.post(url, json={"queries": [[10, 0, 30, 2, 0.16]]},
                      headers={"Accept": "application/x-npy, application/x-npz"})  # fmt: skip
    assert both.status_code == 200 and both.headers["content-type"] == "application/x-npz"


def test_the_python_client_and_an_origin_pose(server: Server, reference: Reference) -> None:
    q = sample_queries(1000, seed=3)
    x0, y0, th0 = 100.0, -20.0, 0.7
    with RestClient(server.http_url) as client:
        local = client.predict(q)  # binary both ways (above the client's threshold)
        world = client.predict(q[:10], origin=(x0, y0, th0))  # JSON request
    np.testing.assert_array_equal(local.trajectories, reference(q))
    ref = reference(q[:10]).astype(np.float64)
    c, s = np.cos(th0), np.sin(th0)
    np.testing.assert_allclose(world.trajectories[..., 0], x0 + c * ref[..., 0] - s * ref[..., 1], atol=1e-4)
    np.testing.assert_allclose(world.trajectories[..., 1], y0 + s * ref[..., 0] + c * ref[..., 1], atol=1e-4)
    np.testing.assert_allclose(world.trajectories[..., 4], ref[..., 4] + th0, atol=1e-5)
    np.testing.assert_allclose(world.trajectories[..., 2:4], ref[..., 2:4], atol=1e-6)


def test_the_grid_request_builds_the_papers_grid(server: Server, reference: Reference) -> None:
    with RestClient(server.http_url) as client:
        grid = client.grid(v0=5.0, delta0=0.1)
        narrow = client.grid(v0=5.0, delta0=0.1, xf=(0, 90, 3), yf=(-5, 5, 1), thetaf=(0, 0, 1), in_domain_only=False)
    assert grid.queries is not None and narrow.queries is not None
    q = grid.queries
    assert (q[:, 0] == 5.0).all() and np.allclose(q[:, 1], 0.1) and grid.in_domain.all()
    assert np.allclose(np.unique(np.round(q[:, 4], 4)), np.round(np.linspace(-1.6, 1.6, 21), 4))
    assert np.allclose(np.unique(q[:, 2]) % 3.0, 0.0, atol=1e-4) and len(q) > 1000
    np.testing.assert_array_equal(grid.trajectories, reference(q))
    assert len(narrow.queries) == 31 * 11 and not narrow.in_domain.all() and narrow.in_domain.any()


def test_models_and_manifests(server: Server) -> None:
    with RestClient(server.http_url) as client:
        assert client.models() == [{"name": MODEL, "kind": "trajectories", "versions": [1], "newest": 1, "default": 1,
                                    "vehicle": PAPER.as_dict(), "query_fields": ["v0", "delta0", "xf", "yf", "thetaf"],
                                    "ocp_variant": "free-a0", "outputs": ["trajectories", "accelerations"]}]  # fmt: skip
        manifest = client.manifest(MODEL)
        assert manifest["version"] == 1 and client.manifest(MODEL, 1)["sha256"] == manifest["sha256"]
    assert httpx.get(f"{server.http_url}/docs").status_code == 200
    assert "/v1/trajectories" in httpx.get(f"{server.http_url}/openapi.json").json()["paths"]


def test_v2_with_the_stock_tritonclient(server: Server, reference: Reference) -> None:
    import tritonclient.http as triton

    client = triton.InferenceServerClient(server.http_url.removeprefix("http://"))
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready(MODEL)
    assert client.is_model_ready(MODEL, "1") and not client.is_model_ready("nope")
    meta = client.get_model_metadata(MODEL)
    assert meta["inputs"][0]["name"] == "queries" and meta["outputs"][0]["shape"] == [-1, 31, 5]
    assert "binary_tensor_data" in client.get_server_metadata()["extensions"]
    q = sample_queries(200, seed=4)
    for binary in (True, False):
        inp = triton.InferInput("queries", list(q.shape), "FP32")
        inp.set_data_from_numpy(q, binary_data=binary)
        out = triton.InferRequestedOutput("trajectories", binary_data=binary)
        result = client.infer(MODEL, [inp], outputs=[out], model_version="1")
        np.testing.assert_allclose(result.as_numpy("trajectories"), reference(q), atol=1e-6)
    inp = triton.InferInput("queries", [2, 4], "FP32")
    inp.set_data_from_numpy(np.zeros((2, 4), np.float32))
    with pytest.raises(triton.InferenceServerException, match=re.escape(WIDTH_4)):
        client.infer(MODEL, [inp])


def test_metrics_count_requests_per_model_and_version(server: Server) -> None:
    httpx.post(f"{server.http_url}/v1/trajectories", json={"queries": [[10, 0, 30, 0, 0]]})
    text = httpx.get(f"{server.http_url}/metrics").text
    assert 'mprbfn_requests_total{model="mp-rbfn",transport="rest",version="1"}' in text
    assert "mprbfn_request_latency_seconds_bucket" in text and "mprbfn_inference_batch_queries_bucket" in text
    assert 'mprbfn_model_loads_total{model="mp-rbfn",outcome="loaded",version="1"} 1.0' in text


GOOD = [10.0, 0.0, 30.0, 0.0, 0.0]


@pytest.mark.parametrize(
    ("path", "kwargs", "status", "message"),
    [
        ("/v1/trajectories", {"json": {"queries": [[10, 0, 30, 0]]}}, 400, "model mp-rbfn takes 5 fields (v0, delta0, xf, yf, thetaf), got 4"),
        ("/v1/trajectories", {"json": {"queries": []}}, 400, "the batch is empty"),
        ("/v1/trajectories", {"json": {"queries": [[-1, 0, 30, 0, 0]]}}, 400, "v0 = -1.0 m/s is negative"),
        ("/v1/trajectories", {"json": {"queries": [[10, 3, 30, 0, 0]]}}, 400, "exceeds the steering limit"),
        ("/v1/trajectories", {"content": b'{"queries": [[1,0,30,0,NaN]]}'}, 400, "not valid JSON"),
        ("/v1/trajectories", {"content": b'{"queries": [[1e999, 0, 30, 0, 0]]}'}, 400, "number is infinity"),
        ("/v1/trajectories", {"content": b"{not json"}, 400, "not valid JSON"),
        ("/v1/trajectories", {"json": {"queries": [GOOD], "model": "nope"}}, 404, "unknown model 'nope'"),
        ("/v1/trajectories", {"json": {"queries": [GOOD], "version": 9}}, 404, "no version 9"),
        ("/v1/trajectories", {"json": {"queries": [GOOD], "version": 0}}, 400, "version"),
        ("/v1/trajectories", {"json": {"queries": [GOOD], "colour": "red"}}, 400, "colour: Extra inputs"),
        ("/v1/trajectories", {"json": {"queries": [GOOD] * 50001}}, 413, "50001 queries in one request"),
        ("/v1/trajectories", {"json": {"queries": [GOOD], "strict": True, "model": None} | {"queries": [[10, 0, 500, 0, 0]]}}, 400, "outside the input domain"),
        ("/v1/trajectories", {"json": {"queries": [GOOD]}, "headers": {"Accept": "text/csv"}}, 406, "cannot answer in"),
        ("/v1/trajectories", {"content": b"abc", "headers": {"Content-Type": "text/plain"}}, 415, "cannot read"),
        ("/v1/trajectories", {"content": b"x" * 21, "headers": {"Content-Type": "application/octet-stream"}}, 400, "20 bytes each"),
        ("/v1/trajectories", {"content": np.full((1, 5), np.nan, "<f4").tobytes(), "headers": {"Content-Type": "application/octet-stream"}}, 400, "must be finite"),
        ("/v1/trajectories", {"content": b"\x00" * (5 * 1024 * 1024), "headers": {"Content-Type": "application/octet-stream"}}, 413, "exceeds"),
        ("/v1/trajectories/grid", {"json": {"v0": 5, "xf": {"min": 0, "max": 10, "step": 0}}}, 400, "xf.step"),
        ("/v1/trajectories/grid", {"json": {"v0": 50}}, 400, "exceeds v_max"),
        ("/v1/trajectories/grid", {"json": {"v0": 5, "xf": {"min": 0, "max": 1e7, "step": 0.01}}}, 413, "narrow the ranges"),
        ("/v2/models/nope/infer", {"json": {"inputs": []}}, 404, "unknown model"),
        ("/v2/models/mp-rbfn/infer", {"json": {"inputs": []}}, 400, "needs \"inputs\""),
        ("/v2/models/mp-rbfn/infer", {"json": {"inputs": [{"name": "q", "shape": [1, 5], "datatype": "FP32", "data": GOOD}]}}, 400, "unknown input 'q'"),
        ("/v2/models/mp-rbfn/infer", {"json": {"inputs": [{"name": "queries", "shape": [2, 5], "datatype": "FP32", "data": GOOD}]}}, 400, "do not fill shape"),
        ("/v2/models/mp-rbfn/infer", {"json": {"inputs": [{"name": "queries", "shape": [1, 5], "datatype": "INT8", "data": GOOD}]}}, 400, "unsupported"),
        ("/v2/models/mp-rbfn/versions/x/infer", {"json": {"inputs": []}}, 404, "not a positive integer"),
    ],
)  # fmt: skip
def test_bad_input_gets_a_clear_client_error(
    server: Server, path: str, kwargs: dict[str, object], status: int, message: str
) -> None:
    r = httpx.post(f"{server.http_url}{path}", timeout=30, **kwargs)  # type: ignore[arg-type]
    assert r.status_code == status, r.text
    error = orjson.loads(r.content)["error"]
    assert message in error, error


def test_the_client_raises_service_errors(server: Server) -> None:
    with RestClient(server.http_url) as client, pytest.raises(ServiceError, match="404: unknown model"):
        client.predict(np.array([GOOD]), model="nope")
