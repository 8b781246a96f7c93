"""The shipped a0-variant model ``models/mp-rbfn-a0/1`` (issue 25) as the server loads it: its manifest declares the
six query fields, the a0 variant, both outputs and its own classifier; through onnxruntime its boundary conditions
hold exactly, a(0) = a0 and a(T) = 0 included; against the OCP's own solutions of the a0 variant
(``tests/fixtures/offgrid-a0.npz``: drawn and solved independently of the generator) it meets the issue's goals, and
so does its classifier ``models/mp-rbfn-a0-feasibility/1`` on that set's feasible and infeasible queries."""

from __future__ import annotations

import functools
import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from mp_rbfn.kernel.contract import REPO_MODELS_DIR, STATE_ORDER, initial_acceleration_range, query_fields
from mp_rbfn.kernel.vehicle import PAPER, of_manifest
from mp_rbfn.service.registry import Registry
from mp_rbfn.training.paper.offgrid import V0_BANDS_M_S  # the bands docs/offgrid-a0.md reports

NAME, CLASSIFIER = "mp-rbfn-a0", "mp-rbfn-a0-feasibility"
FIXTURE = Path(__file__).parents[1] / "fixtures" / "offgrid-a0.npz"
# issue 25's goals off the grid [m] (mean, every v0 band, p99) and for the classifier (accepted, rejected)
GOALS_M = (0.12, 0.18, 0.6)
# what docs/offgrid-a0.md and docs/training.md say of it: mean position off the grid [m], held-out split [m]
DOCUMENTED_OFFGRID_M, DOCUMENTED_TEST_SPLIT_M = 0.0805, 0.0789
CLASSIFIER_GOALS = (0.99, 0.95)

pytestmark = pytest.mark.skipif(not (REPO_MODELS_DIR / NAME / "1" / "model.onnx").exists(), reason="no a0 model")


@functools.cache
def shipped(name: str = NAME) -> tuple[dict[str, object], ort.InferenceSession]:
    published = Registry(REPO_MODELS_DIR).load(name)  # the default version; checksum verified
    return published.manifest, ort.InferenceSession(published.onnx_bytes, providers=["CPUExecutionProvider"])


@functools.cache
def fixture() -> dict[str, np.ndarray]:
    with np.load(FIXTURE) as data:
        return {k: data[k] for k in data.files}


def answer(queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(trajectories [N, 31, 5], accelerations [N, 31]) of the shipped a0 model."""
    trajectories, accelerations = shipped()[1].run(None, {"queries": np.asarray(queries, np.float32)})
    return trajectories, accelerations


def test_the_manifest_declares_the_a0_variant_its_fields_outputs_and_classifier() -> None:
    manifest, session = shipped()
    assert manifest["name"] == NAME and manifest["ocp_variant"] == "a0"
    assert manifest["query_fields"] == list(query_fields("a0")) == ["v0", "delta0", "a0", "xf", "yf", "thetaf"]
    assert manifest["outputs"] == ["trajectories", "accelerations"] and manifest["state_order"] == list(STATE_ORDER)
    assert of_manifest(manifest) == PAPER
    assert manifest["feasibility"]["model"] == CLASSIFIER  # type: ignore[index]
    assert [i.shape for i in session.get_inputs()] == [["N", 6]]
    data = manifest["training_data"]
    assert isinstance(data, dict) and data["generator"]["settings"]["variant"] == "a0"
    assert data["size"] >= 1_000_000  # issue 25: at least 1 M feasible MPs of the a0 variant
    assert round(manifest["metrics"]["test"]["position_m"], 4) == DOCUMENTED_TEST_SPLIT_M  # type: ignore[index]
    assert Registry(REPO_MODELS_DIR).default(NAME).why == "promoted"
    classifier = shipped(CLASSIFIER)[0]
    assert classifier["ocp_variant"] == "a0" and classifier["query_fields"] == manifest["query_fields"]


def test_the_boundary_conditions_hold_exactly_a0_and_the_final_acceleration_included() -> None:
    rng = np.random.default_rng(0)
    queries = fixture()["queries"].copy()
    queries[:, 2] = rng.uniform(*initial_acceleration_range(queries[:, 0], queries[:, 1], PAPER))  # any admissible a0
    trajectories, accelerations = answer(queries)
    v0, delta0, a0, xf, yf, thetaf = queries.T
    zero = np.zeros_like(v0)
    np.testing.assert_array_equal(trajectories[:, 0], np.stack([zero, zero, v0, delta0, zero], axis=1))
    np.testing.assert_array_equal(trajectories[:, -1, [0, 1, 3, 4]], np.stack([xf, yf, zero, thetaf], axis=1))
    np.testing.assert_array_equal(accelerations[:, 0], a0)
    np.testing.assert_array_equal(accelerations[:, -1], zero)


def test_accuracy_against_the_ocps_a0_solutions_off_the_grid_meets_the_goals() -> None:
    data = fixture()
    trajectories, accelerations = answer(data["queries"])
    truth = data["trajectories"]
    position = np.hypot(*(trajectories[..., :2] - truth[..., :2]).transpose(2, 0, 1)).mean(axis=1)  # [N] m
    v0 = data["queries"][:, 0]
    bands = [position[(v0 >= lo) & (v0 < hi)].mean() for lo, hi in V0_BANDS_M_S]
    mean_goal, band_goal, p99_goal = GOALS_M
    assert position.mean() <= mean_goal and max(bands) <= band_goal, bands
    assert np.percentile(position, 99) <= p99_goal
    assert position.mean() == pytest.approx(DOCUMENTED_OFFGRID_M, abs=0.002)
    assert np.abs(trajectories[..., 2] - truth[..., 2]).mean() < 0.144  # velocity, the paper's goal x1.2
    assert np.abs(trajectories[..., 4] - truth[..., 4]).mean() < 0.012  # heading
    assert np.abs(accelerations - data["accelerations"]).mean() < 0.3  # a(t) [m/s^2]


def test_its_classifier_accepts_the_feasible_and_rejects_the_infeasible_off_the_grid() -> None:
    manifest, session = shipped(CLASSIFIER)
    threshold = float(manifest["threshold"])  # type: ignore[arg-type]

    def accepted(queries: np.ndarray) -> np.ndarray:
        p: np.ndarray = session.run(None, {"queries": queries.astype(np.float32)})[0]
        return p >= threshold

    data = fixture()
    infeasible = np.concatenate([data["infeasible_queries"], data["screened_queries"]])
    feasible_goal, infeasible_goal = CLASSIFIER_GOALS
    assert accepted(data["queries"]).mean() >= feasible_goal
    assert (~accepted(infeasible)).mean() >= infeasible_goal


def test_the_shipped_manifests_are_the_json_on_disk() -> None:
    for name in (NAME, CLASSIFIER):
        on_disk = json.loads((REPO_MODELS_DIR / name / "1" / "manifest.json").read_text())
        assert on_disk == shipped(name)[0]
