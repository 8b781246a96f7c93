"""``mp-rbfn evaluate``: the paper's Tables I-IV and Fig. 1 on our data, our figures beside the paper's.

Every model is trained (or its finished run reused: runs resume) with the same settings on the same
seeded split and scored on the same held-out test split; the analytic baseline is scored on the same
test MPs. Timing (Table IV) measures every method in one run on the same queries.
"""

from __future__ import annotations

import logging
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME
from mp_rbfn.training.learning.data import Dataset, split
from mp_rbfn.training.learning.metrics import YAW_BINS_RAD, trajectory_errors
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
from mp_rbfn.training.learning.train import TrainConfig, Trainer, predict

log = logging.getLogger(__name__)

SIZES = (50, 3_500, 13_000)  # Table IV's tree sizes


@dataclass(frozen=True)
class Entry:
    key: str
    config: ModelConfig


def paper_config(architecture: Any, boundary: Any, kernel: Any = "gaussian") -> ModelConfig:
    """The paper's models output trajectories only (no accelerations head): their parameter counts are Table II's."""
    return ModelConfig(architecture, boundary, kernel, accelerations=False)


# Table I: the kernels (MP-RBFN with its interpolation branch, as in the paper); Table II: the models.
KERNELS = (
    Entry("mp-rbfn-gaussian", paper_config("mp-rbfn", "interp", "gaussian")),
    Entry("mp-rbfn-inverse-quadratic", paper_config("mp-rbfn", "interp", "inverse_quadratic")),
    Entry("mp-rbfn-inverse-multiquadric", paper_config("mp-rbfn", "interp", "inverse_multiquadric")),
)
MODELS = (
    Entry("mlp-sigmoid", paper_config("mlp-sigmoid", "none")),
    Entry("mlp-tanh", paper_config("mlp-tanh", "none")),
    Entry("rbfn", paper_config("rbfn", "none")),
    Entry("mp-rbfn-none", paper_config("mp-rbfn", "none")),
    KERNELS[0],
    Entry("mp-rbfn-exact", paper_config("mp-rbfn", "exact")),
)
# The paper's figures (Tables I-IV); None where the paper has none.
PAPER_MSE = {"gaussian": 0.24, "inverse_quadratic": 0.36, "inverse_multiquadric": 0.34}
PAPER_TABLE2 = {
    "analytic": (3.17, 0.98, 0.29), "mlp-sigmoid": (0.51, 0.31, 0.01), "mlp-tanh": (0.49, 0.34, 0.03),
    "mp-rbfn-none": (0.24, 0.17, 0.02), "mp-rbfn-gaussian": (0.23, 0.17, 0.02),
}  # fmt: skip
PAPER_TABLE3 = {
    "analytic": (1.40, 4.06, 6.02), "mlp-sigmoid": (0.47, 0.49, 0.63), "mlp-tanh": (0.46, 0.47, 0.58),
    "mp-rbfn-none": (0.23, 0.23, 0.31), "mp-rbfn-gaussian": (0.22, 0.22, 0.30),
}  # fmt: skip
PAPER_VALID_SHARE = (0.60, 0.51, 0.12)


@dataclass(frozen=True)
class EvalSettings:
    train: TrainConfig
    quick: bool = False
    timing_repeats: int = 30
    ocp_solves: int | None = None  # None: as many as each size (full mode); quick mode: a sample, extrapolated


def evaluate(
    data: Dataset, settings: EvalSettings, runs_dir: Path, progress: Callable[[str], None] = print
) -> dict[str, Any]:
    """Train/reuse every model, score it and the analytic MP on the test split, time everything."""
    from mp_rbfn.training.paper.analytic import analytic_primitives

    parts = split(data.queries, settings.train.seed, settings.train.test_fraction, settings.train.val_fraction)
    test = data.subset(parts.test)
    results: dict[str, Any] = {"models": {}, "test_size": len(test), "data_size": len(data)}
    trained: dict[str, TrajectoryModel] = {}
    for entry in _unique(KERNELS + MODELS):
        config = replace(settings.train, model=replace(entry.config, latent=settings.train.model.latent))
        progress(f"training {entry.key} ({config.model.label})")
        result = Trainer(data, config, runs_dir / entry.key).run()
        trained[entry.key] = result.model
        results["models"][entry.key] = {"label": config.model.label, "kernel": entry.config.kernel,
                                        "metrics": result.metrics, "train_time_s": result.train_time_s}  # fmt: skip
    v_final = test.trajectories[:, -1, 2]
    analytic = analytic_primitives(test.queries, v_final, vehicle=data.vehicle)
    valid = analytic.valid
    all_errors = trajectory_errors(analytic.trajectories, test.trajectories, test.queries)
    valid_errors = (
        trajectory_errors(analytic.trajectories[valid], test.trajectories[valid], test.queries[valid])
        if valid.any() else {}
    )  # fmt: skip
    shares = []
    for yaw in YAW_BINS_RAD:
        in_bin = np.abs(np.abs(test.queries[:, 4]) - yaw) < 1e-3
        shares.append(float(valid[in_bin].mean()) if in_bin.any() else float("nan"))
    results["analytic"] = {
        "metrics_all": all_errors, "metrics_valid": valid_errors, "valid_share": float(valid.mean()),
        "valid_share_yaw": shares, "rejected_by": {k: float((~v).mean()) for k, v in analytic.checks.items()},
    }  # fmt: skip
    progress("timing (Table IV)")
    results["timing"] = time_methods(test, trained, settings)
    return results


def _unique(entries: tuple[Entry, ...]) -> list[Entry]:
    seen: dict[str, Entry] = {}
    for e in entries:
        seen.setdefault(e.key, e)
    return list(seen.values())


# ----------------------------------------------------------------------------------------------
def _median_ms(fn: Callable[[], object], repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def _per_size(fn: Callable[[np.ndarray], object], queries: dict[int, np.ndarray], repeats: int) -> list[float]:
    return [_median_ms(lambda q=queries[n]: fn(q), repeats) for n in SIZES]  # type: ignore[misc]


def _torch_runner(model: TrajectoryModel) -> Callable[[np.ndarray], object]:
    import torch

    return lambda q: model(torch.from_numpy(q))


def _ort_runner(session: Any) -> Callable[[np.ndarray], object]:
    return lambda q: session.run(None, {INPUT_NAME: q})


def time_methods(test: Dataset, models: dict[str, TrajectoryModel], settings: EvalSettings) -> dict[str, Any]:
    """Median wall time [ms] to produce each tree size, every method on the same queries."""
    import onnxruntime as ort
    import torch

    from mp_rbfn.training.dataset.batch import solve_batch
    from mp_rbfn.training.learning.export import export_onnx
    from mp_rbfn.training.paper.analytic import analytic_primitives

    rng = np.random.default_rng(0)
    pool = test.queries
    queries = {n: pool[rng.choice(len(pool), n, replace=n > len(pool))].astype(np.float32) for n in SIZES}
    out: dict[str, Any] = {"sizes": list(SIZES), "ms": {}}
    repeats = settings.timing_repeats
    cores = os.cpu_count() or 1

    # The OCP solver, parallel on all cores (process start-up excluded: the pool is warm in a planner too).
    ocp_ms = []
    sample = settings.ocp_solves
    for n in SIZES:
        m = n if sample is None else min(n, sample)
        start = time.perf_counter()
        solve_batch(queries[n][:m].astype(np.float64), workers=min(cores, m))
        elapsed = time.perf_counter() - start
        ocp_ms.append(1e3 * elapsed * n / m)
    out["ms"]["ocp"] = ocp_ms
    out["ocp_extrapolated"] = sample is not None
    out["ms"]["analytic"] = _per_size(lambda q: analytic_primitives(q.astype(np.float64), np.full(len(q), 10.0),
                                                                   vehicle=test.vehicle),
                                      queries, repeats)  # fmt: skip
    torch.set_num_threads(cores)
    for key, label in (("mlp-tanh", "mlp"), ("mp-rbfn-none", "mp-rbfn-none"), ("mp-rbfn-gaussian", "mp-rbfn")):
        model = models[key].eval()
        with torch.inference_mode():
            out["ms"][f"{label}-torch"] = _per_size(_torch_runner(model), queries, repeats)
        session = ort.InferenceSession(export_onnx(model), providers=["CPUExecutionProvider"])
        out["ms"][f"{label}-onnxruntime"] = _per_size(_ort_runner(session), queries, repeats)
    return out


# ----------------------------------------------------------------------------------------------
def _f(x: float | None, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return f"{x:.{digits}f}"


def report(results: dict[str, Any], command: str, fig_paths: dict[str, str]) -> str:
    """docs/results.md: Tables I-IV with the paper's figures beside ours, and Fig. 1."""
    m = results["models"]
    a = results["analytic"]
    cpu = _cpu_name()
    lines = [
        "# Reproducing the paper's results",
        "",
        f"Produced by `{command}` on {datetime.now(UTC).date()} on {cpu} ({os.cpu_count()} cores), "
        f"Python {platform.python_version()}; no GPU. Held-out test split: {results['test_size']} of "
        f"{results['data_size']} OCP solutions (seeded 70/30 split, mirror pairs kept together). Errors are "
        "means over all test MPs and all 31 samples (position: Euclidean distance).",
        "",
        "## Table I: test loss by RBF kernel (MP-RBFN)",
        "",
        "| kernel | ours: weighted MSE | ours: position [m] | paper: MSE |",
        "| --- | --- | --- | --- |",
    ]
    for e in KERNELS:
        r = m[e.key]["metrics"]
        lines.append(f"| {e.config.kernel} | {_f(r['mse_weighted'], 4)} | {_f(r['position_m'], 3)} | "
                     f"{_f(PAPER_MSE[e.config.kernel])} |")  # fmt: skip
    lines += [
        "",
        "Our loss weights (position 1, velocity 1, heading 100, steering 100) are not the paper's (unpublished), "
        "so compare the ranking and the position column, not the MSE values.",
        "",
        "## Table II: mean error against the OCP",
        "",
        "| model | position [m] | velocity [m/s] | heading [rad] | paper: position / velocity / heading |",
        "| --- | --- | --- | --- | --- |",
    ]
    va = a["metrics_valid"] or a["metrics_all"]
    p = PAPER_TABLE2["analytic"]
    lines.append(f"| analytic MP (valid ones, {a['valid_share']:.0%} of the test split) | {_f(va['position_m'])} | "
                 f"{_f(va['velocity_m_s'])} | {_f(va['heading_rad'], 3)} | {p[0]} / {p[1]} / {p[2]} |")  # fmt: skip
    aa = a["metrics_all"]
    lines.append(f"| analytic MP (all) | {_f(aa['position_m'])} | {_f(aa['velocity_m_s'])} | "
                 f"{_f(aa['heading_rad'], 3)} | |")  # fmt: skip
    for e in MODELS:
        r = m[e.key]["metrics"]
        paper = PAPER_TABLE2.get(e.key)
        ptxt = " / ".join(str(v) for v in paper) if paper else ("did not converge" if e.key == "rbfn" else "(ours)")
        lines.append(f"| {m[e.key]['label']} | {_f(r['position_m'], 3)} | {_f(r['velocity_m_s'], 3)} | "
                     f"{_f(r['heading_rad'], 4)} | {ptxt} |")  # fmt: skip
    lines += [
        "",
        "## Table III: mean position error [m] by final yaw |thetaf|",
        "",
        "| model | 0 rad | 0.8 rad | 1.6 rad | paper: 0 / 0.8 / 1.6 |",
        "| --- | --- | --- | --- | --- |",
    ]
    ya = [va.get(f"position_m_yaw_{y:.1f}") for y in YAW_BINS_RAD]
    shares = " / ".join(f"{s:.0%}" for s in a["valid_share_yaw"])
    paper_shares = " / ".join(f"{s:.0%}" for s in PAPER_VALID_SHARE)
    lines.append(f"| analytic MP (valid share {shares}) | " + " | ".join(_f(v) for v in ya) +
                 f" | 1.40 / 4.06 / 6.02 (valid {paper_shares}) |")  # fmt: skip
    for e in MODELS:
        r = m[e.key]["metrics"]
        paper = PAPER_TABLE3.get(e.key)
        ptxt = " / ".join(str(v) for v in paper) if paper else ""
        vals = " | ".join(_f(r[f"position_m_yaw_{y:.1f}"], 3) for y in YAW_BINS_RAD)
        lines.append(f"| {m[e.key]['label']} | {vals} | {ptxt} |")
    rejected = ", ".join(f"{k} {v:.0%}" for k, v in sorted(a["rejected_by"].items(), key=lambda kv: -kv[1]))
    lines += [
        "",
        f"Analytic MPs rejected by check (share of the test split): {rejected}. The analytic MP is the issue's "
        "variant (zero terminal lateral speed and acceleration, terminal speed from the OCP, zero initial "
        "acceleration) checked against the OCP's own limits, including the 0.4 rad/s steering rate and the "
        "10 m/s^3 jerk: these two reject most of it, hence a lower valid share than the paper's 47 %; it cannot "
        "end at a final yaw other than 0, hence its error grows with |thetaf| as in the paper.",
        "",
    ]
    t = results["timing"]
    extrap = " (extrapolated from a sample of solves)" if t.get("ocp_extrapolated") else ""
    lines += [
        "## Table IV: time to produce a tree of trajectories [ms], CPU",
        "",
        "| method | " + " | ".join(str(n) for n in t["sizes"]) + " |",
        "| --- | " + " | ".join("---" for _ in t["sizes"]) + " |",
    ]
    names = {"ocp": f"OCP solver, fatrop, {os.cpu_count()} processes{extrap}", "analytic": "analytic MP (numpy)"}
    for key, values in t["ms"].items():
        label = names.get(key, key.replace("-torch", ", PyTorch eager").replace("-onnxruntime", ", onnxruntime"))
        lines.append(f"| {label} | " + " | ".join(_f(v, 3 if v < 1 else 1) for v in values) + " |")
    lines += [
        "",
        "The paper's CPU figures (16-core Ryzen 9 7950X, PyTorch): MP-RBFN 0.10 / 5.1 / 31.4 ms; see its Table IV.",
        "",
    ]
    if "fan" in fig_paths:
        lines += ["## Fig. 1: analytic and MP-RBFN primitives from one start state", "",
                  f"![fan]({fig_paths['fan']})", ""]  # fmt: skip
    return "\n".join(lines) + "\n"


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def plot_fan(data: Dataset, model: TrajectoryModel, out_png: Path, v0: float | None = None) -> None:
    """Fig. 1-like: OCP solutions (grey), MP-RBFN (blue) and the analytic MPs (red; dotted: invalid) from one
    start state (the dataset's (v0, delta0 = 0) task with the most MPs, final yaws 0, +-0.8 rad)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mp_rbfn.training.paper.analytic import analytic_primitives

    q = data.queries
    straight = q[:, 1] == 0
    if v0 is None:
        values, counts = np.unique(q[straight, 0], return_counts=True)
        v0 = float(values[np.argmax(counts)])
    pick = np.nonzero(straight & (q[:, 0] == v0) & np.isin(np.round(q[:, 4], 2), (0.0, 0.8, -0.8)))[0]
    pick = pick[:: max(1, len(pick) // 120)]
    sub = data.subset(pick)
    pred = predict(model, sub.queries)
    analytic = analytic_primitives(sub.queries, sub.trajectories[:, -1, 2], vehicle=data.vehicle)
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.5))
    for ax, title in zip(axes, ("analytic MP (quintic polynomials)", "MP-RBFN"), strict=True):
        for t in sub.trajectories:
            ax.plot(t[:, 0], t[:, 1], c="0.7", lw=2.2)
        ax.set_title(title)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x [m]")
        ax.grid(alpha=0.3)
    for t, ok in zip(analytic.trajectories, analytic.valid, strict=True):
        axes[0].plot(t[:, 0], t[:, 1], c="tab:red", lw=0.8, ls="-" if ok else ":")
    for t in pred:
        axes[1].plot(t[:, 0], t[:, 1], c="tab:blue", lw=0.8)
    axes[0].set_ylabel("y [m]")
    lo, hi = sub.trajectories[..., :2].min(axis=(0, 1)) - 2.0, sub.trajectories[..., :2].max(axis=(0, 1)) + 2.0
    for ax in axes:  # the same window on both sides (shared axes cannot keep an equal aspect)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    fig.suptitle(f"v0 = {v0:g} m/s, delta0 = 0, thetaf in {{0, +-0.8}} rad: grey = OCP, dotted = fails a check")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
