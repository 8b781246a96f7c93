"""The feasibility classifier end to end in CI-small form, through the CLI: trained on a tiny generated dataset,
exported to ONNX, recalibrated, published as its own model, and pinned by a trajectory version. Its labels and its
calibration have their own tests (``tests/training/learning/test_feasibility_{labels,net}.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort

from mp_rbfn.service.registry import Registry
from mp_rbfn.training.learning.feasibility_artifact import CLASSIFIER_JSON, CLASSIFIER_ONNX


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
