"""Raw float32 REST requests (``Content-Type: application/octet-stream``) honour their query parameters against a
real server: ``model`` and ``version`` pick the version that answers, ``origin`` moves the answer into the global
frame, ``strict`` refuses out-of-domain batches; each answer checked against bare onnxruntime."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.service.core.geometry import Pose, to_global

from .conftest import MODEL, Server, publish_small, sample_queries, start_server

RAW = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}
N = 7


@pytest.fixture(scope="module")
def two_versions(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Server, Path]]:
    root = tmp_path_factory.mktemp("raw-params")
    publish_small(root, seed=11)
    publish_small(root, seed=12)
    srv = start_server(root)
    yield srv, root
    assert srv.stop() == 0


def reference(root: Path, version: int, queries: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession((root / MODEL / str(version) / "model.onnx").read_bytes())
    out: np.ndarray = session.run(None, {"queries": queries})[0]
    return out


def post(srv: Server, params: dict[str, str], queries: np.ndarray) -> httpx.Response:
    return httpx.post(f"{srv.http_url}/v1/trajectories", params=params, content=queries.tobytes(), headers=RAW)


def trajectories(r: httpx.Response) -> np.ndarray:
    assert r.status_code == 200, r.text
    assert r.headers["X-Layout"] == "trajectories,in_domain,p_feasible,kinematic_violation"
    return np.frombuffer(r.content[: N * 31 * 5 * 4], "<f4").reshape(N, 31, 5)


def test_version_and_model_pick_the_answering_version(two_versions: tuple[Server, Path]) -> None:
    srv, root = two_versions
    q = sample_queries(N, seed=3)
    for params, version in [({}, 2), ({"version": "1"}, 1), ({"version": "2", "model": MODEL}, 2)]:
        r = post(srv, params, q)
        assert r.headers["X-Model"] == MODEL and r.headers["X-Model-Version"] == str(version)
        np.testing.assert_allclose(trajectories(r), reference(root, version, q), atol=1e-5)
    assert not np.allclose(reference(root, 1, q), reference(root, 2, q))  # the versions differ: the pick matters
    missing = post(srv, {"model": "nope"}, q)
    assert missing.status_code == 404 and "nope" in missing.json()["error"]
    assert post(srv, {"version": "3"}, q).status_code == 404


def test_origin_moves_the_answer_into_the_global_frame(two_versions: tuple[Server, Path]) -> None:
    srv, root = two_versions
    q = sample_queries(N, seed=4)
    got = trajectories(post(srv, {"origin": "100,-20.5,1.2", "version": "1"}, q))
    want = to_global(reference(root, 1, q).copy(), Pose(100.0, -20.5, 1.2))
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert got[:, 0, 0] == pytest.approx(100.0) and got[:, 0, 4] == pytest.approx(1.2)


def test_strict_refuses_a_batch_with_an_out_of_domain_query(two_versions: tuple[Server, Path]) -> None:
    srv, _ = two_versions
    q = sample_queries(N, seed=5)
    q[3] = [10.0, 0.0, 500.0, 0.0, 0.0]  # far beyond r_max(10 m/s)
    flagged = post(srv, {"strict": "false"}, q)
    assert flagged.status_code == 200 and flagged.headers["X-In-Domain-Count"] == str(N - 1)
    in_domain = np.frombuffer(flagged.content[N * 31 * 5 * 4 : N * 31 * 5 * 4 + N], np.uint8)
    assert in_domain.tolist() == [1, 1, 1, 0, 1, 1, 1]
    refused = post(srv, {"strict": "true"}, q)
    assert refused.status_code == 400 and "strict=false" in refused.json()["error"]
    assert post(srv, {"strict": "yes"}, np.delete(q, 3, axis=0)).status_code == 200
