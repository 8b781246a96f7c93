"""The OCP-feasibility classifier behind ``p_feasible`` (SPEC "Answers a planner can trust").

A small MLP on a few analytic features of the query (the reachable annulus of paper eqs. 16-17, the g-g
use at t = 0, the end point's bearing and the arc consistency thetaf - 2 bearing), computed inside the
network, so the exported ONNX graph takes raw SI queries: ``queries`` float32 [N, 5] -> ``p_feasible``
float32 [N] (the probability that the OCP has a solution).

Labels come from what generation recorded (``mp_rbfn.training.dataset.format``):

- feasible: every shard's ``queries``;
- infeasible at the boundary: every shard's ``infeasible_queries`` (the flood fill's one-cell boundary);
- infeasible away from it: the flood fill attempts every admissible 6-neighbour of a feasible cell, so a
  lattice cell without a feasible cell in its 3 x 3 x 3 neighbourhood is beyond the boundary. Points drawn
  at random in such cells of each task (same v0, delta0) are labelled infeasible;
- certainly infeasible: queries drawn from the off-grid distribution (``dataset.offgrid.sample_queries``, with
  seeds other than the test set's) that a sound necessary condition rejects (``domain.end_pose_admissible``).

Every query enters with its mirror image (y -> -y). The split is by task (shard), so the threshold is
calibrated on queries the network never saw: the served threshold is the largest one that accepts
``target_acceptance`` of the validation tasks' feasible queries or, better (``recalibrate``), of the feasible
queries of an off-grid calibration set (``mp-rbfn testset --seed S``, S other than the test set's 0): the
distribution planners query and the test set measures, which the lattice tasks are not. The trained classifier
is a directory ``feasibility.onnx`` + ``feasibility.json`` (threshold, rates, training summary);
``mp-rbfn publish-feasibility`` puts it in the registry as its own model (``mp-rbfn-feasibility``), see
``docs/planner-guide.md``.
"""

from __future__ import annotations

import io
import itertools
import json
import logging
import time
import warnings
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from mp_rbfn.kernel.atomic import atomic_write_bytes, atomic_write_json
from mp_rbfn.kernel.contract import INPUT_NAME, QUERY_FIELDS, SamplingGrid, r_max, r_min
from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.dataset.format import dataset_vehicle, shard_paths

log = logging.getLogger(__name__)

CLASSIFIER_ONNX = "feasibility.onnx"
CLASSIFIER_JSON = "feasibility.json"
OUTPUT_NAME = "p_feasible"
KIND = "feasibility"
DEFAULT_CLASSIFIER_NAME = "mp-rbfn-feasibility"
OPSET = 17
PARITY_TOLERANCE = 1e-5
_N_FEATURES = 17


class FeasibilityError(MpRbfnError):
    """No usable training data, or an export that does not reproduce the network."""


@dataclass(frozen=True)
class ClassifierConfig:
    hidden: int = 64
    layers: int = 3
    epochs: int = 30
    batch_size: int = 8192
    lr: float = 5e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.15  # of the tasks (shards)
    target_acceptance: float = 0.99  # of the validation tasks' feasible queries, at the served threshold
    synthetic_per_task: int = 1500  # drawn per task, kept where beyond the boundary
    screened_draws: int = 200_000  # off-grid draws for certainly-infeasible queries
    seed: int = 0


class FeasibilityNet(nn.Module):
    """queries [N, 5] (raw SI) -> logit [N]; ``forward_probability`` is what the ONNX graph computes."""

    def __init__(self, hidden: int = 64, layers: int = 3, vehicle: VehicleProfile = PAPER) -> None:
        super().__init__()
        dims = [_N_FEATURES, *([hidden] * layers)]
        blocks: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        blocks.append(nn.Linear(dims[-1], 1))
        self.mlp = nn.Sequential(*blocks)
        self.hidden, self.layers = hidden, layers
        self.vehicle = vehicle  # its numbers are constants of the features (and so of the exported graph)

    def features(self, q: torch.Tensor) -> torch.Tensor:
        v = q[:, 0].clamp(min=0.0)
        d0, xf, yf, th = q[:, 1], q[:, 2], q[:, 3], q[:, 4]
        veh = self.vehicle
        a_bar = veh.a_max_long_m_s2 * torch.clamp(veh.v_switch_m_s / v.clamp(min=1e-3), max=1.0)
        t1 = ((veh.v_max_m_s - v) / a_bar).clamp(0.0, 3.0)
        reach = v * t1 + 0.5 * a_bar * t1**2 + veh.v_max_m_s * (3.0 - t1)  # r_max, paper eq. 17 capped
        stop = v**2 / (2.0 * abs(veh.a_min_m_s2))  # r_min, eq. 16
        radius = torch.sqrt(xf**2 + yf**2 + 1e-6)
        lat0 = v**2 * torch.tan(d0) / veh.wheelbase_m / veh.a_max_lat_m_s2
        bearing = torch.atan2(yf, xf)
        v_avg = radius / 3.0  # the mean speed a 3 s path at least as long as the chord needs
        tan0 = torch.tan(d0)
        feats = [
            v / 14.0 - 1.0, d0, lat0, xf / reach, yf / reach, (radius - stop) / (reach - stop + 1e-3),
            th / 1.6, bearing, th - 2.0 * bearing, radius / 40.0, v * th / 28.0,
            v_avg / 14.0 - 1.0, (v_avg - v) / 10.0,
            2.0 * (radius - 3.0 * v) / 9.0 / veh.a_max_long_m_s2,  # mean acceleration to cover the chord
            radius * th / 9.0 / veh.a_max_lat_m_s2,  # mean lateral acceleration of turning by thetaf over it
            (th - v_avg * tan0 * 3.0 / veh.wheelbase_m) / 1.6,  # heading change the initial steering would give
            v_avg**2 * tan0 / veh.wheelbase_m / veh.a_max_lat_m_s2,
        ]  # fmt: skip
        return torch.stack(feats, dim=1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.mlp(self.features(q)).squeeze(1)
        return out


class _Probability(nn.Module):
    def __init__(self, net: FeasibilityNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.net(q))


# ----------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------
@dataclass
class LabelledQueries:
    queries: np.ndarray  # float32 [M, 5]
    feasible: np.ndarray  # bool [M]
    task: np.ndarray  # int [M]: shard index, -1 for the off-grid screened draws
    source: np.ndarray  # int8 [M]: 0 feasible, 1 boundary, 2 beyond the boundary, 3 screened
    counts: dict[str, int] = field(default_factory=dict)
    vehicle: VehicleProfile = PAPER  # the profile the dataset was generated for


def _cells(q: np.ndarray, grid: SamplingGrid) -> np.ndarray:
    """Lattice cell (ix, iy, itheta) of end poses jittered by at most half a step: [M, 3] int."""
    return np.stack(
        [
            np.rint(q[:, 2] / grid.xf_step),
            np.rint(q[:, 3] / grid.yf_step),
            np.rint((q[:, 4] - grid.thetaf_min) / grid.thetaf_step),
        ],
        axis=1,
    ).astype(np.int64)


def _beyond_boundary(
    feasible: np.ndarray,
    v0: float,
    delta0: float,
    n: int,
    rng: np.random.Generator,
    grid: SamplingGrid,
    vehicle: VehicleProfile,
) -> np.ndarray:
    """Up to ``n`` queries of one task (v0, delta0) in lattice cells without a feasible cell in their 3x3x3
    neighbourhood (see the module docstring), half drawn like the off-grid set, half uniform in the annulus."""
    lo, hi = float(r_min(v0, vehicle)), float(r_max(v0, vehicle))
    half = n // 2
    s = rng.uniform(lo, hi, half)
    th = rng.uniform(grid.thetaf_min, grid.thetaf_max, half)
    off = rng.uniform(-0.3, 0.3, half) * s
    t = np.where(np.abs(th) < 1e-9, 1e-9, th)
    arc = np.stack([s * np.sin(t) / t - off * np.sin(th), s * (1 - np.cos(t)) / t + off * np.cos(th), th], axis=1)
    r = np.sqrt(rng.uniform(lo**2, hi**2, n - half))
    b = rng.uniform(-np.pi, np.pi, n - half)
    uni = np.stack([r * np.cos(b), r * np.sin(b), rng.uniform(grid.thetaf_min, grid.thetaf_max, n - half)], axis=1)
    ends = np.concatenate([arc, uni])
    q = np.concatenate([np.tile([v0, delta0], (len(ends), 1)), ends], axis=1)
    radius = np.hypot(q[:, 2], q[:, 3])
    q = q[(radius >= lo) & (radius <= hi)]
    if len(feasible) == 0:
        return q
    cells, occupied = _cells(q, grid), _cells(feasible, grid)
    origin = occupied.min(axis=0) - 2
    shape = occupied.max(axis=0) - origin + 3
    mark = np.zeros(tuple(shape), dtype=bool)
    o = occupied - origin
    for dx in (-1, 0, 1):  # dilate the feasible cells by one cell in every direction
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                mark[o[:, 0] + dx, o[:, 1] + dy, o[:, 2] + dz] = True
    c = cells - origin
    inside = np.all((c >= 0) & (c < shape), axis=1)
    near = np.zeros(len(q), dtype=bool)
    near[inside] = mark[c[inside, 0], c[inside, 1], c[inside, 2]]
    return q[~near]


def screened_queries(n: int, vehicle: VehicleProfile, seeds: tuple[int, ...] = (11, 12, 13)) -> np.ndarray:
    """Off-grid draws for ``vehicle`` (never a test set's seeds 0 and 1) that a sound necessary condition rejects."""
    from mp_rbfn.training.dataset.domain import end_pose_admissible
    from mp_rbfn.training.dataset.offgrid import sample_queries

    per = max(1, n // len(seeds))
    q = np.concatenate([sample_queries(per, seed, vehicle) for seed in seeds])
    return q[~end_pose_admissible(q, vehicle)]


def labelled_queries(data_dir: Path, config: ClassifierConfig, grid: SamplingGrid | None = None) -> LabelledQueries:
    """All labelled queries of a dataset directory (its shards), see the module docstring."""
    grid = grid or SamplingGrid()
    vehicle = dataset_vehicle(Path(data_dir))
    rng = np.random.default_rng([config.seed, 7])
    parts: list[tuple[np.ndarray, bool, int, int]] = []
    paths = shard_paths(Path(data_dir))
    if not paths:
        raise FeasibilityError(f"{data_dir} holds no shards (mp-rbfn generate --out {data_dir})")
    for index, path in enumerate(paths):
        with np.load(path) as shard:
            good, bad = shard["queries"].astype(np.float64), shard["infeasible_queries"].astype(np.float64)
        start = good if len(good) else bad
        if len(start) == 0:
            continue
        v0, delta0 = float(start[0, 0]), float(start[0, 1])
        parts += [(good, True, index, 0), (bad, False, index, 1)]
        beyond = _beyond_boundary(good, v0, delta0, config.synthetic_per_task, rng, grid, vehicle)
        parts.append((beyond, False, index, 2))
    if config.screened_draws:
        parts.append((screened_queries(config.screened_draws, vehicle), False, -1, 3))
    queries = np.concatenate([p[0] for p in parts]).astype(np.float32)
    feasible = np.concatenate([np.full(len(p[0]), p[1]) for p in parts])
    task = np.concatenate([np.full(len(p[0]), p[2]) for p in parts])
    source = np.concatenate([np.full(len(p[0]), p[3], dtype=np.int8) for p in parts])
    names = ("feasible", "boundary", "beyond_boundary", "screened")
    counts = {name: int((source == i).sum()) for i, name in enumerate(names)}
    counts["tasks"] = len(paths)
    if not feasible.any() or feasible.all():
        raise FeasibilityError(f"{data_dir}: need both feasible and infeasible queries, got {counts}")
    return LabelledQueries(queries, feasible, task, source, counts, vehicle)


def mirrored(q: np.ndarray) -> np.ndarray:
    """(v0, delta0, xf, yf, thetaf) -> (v0, -delta0, xf, -yf, -thetaf): the OCP is symmetric in y."""
    out = q.copy()
    out[:, [1, 3, 4]] *= -1
    return out


# ----------------------------------------------------------------------------------------------
# Training, calibration, export
# ----------------------------------------------------------------------------------------------
@dataclass
class TrainedClassifier:
    net: FeasibilityNet
    threshold: float
    report: dict[str, Any]
    onnx_bytes: bytes = b""


def rates(p: np.ndarray, feasible: np.ndarray, threshold: float) -> dict[str, float]:
    """Share of feasible queries accepted (p >= threshold) and of infeasible ones rejected."""
    accept = p >= threshold
    return {
        "feasible_accepted": float(accept[feasible].mean()) if feasible.any() else float("nan"),
        "infeasible_rejected": float((~accept[~feasible]).mean()) if (~feasible).any() else float("nan"),
        "n_feasible": int(feasible.sum()),
        "n_infeasible": int((~feasible).sum()),
    }


def calibrate(p_feasible: np.ndarray, target_acceptance: float) -> float:
    """The largest threshold that accepts at least ``target_acceptance`` of these feasible queries' p."""
    p = np.sort(p_feasible.astype(np.float64))
    k = int(np.floor((1.0 - target_acceptance) * len(p)))
    return float(np.nextafter(np.float32(p[min(k, len(p) - 1)]), np.float32(0.0)))


def train_classifier(
    data: LabelledQueries,
    config: ClassifierConfig,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainedClassifier:
    """Train on the training tasks, pick the best epoch and the threshold on the validation tasks."""
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    tasks = np.unique(data.task[data.task >= 0])
    val_tasks = rng.choice(tasks, max(1, round(config.val_fraction * len(tasks))), replace=False)
    is_val = np.isin(data.task, val_tasks)
    screened = data.task < 0
    is_val |= screened & (rng.random(len(data.task)) < config.val_fraction)
    train_q = np.concatenate([data.queries[~is_val], mirrored(data.queries[~is_val])])
    train_y = np.concatenate([data.feasible[~is_val]] * 2)
    val_q, val_y = data.queries[is_val], data.feasible[is_val]
    if not val_y.any() or val_y.all():
        raise FeasibilityError("the validation tasks need feasible and infeasible queries: use more tasks")
    net = FeasibilityNet(config.hidden, config.layers, data.vehicle)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, int(np.ceil(len(train_q) / config.batch_size)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, config.lr, total_steps=config.epochs * steps_per_epoch)
    pos_weight = torch.tensor(float((~train_y).sum()) / max(1.0, float(train_y.sum())))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)  # both classes weigh the same in total
    xt, yt = torch.from_numpy(train_q), torch.from_numpy(train_y.astype(np.float32))
    best: tuple[float, dict[str, torch.Tensor], int] = (np.inf, {}, 0)
    started = time.perf_counter()
    for epoch in range(1, config.epochs + 1):
        net.train()
        order = torch.from_numpy(rng.permutation(len(xt)))
        total = 0.0
        for i in range(steps_per_epoch):
            idx = order[i * config.batch_size : (i + 1) * config.batch_size]
            loss = loss_fn(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        p_val = predict_probability(net, val_q)
        threshold = calibrate(p_val[val_y], config.target_acceptance)
        val = rates(p_val, val_y, threshold)
        score = 1.0 - val["infeasible_rejected"]  # at the calibrated acceptance: the rejection decides
        if score < best[0]:
            best = (score, {k: v.detach().clone() for k, v in net.state_dict().items()}, epoch)
        if progress is not None:
            progress(epoch, config.epochs, {"loss": total / len(xt), "val_rejected": val["infeasible_rejected"],
                                            "val_accepted": val["feasible_accepted"]})  # fmt: skip
    net.load_state_dict(best[1])
    p_val = predict_probability(net, val_q)
    threshold = calibrate(p_val[val_y], config.target_acceptance)
    report: dict[str, Any] = {
        "config": asdict(config),
        "data": data.counts,
        "train_queries": len(train_q),
        "validation_tasks": len(val_tasks),
        "best_epoch": best[2],
        "threshold": threshold,
        "validation": rates(p_val, val_y, threshold),
        "train_time_s": time.perf_counter() - started,
    }
    return TrainedClassifier(net, threshold, report)


def predict_probability(net: FeasibilityNet, queries: np.ndarray, batch: int = 65536) -> np.ndarray:
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(queries), batch):
            out.append(torch.sigmoid(net(torch.from_numpy(np.asarray(queries[i : i + batch], np.float32)))).numpy())
    return np.concatenate(out) if out else np.zeros(0, np.float32)


def export_classifier(net: FeasibilityNet, check_queries: np.ndarray) -> bytes:
    """ONNX (opset 17): ``queries`` float32 [N, 5] -> ``p_feasible`` float32 [N]; checked and parity-tested."""
    import onnx
    import onnxruntime as ort

    net.eval()
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            _Probability(net), (torch.zeros(2, len(QUERY_FIELDS)),), buf,  # type: ignore[arg-type]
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
    from mp_rbfn.training.learning.publish import library_versions

    return {
        "kind": KIND,
        "architecture": {
            "architecture": "feasibility-mlp",
            "hidden": trained.net.hidden,
            "layers": trained.net.layers,
            "parameters": sum(p.numel() for p in trained.net.parameters()),
        },
        "io": {
            "input": {"name": INPUT_NAME, "dtype": "float32", "shape": ["N", len(QUERY_FIELDS)]},
            "output": {"name": OUTPUT_NAME, "dtype": "float32", "shape": ["N"]},
            "opset": OPSET,
        },
        "threshold": trained.threshold,
        "query_fields": list(QUERY_FIELDS),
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


def load_offgrid(path: Path, vehicle: str | None = None) -> dict[str, np.ndarray]:
    """An off-grid set (``mp-rbfn testset``); with ``vehicle``, refused unless it was drawn for that profile."""
    with np.load(path) as arrays:
        data = {k: arrays[k] for k in arrays.files}
    drawn_for = str(data.get("vehicle", "paper"))  # sets made before profiles are the paper's
    if vehicle is not None and drawn_for != vehicle:
        raise FeasibilityError(f"{path} was drawn for vehicle {drawn_for!r}, the classifier is for {vehicle!r}")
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
    sets = [load_offgrid(path, vehicle) for path in calibration_paths]
    seeds = [int(c.get("seed", -1)) for c in sets]
    if testset_path is not None and int(load_offgrid(testset_path, vehicle).get("seed", -2)) in seeds:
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
        metrics["test"] = {**evaluate_testset(onnx_bytes, threshold, load_offgrid(testset_path, vehicle)),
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
        arrays = load_offgrid(testset_path, data.vehicle.name)
        test = evaluate_testset(trained.onnx_bytes, trained.threshold, arrays)
        test["testset"] = str(testset_path)
    manifest = classifier_manifest(trained, data_dir, test)
    write_classifier(Path(out_dir), trained.onnx_bytes, manifest)
    return manifest
