"""The shipped models as the server loads them: ``models/mp-rbfn/5`` (the promoted default in
``models/mp-rbfn/default.json``: v4's model exported as the folded graph, v3's trajectories bit for bit with v4's a(t)
beside them), ``models/mp-rbfn/4`` (v3's trajectories, its head kept, with the accelerations output solved on
continuous-domain MPs with a(t); traced; the previous default), ``models/mp-rbfn/3`` (v2's features, its head solved
again on 1 M continuous-domain MPs), ``models/mp-rbfn/2`` (continuous-domain data) and ``models/mp-rbfn/1`` (paper
grid), kept for rollback:
checksum, manifest content (SPEC "Model artifacts"), exact boundary conditions through onnxruntime, accuracy against
real OCP solutions (``tests/fixtures/offgrid.npz``) and the mirror symmetry y -> -y the OCP has."""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass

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
    SamplingGrid,
    initial_steering_limit,
    r_max,
    r_min,
)
from mp_rbfn.kernel.vehicle import PAPER, of_manifest
from mp_rbfn.service.registry import REQUIRED_MANIFEST_FIELDS, Registry
from tests.service.test_kinematics import FIXTURE

MIRROR = np.array([1, -1, 1, -1, -1], np.float32)  # queries (v0, delta0, xf, yf, thetaf); trajectories x, y, v, d, th
DEFAULT = 5


@dataclass(frozen=True)
class Shipped:
    """What the docs say of a shipped version: held-out test split of its own data (README, docs/training.md),
    off-grid accuracy (docs/offgrid.md: mean position, mean above 21 m/s) and the graph ``publish`` exported."""

    test_position_m: float
    test_velocity_m_s: float
    test_heading_rad: float
    preset: str
    offgrid_position_m: float
    offgrid_above_21_m: float
    graph: str
    kept_head_of: int | None = None  # --keep-head: the version whose trajectories (and domain) it has exactly


SHIPPED = {
    1: Shipped(0.091, 0.110, 0.007, "paper", 0.205, 0.425, "traced"),
    2: Shipped(0.104, 0.123, 0.006, "continuous", 0.100, 0.126, "folded"),
    3: Shipped(0.096, 0.114, 0.005, "continuous", 0.092, 0.109, "folded"),
    4: Shipped(0.094, 0.111, 0.005, "continuous", 0.092, 0.109, "traced", kept_head_of=3),
    5: Shipped(0.094, 0.111, 0.005, "continuous", 0.092, 0.109, "folded", kept_head_of=3),
}
VERSIONS = pytest.mark.parametrize("version", sorted(SHIPPED))


@functools.cache
def shipped(version: int | None = None) -> tuple[dict[str, object], ort.InferenceSession]:
    published = Registry(REPO_MODELS_DIR).load("mp-rbfn", version)  # None: the default; checksum verified
    return published.manifest, ort.InferenceSession(published.onnx_bytes, providers=["CPUExecutionProvider"])


def predict(queries: np.ndarray, version: int | None = None) -> np.ndarray:
    session = shipped(version)[1]
    out: np.ndarray = session.run(["trajectories"], {"queries": np.asarray(queries, np.float32)})[0]
    return out


@functools.cache
def ocp_solutions() -> tuple[np.ndarray, np.ndarray]:
    with np.load(FIXTURE) as data:
        return data["queries"].astype(np.float32), data["trajectories"]


def test_the_default_is_version_5_promoted_with_version_4_to_roll_back_to() -> None:
    default = Registry(REPO_MODELS_DIR).default("mp-rbfn")
    # not forced: its held-out split is v4's, no worse on any metric `promote` compares (docs/training.md)
    assert (default.version, default.why, default.forced, default.previous) == (DEFAULT, "promoted", False, 4)
    assert shipped()[0]["version"] == DEFAULT
    assert Registry(REPO_MODELS_DIR).default("mp-rbfn-feasibility").why == "promoted"


@VERSIONS
def test_the_manifest_holds_the_spec_content(version: int) -> None:
    claims = SHIPPED[version]
    manifest = shipped(version)[0]
    assert set(REQUIRED_MANIFEST_FIELDS) <= set(manifest)
    assert manifest["name"] == "mp-rbfn" and manifest["version"] == version
    assert manifest["time_grid_s"] == pytest.approx(TIME_GRID.tolist())
    assert manifest["state_order"] == list(STATE_ORDER) and manifest["query_fields"] == list(QUERY_FIELDS)
    assert of_manifest(manifest) == PAPER  # shipped before profiles: no name, the paper's numbers
    weights = manifest["ocp_weights"]
    assert isinstance(weights, dict)
    assert weights["j_long_normalisation_m_s3"] == weights["j_lat_normalisation_m_s3"] == 10.0
    architecture = manifest["architecture"]
    assert isinstance(architecture, dict) and architecture["architecture"] == "mp-rbfn"
    domain = manifest["input_domain"]
    assert isinstance(domain, dict) and domain["v0_m_s"] == [0.0, 28.0] and domain["thetaf_rad"] == [-1.6, 1.6]
    assert domain["a_max_lat_m_s2"] == PAPER.a_max_lat_m_s2
    data = manifest["training_data"]
    assert isinstance(data, dict) and len(str(data["data_hash"])) == 64
    assert data["size"] == data["train"] + data["validation"] + data["test"]
    settings_ = data["generator"]["settings"]
    assert settings_.get("preset", "paper") == claims.preset and settings_["solver"] == "fatrop"
    if claims.preset == "paper":
        assert settings_["grid"] == SamplingGrid().as_dict()
    elif claims.kept_head_of is not None:  # its trajectories are the other version's, so is their domain
        source = shipped(claims.kept_head_of)[0]
        assert domain == source["input_domain"] and data["init_from"]["path"].endswith(f"/{claims.kept_head_of}")
        assert data["init_from"]["kept_head_max_gap"] <= 1e-3 and data["extent"]["v0"][1] > 27.5
    else:  # the data's extent per dimension is recorded, and in_domain follows the data's support
        extent = data["extent"]
        assert extent["v0"][1] > 27.5 and extent["delta0"][1] > 0.99 and domain["rule"].startswith("data-support")
    metrics = manifest["metrics"]
    assert isinstance(metrics, dict)
    test = metrics["test"]
    for key in ("position_m", "velocity_m_s", "heading_rad", "position_m_yaw_0.0", "position_m_yaw_0.8",
                "position_m_yaw_1.6"):  # fmt: skip
        assert 0 < test[key] < 1, key
    # the README's headline figures (held-out MPs of its own data) are the manifest's
    assert round(test["position_m"], 3) == claims.test_position_m
    assert round(test["velocity_m_s"], 3) == claims.test_velocity_m_s
    assert round(test["heading_rad"], 3) == claims.test_heading_rad
    # the recorded ONNX/PyTorch parity is inside the export's limit (PARITY_TOLERANCE = 1e-4, or 1.5x PyTorch's own
    # float32 difference where that is larger: v3's ridge 1e-6 head, 1.5e-4; the weights are not shipped, so it
    # cannot be re-measured here: tests/training/test_export.py checks the check itself)
    # (v4, the kept ridge-1e-6 head exported as a traced graph: 2.5e-4, inside its 1.5x rule too; v5, the same model
    # folded beside v3's graph: its a(t) 4.1e-4 m/s^2 from the model, inside the 1e-3 m/s^2 of a(t)'s rule)
    limit = {1: 1e-4, 2: 1e-4, 3: 2e-4, 4: 3e-4, 5: 5e-4}[version]
    assert 0 < metrics["onnx_parity_max_abs"] <= limit
    libraries = manifest["library_versions"]
    assert isinstance(libraries, dict) and set(libraries) >= {"casadi", "numpy", "onnx", "onnxruntime", "torch"}
    io = manifest["io"]
    assert io["input"] == {"dtype": "float32", "name": "queries", "shape": ["N", 5]}  # type: ignore[index]
    assert io["output"]["shape"] == ["N", 31, 5]  # type: ignore[index]
    assert io.get("graph", "traced") == claims.graph  # type: ignore[attr-defined]


@VERSIONS
def test_the_onnx_graph_has_the_spec_io(version: int) -> None:
    session = shipped(version)[1]
    (inp,), (out, *more) = session.get_inputs(), session.get_outputs()
    assert (inp.name, inp.type, inp.shape[1]) == ("queries", "tensor(float)", 5)
    assert (out.name, out.type, out.shape[1:]) == ("trajectories", "tensor(float)", [31, 5])
    # the accelerations output (issue 25, item 4) from v4 on; the manifest lists the graph's outputs
    assert [(o.name, o.shape[1:]) for o in more] == ([("accelerations", [31])] if version >= 4 else [])
    assert shipped(version)[0].get("outputs", ["trajectories"]) == [o.name for o in (out, *more)]


def test_version_4_is_version_3_with_the_ocps_accelerations() -> None:
    """v4 kept v3's head (``mp-rbfn train --keep-head``): the same trajectories within the export's float32 rounding;
    its a(t) against the OCP's on the off-grid solutions (docs/offgrid.md: 0.228 m/s^2 mean), a(T) = 0 exactly."""
    queries, _ = ocp_solutions()
    session = shipped(4)[1]
    trajectories, accelerations = session.run(["trajectories", "accelerations"], {"queries": queries})
    assert np.abs(trajectories - predict(queries, 3)).max() < 1e-3
    with np.load(FIXTURE) as data:
        truth = data["accelerations"]
    assert np.abs(accelerations - truth).mean() == pytest.approx(0.228, abs=0.005)
    np.testing.assert_array_equal(accelerations[:, -1], 0.0)


def test_version_5_is_version_3s_graph_with_version_4s_accelerations() -> None:
    """v5 is v4's run published again (``export.kept_head_graph``): the trajectories of v3's folded graph bit for bit,
    v4's a(t) within the a(t) parity rule, one folded graph (docs/training.md, "Model v5")."""
    queries, _ = ocp_solutions()
    trajectories, accelerations = shipped(5)[1].run(["trajectories", "accelerations"], {"queries": queries})
    np.testing.assert_array_equal(trajectories, predict(queries, 3))
    theirs = shipped(4)[1].run(["accelerations"], {"queries": queries})[0]
    assert np.abs(accelerations - theirs).max() < 1e-3 and np.ptp(accelerations) > 1.0
    assert shipped(5)[0]["training_data"] == shipped(4)[0]["training_data"]  # the same run


@st.composite
def in_domain_queries(draw: st.DrawFn) -> np.ndarray:
    rows = []
    for _ in range(draw(st.integers(1, 32))):
        v0 = draw(st.floats(0.0, 28.0))
        delta0 = draw(st.floats(-1.0, 1.0)) * float(initial_steering_limit(v0, vehicle=PAPER))
        radius = draw(st.floats(float(r_min(v0, vehicle=PAPER)), float(r_max(v0, vehicle=PAPER))))
        bearing = draw(st.floats(-np.pi / 2, np.pi / 2))
        rows.append([v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), draw(st.floats(-1.6, 1.6))])
    return np.asarray(rows, np.float32)


@VERSIONS
@settings(max_examples=40, deadline=None)
@given(queries=in_domain_queries())
def test_the_boundary_conditions_hold_exactly_through_onnx(version: int, queries: np.ndarray) -> None:
    out = predict(queries, version)
    v0, delta0, xf, yf, thetaf = queries.T
    zero = np.zeros_like(v0)
    np.testing.assert_array_equal(out[:, 0], np.stack([zero, zero, v0, delta0, zero], axis=1))
    np.testing.assert_array_equal(out[:, -1, [0, 1, 3, 4]], np.stack([xf, yf, zero, thetaf], axis=1))


@VERSIONS
def test_accuracy_against_ocp_solutions_off_the_grid(version: int) -> None:
    """docs/offgrid.md over all 2055 off-grid OCP solutions: v1 at 0.205 m mean position error, 0.43 m above 21 m/s;
    v2 at 0.100 m, 0.13 m above 21 m/s, velocity 0.118 m/s, heading 0.006 rad; v3 at 0.092 m, 0.11 m, 0.109 m/s,
    0.005 rad."""
    claims = SHIPPED[version]
    queries, truth = ocp_solutions()
    assert len(queries) == 2055
    got = predict(queries, version)
    position = np.hypot(got[..., 0] - truth[..., 0], got[..., 1] - truth[..., 1])
    assert position.mean() == pytest.approx(claims.offgrid_position_m, abs=0.005)
    assert position[queries[:, 0] > 21].mean() == pytest.approx(claims.offgrid_above_21_m, abs=0.01)
    assert np.abs(got[..., 2] - truth[..., 2]).mean() < (0.25 if version == 1 else 0.12)
    assert np.abs(got[..., 4] - truth[..., 4]).mean() < (0.02 if version == 1 else 0.01)


@VERSIONS
def test_the_model_is_nearly_mirror_symmetric_as_the_ocp_is(version: int) -> None:
    # The OCP is exactly symmetric under y -> -y (tests/training/test_ocp_rules.py); the model learned it from
    # mirrored training data, so only approximately: the mirrored answer to the mirrored query is as accurate as
    # the direct one, and the two differ by less than the model's own error.
    queries, truth = ocp_solutions()
    direct = predict(queries, version)
    mirrored = predict(queries * MIRROR, version) * MIRROR
    gap = np.hypot(direct[..., 0] - mirrored[..., 0], direct[..., 1] - mirrored[..., 1]).mean()
    error = np.hypot(mirrored[..., 0] - truth[..., 0], mirrored[..., 1] - truth[..., 1]).mean()
    assert gap < 2 * SHIPPED[version].offgrid_position_m  # v1: 0.155 m, v2: 0.037 m
    assert error == pytest.approx(SHIPPED[version].offgrid_position_m, abs=0.01)
    # a query that is its own mirror image gets a symmetric answer (up to the same asymmetry)
    straight = predict(np.array([[10.0, 0.0, 30.0, 0.0, 0.0]], np.float32), version)
    assert np.abs(straight[0, :, [1, 3, 4]]).max() < 0.2


@VERSIONS
def test_the_shipped_manifest_is_valid_json_on_disk(version: int) -> None:
    path = REPO_MODELS_DIR / "mp-rbfn" / str(version) / "manifest.json"
    assert json.loads(path.read_text()) == shipped(version)[0]


def test_the_fast_variant_is_the_default_within_a_centimetre_and_keeps_the_boundary_conditions() -> None:
    """``models/mp-rbfn-fast/1``: model v3 with its head as a rank-48 factorisation and the quadratic front (issue 15,
    item 2; ``mp-rbfn publish runs/v3 --head-rank 48 --name mp-rbfn-fast``). Its manifest records what it adds;
    here it is measured again on the off-grid OCP solutions, against v3 and against the OCP."""
    published = Registry(REPO_MODELS_DIR).load("mp-rbfn-fast")  # checksum verified
    manifest = published.manifest
    assert manifest["io"]["graph"] == "folded-lowrank"  # type: ignore[index]
    variant = manifest["variant"]
    assert isinstance(variant, dict) and variant["head_rank"] == 48 and variant["front"] == "quadratic"
    assert variant["added_vs_float64_model"]["position_mean_m"] <= 0.01
    assert manifest["training_data"] == shipped(3)[0]["training_data"]  # the same data as the model it speeds up
    fast = ort.InferenceSession(published.onnx_bytes, providers=["CPUExecutionProvider"])
    queries, truth = ocp_solutions()
    got = fast.run(["trajectories"], {"queries": queries})[0]
    full = predict(queries, 3)
    added = np.hypot(got[..., 0] - full[..., 0], got[..., 1] - full[..., 1]).mean(axis=1)
    assert added.mean() <= 0.01 and added.max() < 0.05  # measured 0.0014 / 0.0047 m
    error = np.hypot(got[..., 0] - truth[..., 0], got[..., 1] - truth[..., 1]).mean()
    assert error == pytest.approx(SHIPPED[3].offgrid_position_m, abs=0.005)
    # the columns the boundary conditions fix stay zero in the factorised head: both ends are exact
    v0, delta0, xf, yf, thetaf = queries.T
    zero = np.zeros_like(v0)
    np.testing.assert_array_equal(got[:, 0], np.stack([zero, zero, v0, delta0, zero], axis=1))
    np.testing.assert_array_equal(got[:, -1, [0, 1, 3, 4]], np.stack([xf, yf, zero, thetaf], axis=1))
