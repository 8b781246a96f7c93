"""The feasibility classifier in CI-small form: labelled from a tiny generated dataset, trained, calibrated,
exported to ONNX, published as its own model and served beside a trajectory model."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.registry import Registry
from mp_rbfn.training.dataset.domain import end_pose_admissible
from mp_rbfn.training.learning.feasibility import ClassifierConfig
from mp_rbfn.training.learning.feasibility_artifact import CLASSIFIER_JSON, CLASSIFIER_ONNX
from mp_rbfn.training.learning.feasibility_labels import labelled_queries, mirrored
from mp_rbfn.training.learning.feasibility_net import calibrate


def test_labels_come_from_the_shards_and_the_screens(tiny_dataset_dir: Path) -> None:
    data = labelled_queries(tiny_dataset_dir, ClassifierConfig(synthetic_per_task=400, screened_draws=3000))
    counts = data.counts
    assert counts["feasible"] > 0 and counts["boundary"] > 0 and counts["beyond_boundary"] > 0
    assert counts["screened"] > 0 and counts["tasks"] >= 4
    screened = data.queries[data.source == 3]
    assert not end_pose_admissible(
        screened, vehicle=PAPER
    ).any()  # certainly infeasible: a sound screen rejects every one
    assert data.feasible[data.source == 0].all() and not data.feasible[data.source > 0].any()
    # Beyond the boundary: no feasible query of the same task within one lattice cell.
    good = data.queries[data.source == 0]
    far = data.queries[data.source == 2]
    same = np.isclose(far[:, None, 0], good[None, :, 0]) & np.isclose(far[:, None, 1], good[None, :, 1])
    cells = np.abs(far[:, None, 2:] - good[None, :, 2:]) / np.array([3.0, 1.0, 0.16])
    near = same & (np.max(cells, axis=2) < 0.5)
    assert not near.any()
    np.testing.assert_array_equal(mirrored(mirrored(data.queries)), data.queries)


def test_calibrate_accepts_the_target_share() -> None:
    p = np.random.default_rng(0).uniform(size=10_000).astype(np.float32)
    threshold = calibrate(p, 0.99)
    assert 0.989 <= (p >= threshold).mean() <= 0.9912


def test_train_publish_and_serve(tiny_dataset_dir: Path, tmp_path: Path) -> None:
    out, models = tmp_path / "clf", tmp_path / "models"
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "train-feasibility", "--data", str(tiny_dataset_dir), "--out", str(out),
           "--epochs", "3", "--hidden", "16", "--screened-draws", "3000", "--synthetic-per-task", "400",
           "--batch-size", "1024", "--threads", "1"]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("epoch ") == 3  # a line per epoch, also when the output is not a terminal
    manifest = json.loads((out / CLASSIFIER_JSON).read_text())
    assert manifest["kind"] == "feasibility" and 0.0 <= manifest["threshold"] <= 1.0
    assert manifest["metrics"]["validation"]["feasible_accepted"] >= 0.99
    session = ort.InferenceSession((out / CLASSIFIER_ONNX).read_bytes(), providers=["CPUExecutionProvider"])
    p = session.run(["p_feasible"], {"queries": np.tile(np.float32([10, 0, 30, 0, 0]), (7, 1))})[0]
    assert p.shape == (7,) and ((p >= 0) & (p <= 1)).all()
    # The threshold from an off-grid calibration set (here: a stand-in built from the dataset's own queries).
    from mp_rbfn.training.dataset.format import load_dataset

    data = load_dataset(tiny_dataset_dir)
    calibration = tmp_path / "calibration.npz"
    np.savez(calibration, queries=data["queries"][::3], infeasible_queries=data["infeasible_queries"][::3],
             screened_queries=np.zeros((0, 5), np.float32), seed=np.array(5))  # fmt: skip
    cal = [sys.executable, "-m", "mp_rbfn.cli", "calibrate-feasibility", str(out), "--calibration", str(calibration),
           "--target-acceptance", "0.98"]  # fmt: skip
    done = subprocess.run(cal, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    manifest = json.loads((out / CLASSIFIER_JSON).read_text())
    p_cal = session.run(["p_feasible"], {"queries": data["queries"][::3]})[0]
    assert (p_cal >= manifest["threshold"]).mean() >= 0.98 and manifest["metrics"]["calibration"]["seeds"] == [5]
    pub = [sys.executable, "-m", "mp_rbfn.cli", "publish-feasibility", str(out), "--models-dir", str(models)]
    done = subprocess.run(pub, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    published = Registry(models).load("mp-rbfn-feasibility")
    assert published.manifest["threshold"] == manifest["threshold"] and published.version == 1
    assert Registry(models).default("mp-rbfn-feasibility").why == "newest"  # publishing promotes nothing


def test_publish_pins_a_classifier_and_never_changes_the_default(trained_run: object, tmp_path: Path) -> None:
    from mp_rbfn.cli import main

    run_dir = str(trained_run.run_dir)  # type: ignore[attr-defined]
    assert main(["publish", run_dir, "--models-dir", str(tmp_path)]) == 0
    assert main(["promote", "mp-rbfn", "1", "--models-dir", str(tmp_path)]) == 0
    assert main(["publish", run_dir, "--models-dir", str(tmp_path), "--feasibility", "mp-rbfn-feasibility:3"]) == 0
    registry = Registry(tmp_path)
    assert registry.load("mp-rbfn", 2).manifest["feasibility"] == {"model": "mp-rbfn-feasibility", "version": 3}
    assert "feasibility" not in registry.load("mp-rbfn", 1).manifest
    assert registry.default("mp-rbfn").version == 1  # publishing version 2 left the promoted default alone
    assert main(["publish", run_dir, "--models-dir", str(tmp_path), "--feasibility", "x:y"]) == 2
