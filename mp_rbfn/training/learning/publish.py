"""``mp-rbfn publish``: a trained run -> ONNX (checked for parity) -> a new registry version with its manifest."""

from __future__ import annotations

import json
import logging
import platform
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import (
    ACCELERATIONS_NAME,
    INPUT_NAME,
    JERK_NORMALISATION_M_S3,
    OUTPUT_NAME,
    REPO_MODELS_DIR,
    STATE_ORDER,
    THETAF_RANGE_RAD,
    TIME_GRID,
    query_fields,
)
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile, from_dict, of_manifest
from mp_rbfn.service.registry import DEFAULT_MODEL_NAME, ModelVersion, Registry, publish, read_manifest
from mp_rbfn.training.learning.export import OPSET, ExportError, verified_export, verified_kept_head_export
from mp_rbfn.training.learning.metrics import PAPER_TARGETS, targets_met
from mp_rbfn.training.learning.models import TrajectoryModel
from mp_rbfn.training.learning.train import METRICS_FILE, MODEL_FILE, TrainingError, file_hash, load_model
from mp_rbfn.training.learning.transfer import source_graph

log = logging.getLogger(__name__)

# The domain rule the server evaluates for ``in_domain`` (service side, no torch): the SPEC ranges and
# annulus, and the training data's support (extent, per-speed steering range) where the run recorded it.
DOMAIN_RULE = "data-support-v1"
LEGACY_DOMAIN_RULE = "spec-annulus-v1"


def input_domain(data: dict[str, Any], vehicle: VehicleProfile) -> dict[str, Any]:
    """The domain the model was trained on for ``vehicle``: SPEC ranges and the annulus rule, and the data's
    extent."""
    ranges = data.get("extent", {})
    support = data.get("steering_support")
    return {
        "rule": DOMAIN_RULE if support is not None else LEGACY_DOMAIN_RULE,
        "description": "0 <= v0 <= v_max; v0^2 tan|delta0| / wheelbase <= a_max_lat; "
        "r_min(v0) <= hypot(xf, yf) <= r_max(v0) (paper eqs. 16-17, r_max capped by v_max); "
        "thetaf within thetaf_rad; every field within data_extent; delta0 within the steering_support "
        "range of the training data at that speed (+- one v0 bin, + 0.01 rad)",
        "steering_support": support,
        "v0_m_s": [0.0, vehicle.v_max_m_s],
        "delta0_rad": [-vehicle.delta_max_rad, vehicle.delta_max_rad],
        "thetaf_rad": list(THETAF_RANGE_RAD),
        "a_max_lat_m_s2": vehicle.a_max_lat_m_s2,
        "data_extent": ranges,
    }


def manifest_input_domain(run: dict[str, Any], vehicle: VehicleProfile) -> dict[str, Any]:
    """The domain a run's manifest declares: the source version's for a run that kept its trajectory head
    (``--keep-head``: the same trajectories, so the same domain), else the run's own data support."""
    kept = run["data"].get("init_from", {}).get("input_domain")
    return kept if isinstance(kept, dict) else input_domain(run["data"], vehicle)


def library_versions() -> dict[str, str]:
    import onnx
    import onnxruntime
    import torch

    versions = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "torch": torch.__version__,
        "onnx": onnx.__version__,
        "onnxruntime": onnxruntime.__version__,
    }
    try:
        import casadi

        versions["casadi"] = str(getattr(casadi, "__version__", "?"))
    except ImportError:  # publishing does not need the solver
        pass
    return versions


def run_vehicle(run: dict[str, Any]) -> VehicleProfile:
    """The vehicle profile a run was trained for: its data's (runs from before profiles record none: paper)."""
    vehicle = run.get("data", {}).get("vehicle")
    return PAPER if vehicle is None else from_dict(vehicle, "the run's metrics.json")


def check_vehicle(run: dict[str, Any], models_dir: Path, name: str) -> VehicleProfile:
    """The run's vehicle profile, refused (TrainingError) where the run and its data, or the run and the versions
    already published under ``name``, disagree: a model's versions all answer for one vehicle."""
    from mp_rbfn.training.dataset.format import dataset_vehicle

    vehicle = run_vehicle(run)
    data_dir = Path(str(run.get("data", {}).get("dataset_dir", "")))
    if data_dir.is_dir() and not dataset_vehicle(data_dir).same_vehicle(vehicle):
        raise TrainingError(f"the run records vehicle {vehicle.name!r}, its data {data_dir} was generated for "
                            f"{dataset_vehicle(data_dir).name!r}: train again on that data")  # fmt: skip
    check_registry_vehicle(models_dir, name, vehicle, model_name_for(vehicle, run_variant(run)))
    check_registry_fields(models_dir, name, list(query_fields(run_variant(run))))
    return vehicle


def check_registry_fields(models_dir: Path, name: str, fields: list[str]) -> None:
    """TrainingError unless every version already published under ``name`` takes queries of ``fields``: a client
    of a model keeps its query width from one version to the next (manifests before query_fields: the paper's)."""
    registry = Registry(models_dir)
    for version in registry.versions(name):
        theirs = read_manifest(registry.root / name / str(version)).get("query_fields", list(query_fields("free-a0")))
        if theirs != fields:
            raise TrainingError(f"{name} version {version} takes queries ({', '.join(theirs)}), this model "
                                f"({', '.join(fields)}): publish it under its own name")  # fmt: skip


def check_registry_vehicle(models_dir: Path, name: str, vehicle: VehicleProfile, suggestion: str) -> None:
    """TrainingError unless every version already published under ``name`` answers for ``vehicle``."""
    registry = Registry(models_dir)
    for version in registry.versions(name):
        theirs = of_manifest(read_manifest(registry.root / name / str(version)))
        if not theirs.same_vehicle(vehicle):
            raise TrainingError(
                f"{name} version {version} answers for vehicle {theirs.name!r}, this one was trained for "
                f"{vehicle.name!r}: publish it under its own name (--name {suggestion})"
            )


def model_name_for(vehicle: VehicleProfile, variant: str = "free-a0") -> str:
    """SPEC: the default model is ``mp-rbfn`` (paper); a model of another profile is ``mp-rbfn-<profile>``; the a0
    variant's are ``mp-rbfn-a0`` and ``mp-rbfn-a0-<profile>``."""
    stem = f"{DEFAULT_MODEL_NAME}-a0" if variant == "a0" else DEFAULT_MODEL_NAME
    return stem if vehicle.same_vehicle(PAPER) else f"{stem}-{vehicle.name}"


def run_variant(run: dict[str, Any]) -> str:
    """The OCP variant a run's model answers (runs from before the a0 variant: the paper's, free-a0)."""
    return str(run["config"]["model"].get("variant", "free-a0"))


def run_outputs(run: dict[str, Any]) -> list[str]:
    """The graph's outputs of a run's model: trajectories, and accelerations where it learned them."""
    return [OUTPUT_NAME, ACCELERATIONS_NAME] if run["config"]["model"].get("accelerations") else [OUTPUT_NAME]


def build_manifest(run: dict[str, Any], parity: float, n_parameters: int, graph: str = "traced") -> dict[str, Any]:
    config = run["config"]
    metrics = run["test"]
    vehicle = run_vehicle(run)
    fields = query_fields(run_variant(run))
    outputs = {OUTPUT_NAME: ["N", len(TIME_GRID), len(STATE_ORDER)], ACCELERATIONS_NAME: ["N", len(TIME_GRID)]}
    return {
        "architecture": {**config["model"], "parameters": n_parameters},
        "training": {k: v for k, v in config.items() if k != "model"},
        "io": {
            "input": {"name": INPUT_NAME, "dtype": "float32", "shape": ["N", len(fields)]},
            "output": {"name": OUTPUT_NAME, "dtype": "float32", "shape": outputs[OUTPUT_NAME]},
            # every output of the graph (SPEC: accelerations [N, 31] m/s^2 where the model has it)
            "outputs": [{"name": n, "dtype": "float32", "shape": outputs[n]} for n in run_outputs(run)],
            "opset": OPSET,
            # "folded" (mp_rbfn.training.learning.export's five kernels), "traced", or "folded-lowrank" (the fast
            # variant of mp_rbfn.training.learning.fast_export, manifest "variant")
            "graph": graph,
        },
        "query_fields": list(fields),
        "ocp_variant": run_variant(run),  # "free-a0" (the paper's: a(0) free) or "a0" (a(0) = a0, the third field)
        "outputs": run_outputs(run),
        "time_grid_s": [round(float(t), 6) for t in TIME_GRID],
        "state_order": list(STATE_ORDER),
        "vehicle": vehicle.as_dict(),
        "ocp_weights": {
            "cost": "sum over nodes of ((j_long / n)^2 + (j_lat / n)^2) * dt",
            "j_long_normalisation_m_s3": JERK_NORMALISATION_M_S3,
            "j_lat_normalisation_m_s3": JERK_NORMALISATION_M_S3,
        },
        "input_domain": manifest_input_domain(run, vehicle),
        "training_data": run["data"],
        "metrics": {
            "test": metrics,
            "paper_targets": PAPER_TARGETS,
            "targets_met": targets_met(metrics),
            "onnx_parity_max_abs": parity,
        },
        "training_time_s": run["train_time_s"],
        "library_versions": library_versions(),
    }


def kept_or_verified_export(model: TrajectoryModel, run: dict[str, Any], models_dir: Path) -> tuple[bytes, float, str]:
    """(ONNX bytes, parity, graph kind): for a ``--keep-head`` run whose source graph is found as it was, that graph
    with the run's a(t) beside it (``export.verified_kept_head_export``: the trajectories bit for bit); else, and
    where that export fails its checks, ``verified_export`` (folded or traced), with a warning that says why."""
    if not run.get("config", {}).get("keep_head"):
        return verified_export(model)
    origin = run.get("data", {}).get("init_from", {})
    source = kept_head_source(origin, models_dir)
    if source is None:
        log.warning("the run kept the head of %s (sha256 %s...), which is not there as it was: exporting the run's "
                    "own model, its trajectories within the kept head's gap of that graph's, not bit for bit",
                    origin.get("path"), str(origin.get("sha256"))[:12])  # fmt: skip
        return verified_export(model)
    try:
        onnx_bytes, parity = verified_kept_head_export(model, source)
    except ExportError as exc:
        log.warning("the kept head's graph fails its checks (%s): exporting the run's own model", exc)
        return verified_export(model)
    return onnx_bytes, parity, "folded"


def kept_head_source(origin: dict[str, Any], models_dir: Path) -> Path | None:
    """The graph a ``--keep-head`` run kept (its data summary's ``init_from``): the path as recorded at training,
    as given then (relative to here, to the registry's parent, to the repository), the first whose graph has the
    sha256 the run read. None where none has."""
    given = Path(str(origin.get("path", "")))
    candidates = [Path(str(origin["resolved_path"]))] if origin.get("resolved_path") else []
    candidates += [given] if given.is_absolute() else [given, models_dir.parent / given, REPO_MODELS_DIR.parent / given]
    for source in candidates:
        graph = source_graph(source)
        if graph.is_file() and file_hash(graph) == origin.get("sha256"):
            return source
    return None


def publish_run(
    run_dir: Path,
    models_dir: Path,
    name: str | None,
    feasibility: tuple[str, int | None] | None = None,
    head_rank: int | None = None,
) -> ModelVersion:
    """Export the run's best model, check parity with PyTorch, publish as the next version of ``name``.

    ``feasibility`` (classifier name, version or None for its default) pins the classifier that serves this
    version's p_feasible (manifest ``feasibility``); without it the server's --feasibility-model serves.
    ``head_rank`` exports the fast variant instead (``mp_rbfn.training.learning.fast_export``: the head as a
    rank-``head_rank`` factorisation, held to 0.01 m added mean position error; manifest ``variant`` holds how
    far it is from the model, and ``onnx_parity_max_abs`` its max abs difference).
    ``name`` None: the SPEC name of the run's vehicle (``model_name_for``). A run whose vehicle differs from its
    data's or from the versions already under ``name`` is refused (``check_vehicle``).
    Publishing never changes the model's default: ``mp-rbfn promote`` does.
    """
    run_dir = Path(run_dir)
    try:
        run = json.loads((run_dir / METRICS_FILE).read_text())
    except FileNotFoundError:
        raise TrainingError(f"{run_dir}: no {METRICS_FILE}; train to the end first (mp-rbfn train)") from None
    name = name or model_name_for(run_vehicle(run), run_variant(run))
    check_vehicle(run, models_dir, name)
    model = load_model(run_dir / MODEL_FILE)
    variant = None
    if head_rank is None:
        onnx_bytes, parity, graph = kept_or_verified_export(model, run, models_dir)
    else:
        from mp_rbfn.training.learning.fast_export import verified_fast_export

        onnx_bytes, variant = verified_fast_export(model, head_rank)
        parity, graph = variant["added_vs_float64_model"]["max_abs"], "folded-lowrank"
    manifest = build_manifest(run, parity, model.n_parameters(), graph)
    if variant is not None:
        manifest["variant"] = variant
    if feasibility is not None:
        manifest["feasibility"] = {"model": feasibility[0], "version": feasibility[1]}
    published = publish(models_dir, name, onnx_bytes, manifest)
    log.info("published %s version %d at %s", name, published.version, published.path)
    return published
