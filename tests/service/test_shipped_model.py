"""The shipped default model (``models/mp-rbfn/1``, promoted in ``models/mp-rbfn/default.json``) as the server loads
it: checksum, manifest content (SPEC "Model artifacts"), exact boundary conditions through onnxruntime, accuracy
against real OCP solutions (``tests/fixtures/offgrid.npz``) and the mirror symmetry y -> -y the OCP has."""

from __future__ import annotations

import functools
import json

import numpy as np
import onnxruntime as ort
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mp_rbfn.kernel.contract import (
    QUERY_FIELDS,
    REPO_MODELS_DIR,
    STATE_ORDER,
    TIME_GRID,
    VEHICLE,
    SamplingGrid,
    initial_steering_limit,
    r_max,
    r_min,
)
from mp_rbfn.service.registry import REQUIRED_MANIFEST_FIELDS, Registry
from tests.service.test_kinematics import FIXTURE

MIRROR = np.array([1, -1, 1, -1, -1], np.float32)  # queries (v0, delta0, xf, yf, thetaf); trajectories x, y, v, d, th


@functools.cache
def shipped() -> tuple[dict[str, object], ort.InferenceSession]:
    version = Registry(REPO_MODELS_DIR).load("mp-rbfn")  # the default, checksum verified
    return version.manifest, ort.InferenceSession(version.onnx_bytes, providers=["CPUExecutionProvider"])


def predict(queries: np.ndarray) -> np.ndarray:
    out: np.ndarray = shipped()[1].run(["trajectories"], {"queries": np.asarray(queries, np.float32)})[0]
    return out


@functools.cache
def ocp_solutions() -> tuple[np.ndarray, np.ndarray]:
    with np.load(FIXTURE) as data:
        return data["queries"].astype(np.float32), data["trajectories"]


def test_the_default_is_version_1_promoted() -> None:
    default = Registry(REPO_MODELS_DIR).default("mp-rbfn")
    assert (default.version, default.why, default.forced) == (1, "promoted", False)
    assert Registry(REPO_MODELS_DIR).default("mp-rbfn-feasibility").why == "promoted"


def test_the_manifest_holds_the_spec_content() -> None:
    manifest = shipped()[0]
    assert set(REQUIRED_MANIFEST_FIELDS) <= set(manifest)
    assert manifest["name"] == "mp-rbfn" and manifest["version"] == 1
    assert manifest["time_grid_s"] == pytest.approx(TIME_GRID.tolist())
    assert manifest["state_order"] == list(STATE_ORDER) and manifest["query_fields"] == list(QUERY_FIELDS)
    assert manifest["vehicle"] == VEHICLE.as_dict()
    weights = manifest["ocp_weights"]
    assert isinstance(weights, dict)
    assert weights["j_long_normalisation_m_s3"] == weights["j_lat_normalisation_m_s3"] == 10.0
    architecture = manifest["architecture"]
    assert isinstance(architecture, dict) and architecture["architecture"] == "mp-rbfn"
    domain = manifest["input_domain"]
    assert isinstance(domain, dict) and domain["v0_m_s"] == [0.0, 28.0] and domain["thetaf_rad"] == [-1.6, 1.6]
    assert domain["a_max_lat_m_s2"] == VEHICLE.a_max_lat_m_s2
    data = manifest["training_data"]
    assert isinstance(data, dict) and len(str(data["data_hash"])) == 64
    assert data["size"] == data["train"] + data["validation"] + data["test"]  # type: ignore[operator]
    assert data["generator"]["settings"]["grid"] == SamplingGrid().as_dict()  # type: ignore[index]
    assert data["generator"]["settings"]["solver"] == "fatrop"  # type: ignore[index]
    metrics = manifest["metrics"]
    assert isinstance(metrics, dict)
    test = metrics["test"]
    for key in ("position_m", "velocity_m_s", "heading_rad", "position_m_yaw_0.0", "position_m_yaw_0.8",
                "position_m_yaw_1.6"):  # fmt: skip
        assert 0 < test[key] < 1, key
    # the README's headline figures (held-out grid MPs) are the manifest's
    assert round(test["position_m"], 3) == 0.091 and round(test["velocity_m_s"], 3) == 0.110
    assert round(test["heading_rad"], 3) == 0.007
    # the recorded ONNX/PyTorch parity is inside the export's limit (PARITY_TOLERANCE = 1e-4; the weights are not
    # shipped, so it cannot be re-measured here: tests/training/test_export.py checks the check itself)
    assert 0 < metrics["onnx_parity_max_abs"] <= 1e-4
    assert set(manifest["library_versions"]) >= {"casadi", "numpy", "onnx", "onnxruntime", "torch"}  # type: ignore[arg-type]
    io = manifest["io"]
    assert io["input"] == {"dtype": "float32", "name": "queries", "shape": ["N", 5]}  # type: ignore[index]
    assert io["output"]["shape"] == ["N", 31, 5]  # type: ignore[index]


def test_the_onnx_graph_has_the_spec_io() -> None:
    session = shipped()[1]
    (inp,), (out,) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == ("queries", "tensor(float)", 5)
    assert (out.name, out.type, out.shape[1:]) == ("trajectories", "tensor(float)", [31, 5])


@st.composite
def in_domain_queries(draw: st.DrawFn) -> np.ndarray:
    rows = []
    for _ in range(draw(st.integers(1, 32))):
        v0 = draw(st.floats(0.0, 28.0))
        delta0 = draw(st.floats(-1.0, 1.0)) * float(initial_steering_limit(v0))
        radius = draw(st.floats(float(r_min(v0)), float(r_max(v0))))
        bearing = draw(st.floats(-np.pi / 2, np.pi / 2))
        rows.append([v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), draw(st.floats(-1.6, 1.6))])
    return np.asarray(rows, np.float32)


@settings(max_examples=40, deadline=None)
@given(queries=in_domain_queries())
def test_the_boundary_conditions_hold_exactly_through_onnx(queries: np.ndarray) -> None:
    out = predict(queries)
    v0, delta0, xf, yf, thetaf = queries.T
    zero = np.zeros_like(v0)
    np.testing.assert_array_equal(out[:, 0], np.stack([zero, zero, v0, delta0, zero], axis=1))
    np.testing.assert_array_equal(out[:, -1, [0, 1, 3, 4]], np.stack([xf, yf, zero, thetaf], axis=1))


def test_accuracy_against_ocp_solutions_off_the_grid() -> None:
    """docs/offgrid.md: v1 at 0.205 m mean position error over all 2055 off-grid OCP solutions, 0.43 m above 21 m/s."""
    queries, truth = ocp_solutions()
    assert len(queries) == 2055
    got = predict(queries)
    position = np.hypot(got[..., 0] - truth[..., 0], got[..., 1] - truth[..., 1])
    assert position.mean() == pytest.approx(0.205, abs=0.005)
    assert position[queries[:, 0] > 21].mean() == pytest.approx(0.425, abs=0.01)
    assert np.abs(got[..., 2] - truth[..., 2]).mean() < 0.25
    assert np.abs(got[..., 4] - truth[..., 4]).mean() < 0.02


def test_the_model_is_nearly_mirror_symmetric_as_the_ocp_is() -> None:
    # The OCP is exactly symmetric under y -> -y (tests/training/test_ocp_rules.py); the model learned it from
    # mirrored training data, so only approximately: the mirrored answer to the mirrored query is as accurate as
    # the direct one, and the two differ by less than the model's own error.
    queries, truth = ocp_solutions()
    direct = predict(queries)
    mirrored = predict(queries * MIRROR) * MIRROR
    gap = np.hypot(direct[..., 0] - mirrored[..., 0], direct[..., 1] - mirrored[..., 1]).mean()
    error = np.hypot(mirrored[..., 0] - truth[..., 0], mirrored[..., 1] - truth[..., 1]).mean()
    assert gap < 0.2 and error == pytest.approx(0.205, abs=0.01)
    # a query that is its own mirror image gets a symmetric answer (up to the same asymmetry)
    straight = predict(np.array([[10.0, 0.0, 30.0, 0.0, 0.0]], np.float32))
    assert np.abs(straight[0, :, [1, 3, 4]]).max() < 0.2


def test_the_shipped_manifest_is_valid_json_on_disk() -> None:
    path = REPO_MODELS_DIR / "mp-rbfn" / "1" / "manifest.json"
    assert json.loads(path.read_text()) == shipped()[0]
