"""The trained feasibility classifier as a model artifact (SPEC "Model artifacts"): its ONNX export, checked for
parity with the network; the directory ``feasibility.onnx`` + ``feasibility.json`` (threshold, rates, training
summary) that ``mp-rbfn train-feasibility`` writes; its threshold recalibrated on an off-grid set; and its
publication in the registry as its own model (``mp-rbfn publish-feasibility``, see ``docs/planner-guide.md``).

It exists apart from the network and its training (``feasibility_net``): this is the form the server loads (the
exported bytes and their manifest) and how a trained network gets there; ``train_and_write`` is the whole
``mp-rbfn train-feasibility`` pipeline, labels to files. The ONNX graph: ``queries`` float32 [N, F] (raw SI; F = 5,
or 6 for a dataset of the a0 variant) -> ``p_feasible`` float32 [N].

The threshold: ``feasibility_net`` calibrates it on the validation tasks; ``recalibrate`` sets it, better, from
the feasible queries of an off-grid calibration set (``mp-rbfn testset --seed S``, S other than the test set's 0):
the distribution planners query and the test set measures, which the lattice tasks are not.

Publishing goes through ``mp_rbfn.training.learning.publish`` (its vehicle check and the library versions of the
manifest), never the other way round.
"""

from __future__ import annotations

import io
import json
import logging
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mp_rbfn.kernel.atomic import atomic_write_bytes, atomic_write_json
from mp_rbfn.kernel.contract import INPUT_NAME, QUERY_FIELDS, variant_of
from mp_rbfn.kernel.vehicle import of_manifest
from mp_rbfn.service.registry import ModelVersion, publish
from mp_rbfn.training.learning.feasibility import ClassifierConfig, FeasibilityError
from mp_rbfn.training.learning.feasibility_labels import labelled_queries
from mp_rbfn.training.learning.feasibility_net import (
    FeasibilityNet,
    TrainedClassifier,
    calibrate,
    predict_probability,
    train_classifier,
)
from mp_rbfn.training.learning.publish import (
    check_registry_fields,
    check_registry_vehicle,
    library_versions,
    model_name_for,
)

log = logging.getLogger(__name__)

CLASSIFIER_ONNX = "feasibility.onnx"
CLASSIFIER_JSON = "feasibility.json"
OUTPUT_NAME = "p_feasible"
KIND = "feasibility"
DEFAULT_CLASSIFIER_NAME = "mp-rbfn-feasibility"
OPSET = 17
PARITY_TOLERANCE = 1e-5


class _Probability(nn.Module):
    """The exported graph: queries [N, F] -> p_feasible [N], the network's logit through a sigmoid."""

    def __init__(self, net: FeasibilityNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(q))


def export_classifier(net: FeasibilityNet, check_queries: np.ndarray) -> bytes:
    """ONNX (opset 17): ``queries`` float32 [N, F] -> ``p_feasible`` float32 [N]; checked and parity-tested."""
    import onnx
    import onnxruntime as ort

    net.eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Probability(net), (torch.zeros(2, len(net.fields)),), buf,  # type: ignore[arg-type]
            input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "N"}, OUTPUT_NAME: {0: "N"}}, opset_version=OPSET, dynamo=False,
        )  # fmt: skip
    proto = onnx.load_from_string(buf.getvalue())
    onnx.checker.check_model(proto, full_check=True)
    payload: bytes = proto.SerializeToString()
    session = ort.InferenceSession(payload, providers=["CPUExecutionProvider"])
    q = np.asarray(check_queries, dtype=np.float32)
    got = session.run([OUTPUT_NAME], {INPUT_NAME: q})[0]
    want = predict_probability(net, q)
    diff = float(np.abs(got - want).max()) if len(q) else 0.0
    if not diff <= PARITY_TOLERANCE:
        raise FeasibilityError(f"ONNX and PyTorch classifiers differ by {diff:.2e} > {PARITY_TOLERANCE:.0e}")
    return payload


def evaluate_testset(onnx_bytes: bytes, threshold: float, testset: dict[str, np.ndarray]) -> dict[str, Any]:
    """Rates on an off-grid test set (``mp-rbfn testset``): solved feasible, solved infeasible, screened."""
    import onnxruntime as ort

    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])

    def p(q: np.ndarray) -> np.ndarray:
        out: np.ndarray = session.run([OUTPUT_NAME], {INPUT_NAME: np.asarray(q, np.float32)})[0]
        return out

    good, bad = p(testset["queries"]), p(testset["infeasible_queries"])
    screened = p(testset["screened_queries"]) if len(testset.get("screened_queries", [])) else np.zeros(0)
    infeasible = np.concatenate([bad, screened])
    return {
        "feasible_accepted": float((good >= threshold).mean()),
        "infeasible_rejected": float((infeasible < threshold).mean()),
        "solved_infeasible_rejected": float((bad < threshold).mean()),
        "screened_rejected": float((screened < threshold).mean()) if len(screened) else None,
        "n_feasible": len(good),
        "n_infeasible": len(infeasible),
    }


def classifier_manifest(trained: TrainedClassifier, data_dir: Path, testset: dict[str, Any] | None) -> dict[str, Any]:
    """What ``feasibility.json`` and the registry manifest hold besides the registry's own fields."""
    return {
        "kind": KIND,
        "architecture": {
            "architecture": "feasibility-mlp",
            "hidden": trained.net.hidden,
            "layers": trained.net.layers,
            "parameters": sum(p.numel() for p in trained.net.parameters()),
        },
        "io": {
            "input": {"name": INPUT_NAME, "dtype": "float32", "shape": ["N", len(trained.net.fields)]},
            "output": {"name": OUTPUT_NAME, "dtype": "float32", "shape": ["N"]},
            "opset": OPSET,
        },
        "threshold": trained.threshold,
        "query_fields": list(trained.net.fields),
        "ocp_variant": variant_of(trained.net.fields),
        "time_grid_s": [],
        "state_order": [],
        "vehicle": trained.net.vehicle.as_dict(),
        "ocp_weights": {"note": "feasibility does not depend on the cost; the constraints are SPEC's"},
        "input_domain": {"rule": "any", "description": "any query; p_feasible is 0 where the OCP has no solution"},
        "training_data": {"dataset_dir": str(data_dir), **trained.report["data"]},
        "metrics": {
            "threshold": trained.threshold,
            "validation": trained.report["validation"],
            "test": testset,
            "target_acceptance": trained.report["config"]["target_acceptance"],
        },
        "training": trained.report["config"],
        "training_time_s": trained.report["train_time_s"],
        "library_versions": library_versions(),
    }


def write_classifier(out_dir: Path, onnx_bytes: bytes, manifest: dict[str, Any]) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_dir / CLASSIFIER_ONNX, onnx_bytes)
    atomic_write_json(out_dir / CLASSIFIER_JSON, manifest)


def read_classifier(run_dir: Path) -> tuple[bytes, dict[str, Any]]:
    try:
        manifest: dict[str, Any] = json.loads((run_dir / CLASSIFIER_JSON).read_text())
        onnx_bytes = (run_dir / CLASSIFIER_ONNX).read_bytes()
    except FileNotFoundError as exc:
        raise FeasibilityError(f"{run_dir}: no classifier ({exc.filename}); run mp-rbfn train-feasibility") from None
    return onnx_bytes, manifest


def load_offgrid(path: Path, vehicle: str | None = None, variant: str | None = None) -> dict[str, np.ndarray]:
    """An off-grid set (``mp-rbfn testset``); with ``vehicle`` / ``variant``, refused unless it was drawn for that
    profile and solved with that OCP variant."""
    from mp_rbfn.training.dataset.offgrid import offgrid_variant

    with np.load(path) as arrays:
        data = {k: arrays[k] for k in arrays.files}
    drawn_for = str(data.get("vehicle", "paper"))  # sets made before profiles are the paper's
    if vehicle is not None and drawn_for != vehicle:
        raise FeasibilityError(f"{path} was drawn for vehicle {drawn_for!r}, the classifier is for {vehicle!r}")
    if variant is not None and offgrid_variant(data) != variant:
        raise FeasibilityError(f"{path} was solved with the OCP variant {offgrid_variant(data)!r}, the classifier "
                               f"is for {variant!r} (mp-rbfn testset --variant {variant})")  # fmt: skip
    return data


def recalibrate(
    classifier_dir: Path, calibration_paths: list[Path], target_acceptance: float, testset_path: Path | None = None
) -> dict[str, Any]:
    """Set the served threshold of a trained classifier from an off-grid calibration set: the largest one that
    accepts ``target_acceptance`` of its feasible queries; re-measure the rates (calibration, test set) and
    rewrite ``feasibility.json``. Returns the new manifest."""
    import onnxruntime as ort

    onnx_bytes, manifest = read_classifier(Path(classifier_dir))
    vehicle = str(manifest.get("vehicle", {}).get("name", "paper"))
    variant = str(manifest.get("ocp_variant", "free-a0"))
    sets = [load_offgrid(path, vehicle, variant) for path in calibration_paths]
    seeds = [int(c.get("seed", -1)) for c in sets]
    if testset_path is not None and int(load_offgrid(testset_path, vehicle, variant).get("seed", -2)) in seeds:
        raise FeasibilityError(f"a calibration set was drawn with the test set's seed ({seeds}): use another draw")
    names = ("queries", "infeasible_queries", "screened_queries")
    calibration = {k: np.concatenate([c[k] for c in sets if k in c]) for k in names}
    session = ort.InferenceSession(onnx_bytes, providers=["CPUExecutionProvider"])
    p_good = session.run([OUTPUT_NAME], {INPUT_NAME: calibration["queries"].astype(np.float32)})[0]
    threshold = calibrate(p_good, target_acceptance)
    manifest["threshold"] = threshold
    metrics = manifest["metrics"]
    metrics["threshold"] = threshold
    metrics["target_acceptance"] = target_acceptance
    metrics["calibration"] = {**evaluate_testset(onnx_bytes, threshold, calibration),
                              "sets": [str(p) for p in calibration_paths], "seeds": seeds}  # fmt: skip
    metrics.pop("validation_at_threshold", None)
    if testset_path is not None:
        metrics["test"] = {**evaluate_testset(onnx_bytes, threshold, load_offgrid(testset_path, vehicle, variant)),
                           "testset": str(testset_path)}  # fmt: skip
    manifest.setdefault("training", {})["calibrated_on"] = "off-grid calibration set"
    write_classifier(Path(classifier_dir), onnx_bytes, manifest)
    return manifest


def train_and_write(
    data_dir: Path,
    out_dir: Path,
    config: ClassifierConfig,
    testset_path: Path | None = None,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> dict[str, Any]:
    """The whole pipeline of ``mp-rbfn train-feasibility``; returns the manifest written to OUT."""
    data = labelled_queries(data_dir, config)
    log.info("classifier data: %s", data.counts)
    trained = train_classifier(data, config, progress)
    trained.onnx_bytes = export_classifier(trained.net, data.queries[:: max(1, len(data.queries) // 10_000)])
    test = None
    if testset_path is not None:
        arrays = load_offgrid(testset_path, data.vehicle.name, variant_of(data.fields))
        test = evaluate_testset(trained.onnx_bytes, trained.threshold, arrays)
        test["testset"] = str(testset_path)
    manifest = classifier_manifest(trained, data_dir, test)
    write_classifier(Path(out_dir), trained.onnx_bytes, manifest)
    return manifest


def publish_classifier(classifier_dir: Path, models_dir: Path, name: str | None) -> ModelVersion:
    """Publish a trained feasibility classifier (``mp-rbfn train-feasibility --out DIR``) as the next version of
    its own model ``name`` (kind ``feasibility``: model.onnx maps queries to p_feasible; the manifest holds the
    served threshold and the measured rates). Trajectory versions use the classifier model's default. ``name``
    None: ``mp-rbfn-feasibility`` for paper, ``mp-rbfn-<profile>-feasibility`` for another vehicle, and
    ``mp-rbfn-a0[-<profile>]-feasibility`` for a classifier of the a0 variant."""
    onnx_bytes, manifest = read_classifier(Path(classifier_dir))
    vehicle = of_manifest(manifest)
    default_name = model_name_for(vehicle, str(manifest.get("ocp_variant", "free-a0"))) + "-feasibility"
    name = name or default_name
    check_registry_vehicle(models_dir, name, vehicle, default_name)
    check_registry_fields(models_dir, name, list(manifest.get("query_fields", QUERY_FIELDS)))
    published = publish(models_dir, name, onnx_bytes, manifest)
    log.info("published feasibility classifier %s version %d at %s", name, published.version, published.path)
    return published
