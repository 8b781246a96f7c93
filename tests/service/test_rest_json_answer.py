"""The JSON answer of POST /v1/trajectories on every path a batch can take through a real server: one call on the
event loop (<= SPLIT_ROWS), slices split across threads from the event loop (<= INLINE_ROWS), from the onnxruntime
thread beside the classifier (larger). Whatever the path, the answer is what the OpenAPI document promises
(TrajectoriesResponse: its fields, no others), with the shapes of the contract and the numbers of bare
onnxruntime, the served domain, the classifier and the kinematic check."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.kernel.contract import QUERY_FIELDS, STATE_ORDER, TIME_GRID
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.core.dataplane import INLINE_ROWS
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.core.kinematics import kinematic_violation
from mp_rbfn.service.core.sessions import SPLIT_ROWS
from mp_rbfn.service.registry import Registry
from mp_rbfn.service.transports.schemas import TrajectoriesResponse

from .conftest import CLASSIFIER, MODEL, Server, publish_classifier_small, publish_small, sample_queries, start_server

SIZES = (1, 50, SPLIT_ROWS, SPLIT_ROWS + 1, INLINE_ROWS, INLINE_ROWS + 1)


@pytest.fixture(scope="module")
def registry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("json-answer-models")
    publish_small(root, seed=11)
    publish_classifier_small(root, seed=12)
    return root


@pytest.fixture(scope="module")
def srv(registry: Path) -> Iterator[Server]:
    server = start_server(registry, "--threads", "2")  # two threads: batches above SPLIT_ROWS are split
    yield server
    assert server.stop() == 0


def _bare(path: Path, output: str, q: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(path.read_bytes(), providers=["CPUExecutionProvider"])
    out: np.ndarray = session.run([output], {"queries": q})[0]
    return out


def _response_schema(document: dict[str, Any]) -> dict[str, Any]:
    """The schema the OpenAPI document gives for a 200 JSON answer of POST /v1/trajectories, $ref resolved."""
    schema = document["paths"]["/v1/trajectories"]["post"]["responses"]["200"]["content"]["application/json"]["schema"]
    name = schema["$ref"].rsplit("/", 1)[1]
    resolved: dict[str, Any] = document["components"]["schemas"][name]
    return resolved


@pytest.mark.parametrize("n", SIZES)
def test_the_json_answer_is_the_documented_one_with_onnxruntimes_numbers(srv: Server, registry: Path, n: int) -> None:
    q = sample_queries(n, seed=n)
    r = httpx.post(f"{srv.http_url}/v1/trajectories", json={"queries": q.tolist()}, timeout=60)
    assert r.status_code == 200 and r.headers["content-type"] == "application/json", r.text
    body = r.json()

    schema = _response_schema(httpx.get(f"{srv.http_url}/openapi.json").json())
    # every documented field but accelerations, which come only when asked (issue 25)
    assert set(body) | {"accelerations"} == set(schema["properties"]) == set(TrajectoriesResponse.model_fields)
    assert set(schema["required"]) <= set(body)
    TrajectoriesResponse.model_validate(body)  # every field of the documented type

    want = _bare(registry / MODEL / "1" / "model.onnx", "trajectories", q)
    threshold = float(Registry(registry).load(CLASSIFIER).manifest["threshold"])
    assert (body["model"], body["version"]) == (MODEL, 1)
    assert body["time"] == [round(float(t), 6) for t in TIME_GRID] and body["states"] == list(STATE_ORDER)
    assert "query_fields" not in body and len(QUERY_FIELDS) == 5
    trajectories = np.array(body["trajectories"], dtype=np.float32)
    assert trajectories.shape == (n, 31, 5)
    # float32 numbers in their shortest form read back to the very values onnxruntime gave
    np.testing.assert_array_equal(trajectories, want)
    assert body["in_domain"] == InputDomain().contains(q).tolist()
    np.testing.assert_array_equal(
        np.array(body["p_feasible"], dtype=np.float32),
        _bare(registry / CLASSIFIER / "1" / "model.onnx", "p_feasible", q),
    )
    np.testing.assert_array_equal(
        np.array(body["kinematic_violation"], dtype=np.float32), kinematic_violation(want, vehicle=PAPER)
    )
    assert body["feasibility"] == {"model": CLASSIFIER, "version": 1, "threshold": threshold}
