"""Figures of the data: what the flood fill solved, skipped and found, and the OCP trajectories."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mp_rbfn.kernel.contract import SamplingGrid
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.dataset.domain import task_grid
from mp_rbfn.training.dataset.floodfill import flood_fill
from mp_rbfn.training.ocp import JerkOptimalOcp


def plot_flood_layer(out_png: Path, v0: float, delta0: float, thetaf: float, max_lines: int = 60) -> dict[str, int]:
    """One thetaf layer of one (v0, delta0) task: the domain's grid points, the ones the flood fill
    attempted (feasible / infeasible) and a fan of the feasible OCP trajectories. Returns the counts."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grid = SamplingGrid()
    tg = task_grid(v0, delta0, grid, PAPER)  # the paper's flood fill figure
    k = int(np.argmin(np.abs(tg.thetaf - thetaf)))
    others = np.arange(tg.thetaf.size) != k
    tg.candidate[:, :, others] = False
    tg.admissible[:, :, others] = False
    result, attempted = flood_fill(JerkOptimalOcp(), tg)
    ii, jj = np.nonzero(tg.candidate[:, :, k] & ~attempted[:, :, k])
    fig, ax = plt.subplots(figsize=(8, 6.5))
    ax.scatter(tg.ix[ii] * grid.xf_step, tg.iy[jj] * grid.yf_step, s=2, c="0.85", label="in domain, never solved")
    bad = np.array(result.infeasible_queries).reshape(-1, 5)
    ok = np.array(result.feasible_queries).reshape(-1, 5)
    ax.scatter(bad[:, 2], bad[:, 3], s=6, c="tab:red", label=f"attempted, infeasible ({len(bad)})")
    ax.scatter(ok[:, 2], ok[:, 3], s=6, c="tab:green", label=f"feasible ({len(ok)})")
    trajs = np.array(result.trajectories).reshape(-1, 31, 5)
    for traj in trajs[:: max(1, len(trajs) // max_lines)]:
        ax.plot(traj[:, 0], traj[:, 1], lw=0.6, c="tab:blue", alpha=0.6)
    ax.set_aspect("equal")
    ax.set_xlabel("x_f [m] (vehicle frame)")
    ax.set_ylabel("y_f [m]")
    ax.set_title(f"flood fill of v0={v0:g} m/s, delta0={delta0:g} rad, theta_f={tg.thetaf[k]:.2f} rad")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return {"domain": int(tg.candidate[:, :, k].sum()), "attempted": int(attempted.sum()), "feasible": len(ok)}
