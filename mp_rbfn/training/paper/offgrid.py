"""Accuracy off the paper's grid: published models against the off-grid test set (``dataset/offgrid.py``).

Every model runs through onnxruntime exactly as the server runs it. Errors are per motion primitive (the
mean over its 31 samples) and reported by v0 band, for straight and steered starts, with mean / p95 / p99
/ max, beside the share of queries the model's manifest calls in-domain.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import ACCELERATIONS_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER, query_fields
from mp_rbfn.kernel.vehicle import of_manifest
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.core.sessions import make_session, run_outputs_in_slices
from mp_rbfn.service.registry import Registry
from mp_rbfn.training.dataset.offgrid import offgrid_variant
from mp_rbfn.training.learning.config import TrainingError
from mp_rbfn.training.learning.metrics import acceleration_errors

V0_BANDS_M_S: tuple[tuple[float, float], ...] = ((0, 5), (5, 11), (11, 16), (16, 21), (21, 28.0001))
STRAIGHT_START_RAD = 0.01  # |delta0| at most this counts as a straight start
# Goals of the off-grid issue: mean, every band, p99 [m]; velocity [m/s]; heading [rad].
GOALS = {"position_m": 0.10, "band_position_m": 0.15, "p99_position_m": 0.5, "velocity_m_s": 0.12, "heading_rad": 0.01}
# The a0 variant's (issue 25): position 0.12 / 0.18 / 0.6 m; velocity and heading scaled alike (x 1.2), as the issue
# sets none for them.
GOALS_A0 = {"position_m": 0.12, "band_position_m": 0.18, "p99_position_m": 0.6, "velocity_m_s": 0.144,
            "heading_rad": 0.012}  # fmt: skip


def goals_of(variant: str) -> dict[str, float]:
    """The off-grid goals of an OCP variant's models."""
    return GOALS_A0 if variant == "a0" else GOALS


@dataclass(frozen=True)
class MpErrors:
    """Per-MP errors [N]: mean Euclidean position [m], mean |v| [m/s], mean |theta| [rad]."""

    position: np.ndarray
    velocity: np.ndarray
    heading: np.ndarray


def mp_errors(pred: np.ndarray, truth: np.ndarray) -> MpErrors:
    """Errors of trajectories [N, 31, 5] (SPEC order) against the OCP's, per MP."""
    diff = np.asarray(pred, dtype=np.float64) - np.asarray(truth, dtype=np.float64)
    return MpErrors(
        position=np.hypot(diff[..., 0], diff[..., 1]).mean(axis=1),
        velocity=np.abs(diff[..., 2]).mean(axis=1),
        heading=np.abs(diff[..., 4]).mean(axis=1),
    )


def _summary(errors: MpErrors, mask: np.ndarray) -> dict[str, float]:
    if not mask.any():
        return {"n": 0}
    pos = errors.position[mask]
    return {
        "n": int(mask.sum()),
        "position_m": float(pos.mean()),
        "p95_position_m": float(np.percentile(pos, 95)),
        "p99_position_m": float(np.percentile(pos, 99)),
        "max_position_m": float(pos.max()),
        "velocity_m_s": float(errors.velocity[mask].mean()),
        "heading_rad": float(errors.heading[mask].mean()),
    }


def score(
    queries: np.ndarray, truth: np.ndarray, pred: np.ndarray, in_domain: np.ndarray, variant: str = "free-a0"
) -> dict[str, Any]:
    """The report of one model: overall, per v0 band, straight vs steered start, in-domain share; judged against
    the goals of its OCP ``variant``."""
    errors = mp_errors(pred, truth)
    v0, delta0 = queries[:, 0], queries[:, 1]
    everything = np.ones(len(queries), dtype=bool)
    out: dict[str, Any] = {"all": _summary(errors, everything), "bands": {}, "in_domain_share": float(in_domain.mean())}
    for lo, hi in V0_BANDS_M_S:
        out["bands"][f"{lo:g}-{min(hi, 28):g}"] = _summary(errors, (v0 >= lo) & (v0 < hi))
    straight = np.abs(delta0) <= STRAIGHT_START_RAD
    out["straight_start"] = _summary(errors, straight)
    out["steered_start"] = _summary(errors, ~straight)
    out["in_domain"] = _summary(errors, in_domain)
    out["goals"] = goals_of(variant)
    out["goals_met"] = goals_met(out, out["goals"])
    out["per_mp_position_m"] = errors.position  # for the plot; dropped from the JSON
    return out


def goals_met(report: dict[str, Any], goals: dict[str, float] = GOALS) -> dict[str, bool]:
    overall = report["all"]
    bands = [b["position_m"] for b in report["bands"].values() if b.get("n")]
    return {
        "position_m": overall["position_m"] <= goals["position_m"],
        "band_position_m": max(bands) <= goals["band_position_m"],
        "p99_position_m": overall["p99_position_m"] <= goals["p99_position_m"],
        "velocity_m_s": overall["velocity_m_s"] <= goals["velocity_m_s"],
        "heading_rad": overall["heading_rad"] <= goals["heading_rad"],
    }


def evaluate_version(models_dir: Path, name: str, version: int, testset: dict[str, np.ndarray]) -> dict[str, Any]:
    """Run one published version on the test set's feasible queries and score it."""
    published = Registry(models_dir).load(name, version)
    vehicle = of_manifest(published.manifest)
    variant = str(published.manifest.get("ocp_variant", "free-a0"))
    if offgrid_variant(testset) != variant:
        raise TrainingError(
            f"{name}/{version} answers the OCP variant {variant!r}, the test set was solved with "
            f"{offgrid_variant(testset)!r}: make one with mp-rbfn testset --variant {variant}"
        )
    drawn_for = str(testset.get("vehicle", "paper"))  # test sets made before profiles are the paper's
    if drawn_for != vehicle.name:
        raise TrainingError(
            f"{name}/{version} was trained for vehicle {vehicle.name!r}, the test set was drawn and solved for "
            f"{drawn_for!r}: make one with mp-rbfn testset --vehicle {vehicle.name}"
        )
    # as the server runs it: one intra-op thread, parallel slices; both outputs of one run where both are scored
    session = make_session(published.onnx_bytes, 1)
    queries = np.ascontiguousarray(testset["queries"], dtype=np.float32)
    names = [OUTPUT_NAME]
    if ACCELERATIONS_NAME in {o.name for o in session.get_outputs()} and "accelerations" in testset:
        names.append(ACCELERATIONS_NAME)
    shapes = [(N_NODES, len(STATE_ORDER)), (N_NODES,)][: len(names)]
    pred, *accel = run_outputs_in_slices(session, names, queries, shapes, os.cpu_count() or 1)
    fields = tuple(published.manifest.get("query_fields", query_fields(variant)))
    domain = InputDomain.from_manifest(published.manifest.get("input_domain", {}), vehicle, fields)
    report = score(queries, testset["trajectories"], pred, domain.contains(queries), variant)
    report["model"] = f"{name}/{version}"
    if accel:
        report["accelerations"] = acceleration_errors(accel[0], testset["accelerations"])
    return report


def to_json(reports: list[dict[str, Any]]) -> str:
    slim = [{k: v for k, v in r.items() if k != "per_mp_position_m"} for r in reports]
    return json.dumps(slim, indent=1)


def report_markdown(reports: list[dict[str, Any]], testset: dict[str, np.ndarray], command: str, date: str) -> str:
    """Tables: by v0 band, straight vs steered, percentiles; one column per model."""
    names = [r["model"] for r in reports]
    goals = goals_of(offgrid_variant(testset))  # the models' variant is the test set's (``evaluate_version``)
    n_feasible, n_infeasible = len(testset["queries"]), len(testset["infeasible_queries"])
    lines = [
        f"Off-grid test set: {n_feasible} feasible OCP solutions ({n_infeasible} solved infeasible, "
        f"{len(testset['screened_queries'])} screened out) of queries drawn at random over the continuous "
        "domain (`mp_rbfn/training/dataset/offgrid.py`). Command: `" + command + f"`, {date}.",
        "",
        "Mean position error [m] per motion primitive, by v0 band [m/s]:",
        "",
        "| model | " + " | ".join(reports[0]["bands"]) + " | all | goal |",
        "|---" * (len(reports[0]["bands"]) + 3) + "|",
    ]
    for r in reports:
        cells = [f"{b['position_m']:.3f}" if b.get("n") else "-" for b in r["bands"].values()]
        goal = f"<= {goals['position_m']:g} (bands <= {goals['band_position_m']:g})"
        lines.append(f"| {r['model']} | " + " | ".join(cells) + f" | {r['all']['position_m']:.3f} | {goal} |")
    lines += ["", "| metric | " + " | ".join(names) + " | goal |", "|---" * (len(names) + 2) + "|"]
    rows = [
        ("mean position [m]", "all", "position_m", f"{goals['position_m']:g}"),
        ("p95 position [m]", "all", "p95_position_m", ""),
        ("p99 position [m]", "all", "p99_position_m", f"{goals['p99_position_m']:g}"),
        ("max position [m]", "all", "max_position_m", ""),
        ("velocity [m/s]", "all", "velocity_m_s", f"{goals['velocity_m_s']:g}"),
        ("heading [rad]", "all", "heading_rad", f"{goals['heading_rad']:g}"),
        (f"position, straight start (abs delta0 <= {STRAIGHT_START_RAD} rad) [m]", "straight_start", "position_m", ""),
        ("position, steered start [m]", "steered_start", "position_m", ""),
        ("position, queries the model calls in-domain [m]", "in_domain", "position_m", ""),
    ]
    for label, part, key, goal in rows:
        cells = [f"{r[part][key]:.4f}" if r[part].get("n") else "-" for r in reports]
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {goal} |")
    for label, key in (("acceleration output, mean abs error [m/s^2]", "acceleration_m_s2"),
                       ("acceleration output, p99 abs error per sample [m/s^2]", "acceleration_p99_m_s2"),
                       ("acceleration output, max abs a(T) [m/s^2]", "acceleration_end_max_abs_m_s2")):  # fmt: skip
        if any("accelerations" in r for r in reports):
            cells = [f"{r['accelerations'][key]:.4f}" if "accelerations" in r else "-" for r in reports]
            lines.append(f"| {label} | " + " | ".join(cells) + " | |")
    lines.append("| in-domain share | " + " | ".join(f"{r['in_domain_share']:.3f}" for r in reports) + " | |")
    lines.append("| goals met | " + " | ".join(str(all(r["goals_met"].values())) for r in reports) + " | |")
    return "\n".join(lines) + "\n"


def plot_error_vs_speed(reports: list[dict[str, Any]], queries: np.ndarray, out_png: Path) -> None:
    """Mean position error per 1 m/s of v0, one line per model, with the goal."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.arange(0.0, 29.0, 1.0)
    index = np.clip(np.digitize(queries[:, 0], edges) - 1, 0, len(edges) - 2)
    centres = edges[:-1] + 0.5
    fig, ax = plt.subplots(figsize=(7, 3.6))
    for r in reports:
        err = r["per_mp_position_m"]
        mean = np.array([err[index == i].mean() if (index == i).any() else np.nan for i in range(len(centres))])
        p95 = np.array(
            [np.percentile(err[index == i], 95) if (index == i).any() else np.nan for i in range(len(centres))]
        )
        (line,) = ax.plot(centres, mean, marker="o", ms=3, label=f"{r['model']} mean")
        ax.plot(centres, p95, ls=":", color=line.get_color(), label=f"{r['model']} p95")
    goal = reports[0].get("goals", GOALS)["position_m"]
    ax.axhline(goal, color="k", lw=0.8, ls="--", label=f"goal: mean {goal:.2f} m")
    ax.set_xlabel("v0 [m/s]")
    ax.set_ylabel("position error per MP [m]")
    ax.set_title("Off-grid test set: error against initial speed")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=130)
    plt.close(fig)
