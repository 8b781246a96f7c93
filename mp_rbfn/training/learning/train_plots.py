"""Figures of a training run: the training curve and predicted against OCP trajectories."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import STATE_ORDER, TIME_GRID


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_training_curve(history: list[dict[str, float]], out_png: Path, title: str = "") -> None:
    """Weighted loss (train, validation) and validation mean position error per epoch."""
    plt = _pyplot()
    epochs = [h["epoch"] for h in history]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    ax1.semilogy(epochs, [h["train_loss"] for h in history], label="train (epoch mean)")
    ax1.semilogy(epochs, [h["val_loss"] for h in history], label="validation")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("weighted MSE")
    ax1.legend()
    ax2.plot(epochs, [h["val_position_m"] for h in history], c="tab:green")
    ax2.set_xlabel("epoch")
    ax2.set_ylabel("validation mean position error [m]")
    ax2.set_yscale("log")
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def plot_predictions(
    queries: np.ndarray, truth: np.ndarray, pred: np.ndarray, out_png: Path, title: str = "", label: str = "model"
) -> None:
    """Left: paths (x, y) of the OCP (solid) and the model (dashed); right: v, delta and theta over time."""
    plt = _pyplot()
    fig = plt.figure(figsize=(13, 6))
    ax_xy = fig.add_subplot(1, 2, 1)
    state_axes = [fig.add_subplot(3, 2, 2 * i + 2) for i in range(3)]
    colours = plt.cm.tab10(np.arange(len(queries)) % 10)
    for q, t, p, c in zip(queries, truth, pred, colours, strict=True):
        tag = f"v0={q[0]:.0f} d0={q[1]:+.1f} ({q[2]:.0f},{q[3]:+.0f}) th={q[4]:+.2f}"
        ax_xy.plot(t[:, 0], t[:, 1], c=c, lw=1.8, label=tag)
        ax_xy.plot(p[:, 0], p[:, 1], c=c, lw=1.2, ls="--")
        for ax, col in zip(state_axes, (2, 3, 4), strict=True):
            ax.plot(TIME_GRID, t[:, col], c=c, lw=1.5)
            ax.plot(TIME_GRID, p[:, col], c=c, lw=1.0, ls="--")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_title(f"OCP (solid) vs {label} (dashed)")
    ax_xy.legend(fontsize=7, loc="best")
    units = {"v": "m/s", "delta": "rad", "theta": "rad"}
    for ax, col in zip(state_axes, (2, 3, 4), strict=True):
        name = STATE_ORDER[col]
        ax.set_ylabel(f"{name} [{units[name]}]")
        ax.grid(alpha=0.3)
    state_axes[-1].set_xlabel("t [s]")
    for ax in [ax_xy]:
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
