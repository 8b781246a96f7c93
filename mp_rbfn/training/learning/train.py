"""Training: least-squares output layer alternated with Adam on the hidden layers (or the paper's plain Adam).

Why the hybrid: every model here is linear in its output layer (W, b: 155 x (K + 1) of its ~166k
parameters). For fixed hidden features phi [B, K] the best W is a linear least-squares solve, exact in
one step; Adam then only has to move the few thousand hidden parameters (Z, c, eps), and W is solved
again after every epoch (variable projection). On 2 CPU cores this reaches in minutes what 2000 epochs
of Adam on everything reach on a GPU. ``head="adam"`` trains all parameters with Adam as the paper does.

A run directory holds ``checkpoint.pt`` (written atomically after every epoch: resume by running the
same command again), ``model.pt`` (the best weights by validation loss), ``history.json``,
``metrics.json`` (held-out test split) and ``training_curve.png``.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mp_rbfn.kernel.atomic import atomic_write_bytes, atomic_write_json
from mp_rbfn.kernel.contract import steering_support

# Re-exported: the settings of a run are part of train's API.
from mp_rbfn.training.learning.config import LossWeights as LossWeights
from mp_rbfn.training.learning.config import TrainConfig as TrainConfig
from mp_rbfn.training.learning.config import TrainingError as TrainingError
from mp_rbfn.training.learning.data import Dataset, extent, mirrored, split
from mp_rbfn.training.learning.metrics import acceleration_errors, trajectory_errors
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel, head_column_fixed
from mp_rbfn.training.learning.transfer import (
    graph_gap,
    is_published_graph,
    keep_graph_head,
    published_input_domain,
    source_graph,
    transplant_features,
)

log = logging.getLogger(__name__)

CHECKPOINT_FILE = "checkpoint.pt"
MODEL_FILE = "model.pt"
HISTORY_FILE = "history.json"
METRICS_FILE = "metrics.json"
CURVE_FILE = "training_curve.png"
PREDICTIONS_FILE = "predictions.png"
_EVAL_CHUNK = 65_536
_KEEP_HEAD_CHECK = 10_000  # validation queries on which a kept head is checked against its graph
# --keep-head: the float32 weights of the graph, through float32 arithmetic in another order (the ridge-1e-6 head's
# floor is ~2.6e-4 against float64, docs/training.md): more than this is a head that was not carried over
KEEP_HEAD_TOLERANCE = 1e-3


@dataclass
class TrainResult:
    run_dir: Path
    model: TrajectoryModel
    metrics: dict[str, float]
    history: list[dict[str, float]]
    train_time_s: float
    data_summary: dict[str, Any]


ProgressFn = Callable[[int, int, dict[str, float]], None]  # (epoch, epochs, figures)


# ----------------------------------------------------------------------------------------------
def per_state_weights(weights: LossWeights, n_columns: int = 5) -> torch.Tensor:
    """[C] loss weights of the output columns: STATE_ORDER (x, y, v, delta, theta), then a where C = 6."""
    per_column = [weights.position, weights.position, weights.velocity, weights.steering, weights.heading,
                  weights.acceleration]  # fmt: skip
    return torch.tensor(per_column[:n_columns])


def weighted_mse(pred: torch.Tensor, truth: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """sum_s w_s * mean over batch and time of (pred - truth)_s^2; position counts x and y together."""
    return ((pred - truth) ** 2).mean(dim=(0, 1)).mul(weights).sum()


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda`` (a TrainingError when CUDA is not available) or ``auto`` (cuda when available)."""
    if name == "cpu":
        return torch.device("cpu")
    if name not in ("cuda", "auto"):
        raise TrainingError(f"device must be cpu, cuda or auto, got {name!r}")
    if torch.cuda.is_available():
        return torch.device("cuda")
    if name == "auto":
        return torch.device("cpu")
    why = "this torch is built without CUDA" if torch.version.cuda is None else "no CUDA device is visible"
    raise TrainingError(f"--device cuda: CUDA is not available ({why}); use --device cpu or auto")


def model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


@torch.no_grad()
def predict(model: TrajectoryModel, queries: np.ndarray) -> np.ndarray:
    """Trajectories [N, 31, 5] float64 of queries [N, F], in chunks, on the model's device."""
    return predict_outputs(model, queries)[..., :5]


@torch.no_grad()
def predict_outputs(model: TrajectoryModel, queries: np.ndarray) -> np.ndarray:
    """Every output column [N, 31, C] float64 (``TrajectoryModel.outputs``) of queries [N, F], in chunks."""
    model.eval()
    dev = model_device(model)
    out = [model.outputs(torch.as_tensor(c, dtype=torch.float32, device=dev)).double().cpu().numpy()
           for c in _chunks(queries)]  # fmt: skip
    return np.concatenate(out) if out else np.zeros((0, 31, model.n_columns))


def _chunks(a: np.ndarray, size: int = _EVAL_CHUNK) -> list[np.ndarray]:
    return [a[i : i + size] for i in range(0, len(a), size)]


@torch.no_grad()
def solve_head(model: TrajectoryModel, q: torch.Tensor, y: torch.Tensor, ridge: float) -> None:
    """Least-squares W, b of the head for the current features (float64 normal equations, on q's device).

    Columns fixed by the boundary conditions have no target; their weights are set to zero.
    """
    fixed = head_column_fixed(model)
    k = model.head.in_features
    dev = q.device
    model.phi_mean.add_(model.phi(q[:_EVAL_CHUNK]).mean(0))  # re-centre on the current features
    gram = torch.zeros(k + 1, k + 1, dtype=torch.float64, device=dev)
    rhs = torch.zeros(k + 1, model.head.out_features, dtype=torch.float64, device=dev)
    for start in range(0, len(q), _EVAL_CHUNK):
        qc, yc = q[start : start + _EVAL_CHUNK], y[start : start + _EVAL_CHUNK]
        phi = torch.cat([model.phi(qc), torch.ones(len(qc), 1, device=dev)], dim=1).double()
        target = ((model.head_target(qc, yc) - model.out_mean) / model.out_scale).double()
        target[:, fixed] = 0.0
        gram += phi.T @ phi
        rhs += phi.T @ target
    reg = ridge * gram.diagonal().mean()
    gram.diagonal().add_(reg)
    solution = torch.linalg.solve(gram, rhs)  # [K + 1, 155]
    solution[:, fixed] = 0.0
    model.head.weight.copy_(solution[:k].T.float())
    model.head.bias.copy_(solution[k].float())


def initial_model(path: Path, config: ModelConfig) -> TrajectoryModel:
    """The model of an earlier run to start from; its architecture must be the one asked for."""
    model = load_model(path)
    if model.config != config:
        raise TrainingError(
            f"{path} is a {model.config.as_dict()} model; the flags ask for {config.as_dict()} (--init-from keeps the "
            "architecture: give the same --arch, --boundary, --kernel and --latent)"
        )
    model.train()
    return model


def file_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def data_hash(data: Dataset) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(data.queries, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(data.trajectories, dtype=np.float64).tobytes())
    return h.hexdigest()


# ----------------------------------------------------------------------------------------------
class Trainer:
    """One training run in ``run_dir``; ``run()`` resumes from the run's checkpoint when there is one."""

    def __init__(self, data: Dataset, config: TrainConfig, run_dir: Path, data_info: dict[str, Any] | None = None):
        config.validate()
        if len(data) < 10:
            raise TrainingError(f"the dataset holds {len(data)} MPs; training needs at least 10")
        if config.model.variant != data.variant:
            raise TrainingError(f"the model is of the {config.model.variant} variant, the data of {data.variant} "
                                f"({len(data.fields)} query fields)")  # fmt: skip
        if config.model.accelerations and data.accelerations is None:
            raise TrainingError("the data holds no a(t) to learn the accelerations output from: "
                                "give --no-accelerations")  # fmt: skip
        self.config = config
        self.run_dir = Path(run_dir)
        self.data = data
        self.parts = split(data.queries, config.seed, config.test_fraction, config.val_fraction)
        train = data.subset(self.parts.train)
        self.train = mirrored(train) if config.mirror else train
        self.val = data.subset(self.parts.val)
        self.test = data.subset(self.parts.test)
        self.data_summary = {
            "size": len(data),
            "train": len(self.parts.train),
            "train_with_mirrored": len(self.train),
            "validation": len(self.parts.val),
            "test": len(self.parts.test),
            "data_hash": data_hash(data),
            "extent": extent(self.train.queries),
            "steering_support": steering_support(self.train.queries),
            **(data_info or {}),
        }
        self.device = resolve_device(config.device)
        self.data_summary["device"] = str(self.device)
        torch.manual_seed(config.seed)
        self.with_accelerations = config.model.accelerations
        q = torch.as_tensor(self.train.queries, dtype=torch.float32)
        y = torch.as_tensor(self._targets(self.train), dtype=torch.float32)  # [N, 31, C]
        if config.init_from and is_published_graph(Path(config.init_from)):
            # a published model's features, the statistics of this data (training.learning.transfer)
            self.model = TrajectoryModel(config.model)
            self.model.fit_statistics(q, y, seed=config.seed)
            a0_row = transplant_features(self.model, Path(config.init_from), q, config.seed, config.a0_row_scale)
            # the path as given and where it was then: publish finds the graph a --keep-head run kept by either
            self.data_summary["init_from"] = {"path": config.init_from,
                                              "resolved_path": str(Path(config.init_from).resolve()),
                                              "sha256": file_hash(source_graph(Path(config.init_from))),
                                              "features": "folded graph"}  # fmt: skip
            if a0_row:  # a paper graph: its features got an a0 row
                self.data_summary["init_from"]["a0_row_scale"] = config.a0_row_scale
        elif config.init_from:
            self.model = initial_model(Path(config.init_from), config.model)
            self.data_summary["init_from"] = {"path": config.init_from, "sha256": file_hash(Path(config.init_from))}
        else:
            self.model = TrajectoryModel(config.model)
            # Statistics and initialisation on the CPU (its seeded generator): the same start on every device.
            self.model.fit_statistics(q, y, seed=config.seed)
        self.model.to(self.device)
        self.q, self.y = q.to(self.device), y.to(self.device)
        self.weights = per_state_weights(config.weights, self.model.n_columns).to(self.device)
        self.history: list[dict[str, float]] = []
        self.best: dict[str, Any] = {"val_loss": math.inf, "epoch": -1, "state": None}
        self.epoch = 0
        self.elapsed_s = 0.0
        params = (
            self.model.features.parameters() if config.head == "lstsq" else self.model.parameters()
        )  # the head's W is solved, not descended, in the hybrid
        self.optimizer = torch.optim.Adam(params, lr=config.lr, betas=config.betas)
        steps = max(config.epochs, 1)  # --epochs 0 (head re-solve only) has no schedule to run
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda e: self._lr_factor(e, steps))
        self.rng = torch.Generator().manual_seed(config.seed + 1)  # on the CPU: the same batches on every device

    def _targets(self, data: Dataset) -> np.ndarray:
        """What the model learns [N, 31, C]: the trajectories, with a(t) as a sixth column where it has it."""
        return data.targets() if self.with_accelerations else data.trajectories

    def _lr_factor(self, epoch: int, epochs: int) -> float:
        if self.config.lr_schedule == "constant":
            return 1.0
        floor = 1.0 / 20.0
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * min(epoch, epochs) / epochs))

    # -- checkpoints ------------------------------------------------------------------------------
    def _identity(self) -> dict[str, Any]:
        config = self.config.as_dict()
        config.pop("device")  # where it runs is not what it is: a run may resume on another device
        return {"config": config, "data_hash": self.data_summary["data_hash"]}

    def save_checkpoint(self) -> None:
        state = {
            "identity": self._identity(),
            "epoch": self.epoch,
            "elapsed_s": self.elapsed_s,
            "model": _cpu_state(self.model),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "rng": self.rng.get_state(),
            "history": self.history,
            "best": self.best,
        }
        buf = io.BytesIO()
        torch.save(state, buf)
        atomic_write_bytes(self.run_dir / CHECKPOINT_FILE, buf.getvalue())

    def try_resume(self) -> bool:
        path = self.run_dir / CHECKPOINT_FILE
        if not path.exists():
            return False
        try:
            state = torch.load(path, weights_only=False, map_location="cpu")
        except Exception as exc:  # a torn or foreign file: say so rather than train over it
            raise TrainingError(f"{path} is unreadable ({exc}); delete it to start over") from None
        if json.dumps(state.get("identity"), sort_keys=True) != json.dumps(self._identity(), sort_keys=True):
            raise TrainingError(
                f"{self.run_dir} holds a run with other settings or data; use another --out or delete it"
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])  # moves its moments to the parameters' device
        self.scheduler.load_state_dict(state["scheduler"])
        self.rng.set_state(state["rng"])
        self.epoch, self.elapsed_s = state["epoch"], state["elapsed_s"]
        self.history, self.best = state["history"], state["best"]
        log.info("resumed %s at epoch %d of %d", self.run_dir, self.epoch, self.config.epochs)
        return True

    # -- the loop ---------------------------------------------------------------------------------
    def run(self, progress: ProgressFn | None = None) -> TrainResult:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if not self.try_resume():
            t0 = time.perf_counter()
            if self.config.head == "lstsq":
                self._solve_head()  # minutes on a large dataset: it counts as training time
            self.elapsed_s += time.perf_counter() - t0
            self._record(train_loss=float("nan"), seconds=self.elapsed_s)
            self.save_checkpoint()
        while self.epoch < self.config.epochs:
            t0 = time.perf_counter()
            train_loss = self._epoch()
            if self.config.head == "lstsq":
                self._solve_head()
            self.epoch += 1
            self.elapsed_s += time.perf_counter() - t0
            figures = self._record(train_loss, time.perf_counter() - t0)
            self.save_checkpoint()
            if progress:
                progress(self.epoch, self.config.epochs, figures)
        return self.finish()

    def _epoch(self) -> float:
        self.model.train()
        order = torch.randperm(len(self.q), generator=self.rng)
        total, count = 0.0, 0
        for start in range(0, len(order), self.config.batch_size):
            idx = order[start : start + self.config.batch_size].to(self.device)
            loss = weighted_mse(self.model.outputs(self.q[idx]), self.y[idx], self.weights)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            total += loss.item() * len(idx)
            count += len(idx)
        self.scheduler.step()
        return total / max(count, 1)

    def _solve_head(self) -> None:
        n = min(self.config.lstsq_rows or len(self.q), len(self.q))
        rows = torch.randperm(len(self.q), generator=self.rng)[:n].to(self.device)
        solve_head(self.model, self.q[rows], self.y[rows], self.config.ridge)
        if self.config.keep_head:  # the published graph's trajectories, this data's a(t)
            source = Path(self.config.init_from)
            keep_graph_head(self.model, source)
            gap = graph_gap(self.model.cpu(), source, self.val.queries[:_KEEP_HEAD_CHECK])
            self.model.to(self.device)
            self.data_summary["init_from"]["kept_head_max_gap"] = gap
            # The trajectories are the source's, so where they are trusted is too: its domain, not this data's
            # support (a small a(t) dataset's per-speed steering range would call most of its domain outside).
            self.data_summary["init_from"]["input_domain"] = published_input_domain(source)
            if not gap <= KEEP_HEAD_TOLERANCE:
                raise TrainingError(f"--keep-head: the trajectories differ from {source}'s by {gap:.2e} > "
                                    f"{KEEP_HEAD_TOLERANCE:.0e} (a graph of another layout?)")  # fmt: skip

    def _record(self, train_loss: float, seconds: float) -> dict[str, float]:
        pred = predict_outputs(self.model, self.val.queries)
        val_loss = float(
            weighted_mse(torch.as_tensor(pred), torch.as_tensor(self._targets(self.val)), self.weights.cpu().double())
        )
        errors = trajectory_errors(pred[..., :5], self.val.trajectories, self.val.queries)
        figures = {
            "epoch": self.epoch,
            "train_loss": train_loss,
            "val_loss": val_loss,
            "val_position_m": errors["position_m"],
            "val_velocity_m_s": errors["velocity_m_s"],
            "val_heading_rad": errors["heading_rad"],
            "lr": self.optimizer.param_groups[0]["lr"],
            "seconds": seconds,
            "elapsed_s": self.elapsed_s,
        }
        self.history.append(figures)
        if val_loss < self.best["val_loss"]:
            state = _cpu_state(self.model)
            self.best = {"val_loss": val_loss, "epoch": self.epoch, "state": state}
        return figures

    def finish(self) -> TrainResult:
        """Best weights by validation loss, scored once on the test split; writes the run's files."""
        self.model.load_state_dict(self.best["state"])
        self.model.eval()
        outputs = predict_outputs(self.model, self.test.queries)
        pred = outputs[..., :5]
        self.model.to("cpu")  # the saved and returned model lives on the CPU, whatever it trained on
        metrics = trajectory_errors(pred, self.test.trajectories, self.test.queries)
        test_targets = self._targets(self.test)
        metrics["mse_weighted"] = float(
            weighted_mse(torch.as_tensor(outputs), torch.as_tensor(test_targets), self.weights.cpu().double())
        )
        if self.with_accelerations:
            metrics |= acceleration_errors(outputs[..., 5], test_targets[..., 5])
        metrics["best_epoch"] = self.best["epoch"]
        save_model(self.run_dir / MODEL_FILE, self.model)
        atomic_write_json(self.run_dir / HISTORY_FILE, self.history)
        atomic_write_json(
            self.run_dir / METRICS_FILE,
            {
                "test": metrics,
                "config": self.config.as_dict(),
                "data": self.data_summary,
                "train_time_s": self.elapsed_s,
                "device": str(self.device),
                "parameters": self.model.n_parameters(),
            },
        )
        from mp_rbfn.training.learning.train_plots import plot_predictions, plot_training_curve

        plot_training_curve(self.history, self.run_dir / CURVE_FILE, title=self.config.model.label)
        pick = sample_rows(self.test.queries)
        plot_predictions(
            self.test.queries[pick], self.test.trajectories[pick], pred[pick], self.run_dir / PREDICTIONS_FILE,
            title=f"{self.config.model.label}: held-out test MPs", label=self.config.model.label,
        )  # fmt: skip
        return TrainResult(self.run_dir, self.model, metrics, self.history, self.elapsed_s, self.data_summary)


def sample_rows(queries: np.ndarray, count: int = 6, seed: int = 0) -> np.ndarray:
    """Rows to plot: spread over speeds and final yaws (one per speed sextile, the largest |thetaf| first)."""
    rng = np.random.default_rng(seed)
    order = np.argsort(queries[:, 0], kind="stable")
    picks = []
    for chunk in np.array_split(order, min(count, len(order))):
        turning = chunk[np.abs(queries[chunk, 4]) >= np.quantile(np.abs(queries[chunk, 4]), 0.5)]
        picks.append(int(rng.choice(turning if len(turning) else chunk)))
    return np.array(picks, dtype=np.int64)


# ----------------------------------------------------------------------------------------------
def _cpu_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """A copy of the model's state on the CPU (checkpoints and saved models load on any machine)."""
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


def save_model(path: Path, model: TrajectoryModel) -> None:
    buf = io.BytesIO()
    torch.save({"config": model.config.as_dict(), "state": _cpu_state(model)}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_model(path: Path) -> TrajectoryModel:
    try:
        raw = torch.load(path, weights_only=True)
    except FileNotFoundError:
        raise TrainingError(f"{path}: no trained model there (run mp-rbfn train first)") from None
    except Exception as exc:
        raise TrainingError(f"{path}: not a model file ({exc})") from None
    config = {"accelerations": False, **raw["config"]}  # model files from before the accelerations output
    model = TrajectoryModel(ModelConfig(**config))
    model.load_state_dict(raw["state"])
    model.eval()
    return model
