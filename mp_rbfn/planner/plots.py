"""Figures of a demo run: a still like the paper's Fig. 5 (PNG) and an animation (GIF, PillowWriter).

matplotlib is imported only here, inside the functions (the ``train`` extra has it; the planner's
other modules need only numpy and the service's clients).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.planner.demo import DemoResult
from mp_rbfn.planner.geometry import Footprint

EGO_COLOUR = "#d62728"
OBSTACLE_COLOUR = "#1f77b4"
FAN_COLOUR = "#9ecae1"
REJECTED_COLOUR = "#d9d9d9"
MARKER_EVERY_S = 0.5


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_road(ax: Any, result: DemoResult) -> None:
    sc = result.scenario
    ref = sc.reference
    lo, hi = sc.road
    left, right = ref.offset(hi), ref.offset(lo)
    ax.fill(np.r_[left[:, 0], right[::-1, 0]], np.r_[left[:, 1], right[::-1, 1]], color="#f0f0f0", zorder=0)
    for edge in (left, right):
        ax.plot(edge[:, 0], edge[:, 1], color="0.3", lw=1.2, zorder=1)
    centres = sorted(sc.lane_centres)
    for a, b in itertools.pairwise(centres):  # lane markings between lanes
        mark = ref.offset(0.5 * (a + b))
        ax.plot(mark[:, 0], mark[:, 1], color="0.5", lw=1.0, ls=(0, (6, 6)), zorder=1)
    ax.plot(ref.vertices[:, 0], ref.vertices[:, 1], color="0.6", lw=0.8, ls=":", zorder=1, label="reference path")


def _rectangle(ax: Any, footprint: Footprint, pose: np.ndarray, colour: str, alpha: float, **kw: Any) -> Any:
    corners = footprint.corners(np.asarray(pose[0]), np.asarray(pose[1]), np.asarray(pose[2]))
    (patch,) = ax.fill(corners[:, 0], corners[:, 1], color=colour, alpha=alpha, lw=0.8, ec=colour, **kw)
    return patch


def _view(result: DemoResult) -> tuple[float, float, float, float]:
    sc = result.scenario
    if sc.view is not None:
        return sc.view
    xs = np.r_[result.ego[:, 0], result.obstacles[..., 0].ravel()]
    lo, hi = sc.road
    return float(xs.min()) - 5.0, float(result.ego[:, 0].max()) + 10.0, lo - 1.5, hi + 1.5


def plot_still(result: DemoResult, path: Path, fan_times_s: tuple[float, ...] = (0.0, 2.0, 4.0, 6.0)) -> Path:
    """Road, candidate fans at a few times, the ego's executed path and the obstacles' paths with markers
    every 0.5 s and footprints every second; below, speed and lateral acceleration over time."""
    from mp_rbfn.kernel.contract import lateral_acceleration

    plt = _pyplot()
    sc = result.scenario
    wide = sc.view is None  # a long straight road: a wide, flat top view (y stretched)
    fig = plt.figure(figsize=(11, 5.4) if wide else (10, 6.2), dpi=110)
    grid = fig.add_gridspec(2, 2, height_ratios=[2.2, 1]) if wide else fig.add_gridspec(2, 2, width_ratios=[1.5, 1])
    ax = fig.add_subplot(grid[0, :]) if wide else fig.add_subplot(grid[:, 0])
    _draw_road(ax, result)

    dt = float(result.times[1] - result.times[0])
    for i, t in enumerate(fan_times_s):
        k = round(t / dt)
        if k >= len(result.fans):
            continue
        fan, ok = result.fans[k], result.fan_feasible[k]
        for j in range(len(fan)):
            ax.plot(fan[j, :, 0], fan[j, :, 1], color=FAN_COLOUR if ok[j] else REJECTED_COLOUR,
                    lw=0.6, alpha=0.9 if ok[j] else 0.5, zorder=2 if ok[j] else 1.5,
                    label=("candidates (feasible / rejected)" if i == j == 0 else None))  # fmt: skip

    every = max(1, round(MARKER_EVERY_S / dt))
    second = max(1, round(1.0 / dt))
    e = result.ego
    ax.plot(e[:, 0], e[:, 1], color=EGO_COLOUR, lw=1.6, zorder=4, label="ego (executed)")
    ax.scatter(e[::every, 0], e[::every, 1], s=14, color=EGO_COLOUR, zorder=5)
    for k in range(0, len(e), second):
        _rectangle(ax, sc.ego_footprint, e[k, [0, 1, 4]], EGO_COLOUR, 0.18, zorder=3)
    for i, ob in enumerate(sc.obstacles):
        o = result.obstacles[:, i]
        ax.plot(o[:, 0], o[:, 1], color=OBSTACLE_COLOUR, lw=1.6, zorder=4, label="obstacle (constant velocity)")
        ax.scatter(o[::every, 0], o[::every, 1], s=14, color=OBSTACLE_COLOUR, marker="s", zorder=5)
        for k in range(0, len(o), second):
            _rectangle(ax, ob.footprint, o[k], OBSTACLE_COLOUR, 0.18, zorder=3)
    x0, x1, y0, y1 = _view(result)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    if not wide:
        ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    s = result.summary
    dist = "" if s["min_distance_m"] is None else f", min distance {s['min_distance_m']:.2f} m"
    ax.set_title(
        f"{sc.name}: MP-RBFN sampling planner via the service ({result.transport}), markers every {MARKER_EVERY_S} s"
        f"{dist}",
        fontsize=10,
    )
    ax.legend(loc="upper left", fontsize=7, ncol=4 if wide else 1, framealpha=0.9)

    a_lat = lateral_acceleration(e[:, 2], e[:, 3], result.scenario.vehicle)
    ax_v = fig.add_subplot(grid[1, 0] if wide else grid[1, 1])
    ax_v.plot(result.times, e[:, 2], color=EGO_COLOUR, label="ego")
    for ob in sc.obstacles:
        ax_v.plot(result.times, np.full(len(result.times), ob.v), color=OBSTACLE_COLOUR, label="obstacle")
    ax_v.axhline(sc.desired_speed_m_s, color="0.5", ls="--", lw=0.8, label="desired")
    ax_v.set_xlabel("t [s]")
    ax_v.set_ylabel("v [m/s]")
    ax_v.legend(fontsize=7)
    ax_a = fig.add_subplot(grid[1, 1]) if wide else fig.add_subplot(grid[0, 1])
    ax_a.plot(result.times, a_lat, color=EGO_COLOUR)
    ax_a.axhline(4.9, color="0.5", ls="--", lw=0.8)
    ax_a.axhline(-4.9, color="0.5", ls="--", lw=0.8)
    ax_a.set_xlabel("t [s]")
    ax_a.set_ylabel("lateral acc. [m/s$^2$]")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_animation(result: DemoResult, path: Path, frames: int = 40, dpi: int = 70) -> Path:
    """An animated GIF: every few steps the candidate fan (a sample), the executed plan and both vehicles."""
    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    sc = result.scenario
    wide = sc.view is None
    steps = len(result.chosen)
    stride = max(1, int(np.ceil(steps / frames)))
    ks = list(range(0, steps, stride))
    fig, ax = plt.subplots(figsize=(8, 2.8) if wide else (5, 5), dpi=dpi)
    _draw_road(ax, result)
    x0, x1, y0, y1 = _view(result)
    ax.set_ylim(y0, y1)
    if not wide:
        ax.set_xlim(x0, x1)
        ax.set_aspect("equal")
    fan_lines = [ax.plot([], [], lw=0.6, zorder=2)[0] for _ in range(result.fans.shape[1])]
    (plan_line,) = ax.plot([], [], color=EGO_COLOUR, lw=1.8, zorder=5)
    (past_line,) = ax.plot([], [], color=EGO_COLOUR, lw=1.0, alpha=0.5, zorder=4)
    patches: list[Any] = []
    title = ax.set_title(" ", fontsize=9)  # reserves the title's room in tight_layout
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")

    def draw(k: int) -> list[Any]:
        for p in patches:
            p.remove()
        patches.clear()
        fan, ok = result.fans[k], result.fan_feasible[k]
        for line, f, good in zip(fan_lines, fan, ok, strict=True):
            line.set_data(f[:, 0], f[:, 1])
            line.set_color(FAN_COLOUR if good else REJECTED_COLOUR)
        plan = result.chosen[k]
        plan_line.set_data(plan[:, 0], plan[:, 1])
        past_line.set_data(result.ego[: k + 1, 0], result.ego[: k + 1, 1])
        patches.append(_rectangle(ax, sc.ego_footprint, result.ego[k, [0, 1, 4]], EGO_COLOUR, 0.6, zorder=6))
        for i, ob in enumerate(sc.obstacles):
            patches.append(_rectangle(ax, ob.footprint, result.obstacles[k, i], OBSTACLE_COLOUR, 0.6, zorder=6))
        if wide:
            ex = float(result.ego[k, 0])
            ax.set_xlim(ex - 25.0, ex + 75.0)
        e = result.ego[k]
        title.set_text(f"{sc.name}  t = {result.times[k]:4.1f} s  v = {e[2]:4.1f} m/s  "
                       f"{int(result.n_feasible[k])}/{int(result.n_candidates[k])} feasible")  # fmt: skip
        return [*fan_lines, plan_line, past_line, *patches, title]

    fig.tight_layout()
    anim = FuncAnimation(fig, draw, frames=ks, blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    dt = float(result.times[1] - result.times[0])
    anim.save(str(path), writer=PillowWriter(fps=max(1, round(1.0 / (dt * stride)))))
    plt.close(fig)
    return path
