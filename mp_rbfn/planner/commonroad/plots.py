"""Figures of a CommonRoad drive: a still (PNG) and an animation (GIF), like the demo's (``planner/plots.py``).

Drawn from the data the worker sent (lanelet bounds, goal polygons) and the drive itself, with matplotlib
(imported only here, inside the functions).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.vehicle import PAPER_J_LONG_MAX_M_S3
from mp_rbfn.planner.commonroad.drive import DriveResult
from mp_rbfn.planner.commonroad.problem import FAR_AWAY_M, rectangle_of
from mp_rbfn.planner.geometry import Footprint
from mp_rbfn.planner.plots import EGO_COLOUR, FAN_COLOUR, MARKER_EVERY_S, OBSTACLE_COLOUR, REJECTED_COLOUR, _pyplot

GOAL_COLOUR = "#2ca02c"
ROAD_COLOUR = "#f0f0f0"


def _draw_lanelets(ax: Any, result: DriveResult) -> None:
    for left, right in result.problem.lanelets:
        poly = np.vstack([left, right[::-1]])
        ax.fill(poly[:, 0], poly[:, 1], color=ROAD_COLOUR, zorder=0)
        ax.plot(left[:, 0], left[:, 1], color="0.55", lw=0.6, zorder=1)
        ax.plot(right[:, 0], right[:, 1], color="0.55", lw=0.6, zorder=1)
    for i, poly in enumerate(result.problem.goal.polygons):
        label = "goal region" if i == 0 else None
        ax.fill(poly[:, 0], poly[:, 1], color=GOAL_COLOUR, alpha=0.15, zorder=1, label=label)
    ref = result.problem.scenario.reference.vertices
    ax.plot(ref[:, 0], ref[:, 1], color="0.6", lw=0.8, ls=":", zorder=1, label="reference path (route)")


def _rect(ax: Any, fp: Footprint, pose: np.ndarray, colour: str, alpha: float, **kw: Any) -> Any:
    c = fp.corners(np.asarray(pose[0]), np.asarray(pose[1]), np.asarray(pose[2]))
    (patch,) = ax.fill(c[:, 0], c[:, 1], color=colour, alpha=alpha, lw=0.8, ec=colour, **kw)
    return patch


def _obstacle_poses(result: DriveResult) -> list[np.ndarray]:
    return [ob.predict(result.times) for ob in result.problem.scenario.obstacles]


GOAL_VIEW_M = 30.0  # the still shows the goal region only this far around the driven path [m]
TIME_LABEL_EVERY_S = 2.0  # the still writes the time beside the ego's marker this often [s]


def _view(result: DriveResult, margin: float = 12.0) -> tuple[float, float, float, float]:
    """The driven path and the part of the goal region near it (a goal region can be ~190 m long: framed whole, the
    vehicles were a few pixels), or the goal's nearest point when none of it is near."""
    path = result.ks[:, :2]
    lo, hi = path.min(axis=0) - GOAL_VIEW_M, path.max(axis=0) + GOAL_VIEW_M
    pts = [path]
    for poly in result.problem.goal.polygons:
        near = poly[((poly >= lo) & (poly <= hi)).all(axis=1)]
        pts.append(near if len(near) else poly[[np.argmin(np.linalg.norm(poly - path[-1], axis=1))]])
    p = np.vstack(pts)
    (x0, y0), (x1, y1) = p.min(axis=0) - margin, p.max(axis=0) + margin
    return float(x0), float(x1), float(y0), float(y1)


def _follow(result: DriveResult, k: int, half_m: float) -> tuple[float, float, float, float]:
    """The animation's window at frame ``k``: ``half_m`` around a point a third of the way along the plan from the
    ego, so the ego, its plan and the vehicles near it fill the frame."""
    here = result.ks[k, :2]
    ahead = result.plans[k][-1, :2] if k < len(result.plans) else here
    cx, cy = here + (ahead - here) / 3.0
    return float(cx - half_m), float(cx + half_m), float(cy - half_m), float(cy + half_m)


def _follow_half_m(result: DriveResult) -> float:
    """One window size for the whole animation (a window that changed size would pulse): the longest plan's reach
    from the ego, two thirds of it ahead of the window's centre, within 20 .. 45 m."""
    if not len(result.plans):
        return 20.0
    reach = np.linalg.norm(result.plans[:, -1, :2] - result.ks[: len(result.plans), :2], axis=1)
    return float(np.clip(0.75 * reach.max() + 6.0, 20.0, 45.0))


def _markers(ax: Any, result: DriveResult, every: int) -> None:
    """The ego's start, a marker every MARKER_EVERY_S on every vehicle and the time beside the ego's every
    TIME_LABEL_EVERY_S (as the demo's still has them)."""
    e, dt = result.ks, float(result.times[1] - result.times[0]) if len(result.times) > 1 else 0.1
    ax.scatter(e[::every, 0], e[::every, 1], s=12, color=EGO_COLOUR, zorder=5)
    ax.scatter(e[0, 0], e[0, 1], s=90, marker="*", color=EGO_COLOUR, ec="k", lw=0.5, zorder=6, label="ego start")
    label_every = max(1, round(TIME_LABEL_EVERY_S / dt))
    for k in range(label_every, len(e), label_every):
        ax.annotate(f"{result.times[k]:.0f} s", (e[k, 0], e[k, 1]), xytext=(4, 4), textcoords="offset points",
                    fontsize=7, color=EGO_COLOUR, zorder=7)  # fmt: skip
    for pose in _obstacle_poses(result):
        present = pose[:, 0] < FAR_AWAY_M / 2
        marks = np.zeros(len(pose), dtype=bool)
        marks[::every] = True
        ax.scatter(pose[marks & present, 0], pose[marks & present, 1], s=12, color=OBSTACLE_COLOUR, marker="s",
                   zorder=5)  # fmt: skip


def _title(result: DriveResult) -> str:
    s = result.spec_summary()
    yes = {True: "yes", False: "no"}
    dist = "n/a" if s["min_distance_m"] is None else f"{s['min_distance_m']:.2f} m"
    return (
        f"{s['scenario']}: goal {yes[s['goal_reached']]}, collision-free {yes[s['collision_free']]}, "
        f"solution valid {yes[s['solution_valid']]}, min distance {dist}"
    )


def plot_still(result: DriveResult, path: Path, fan_every_s: float = 2.0) -> Path:
    """Lanelets, goal region, candidate fans every ``fan_every_s``, the ego's driven path (footprints every
    second) and the other vehicles' paths over the drive; beside it, speed over time."""
    plt = _pyplot()
    sc = result.problem.scenario
    x0, x1, y0, y1 = _view(result)
    wide = (x1 - x0) > 2.5 * (y1 - y0)
    fig = plt.figure(figsize=(12, 5.2) if wide else (11, 6.4), dpi=110)
    grid = fig.add_gridspec(2, 1, height_ratios=[2.3, 1]) if wide else fig.add_gridspec(1, 2, width_ratios=[1.6, 1])
    ax = fig.add_subplot(grid[0])
    _draw_lanelets(ax, result)
    dt = float(result.times[1] - result.times[0]) if len(result.times) > 1 else 0.1
    every = max(1, round(fan_every_s / dt))
    for n, k in enumerate(range(0, len(result.fans), every)):
        fan, ok = result.fans[k], result.fan_feasible[k]
        for j in range(len(fan)):
            ax.plot(fan[j, :, 0], fan[j, :, 1], color=FAN_COLOUR if ok[j] else REJECTED_COLOUR,
                    lw=0.5, alpha=0.9 if ok[j] else 0.5, zorder=2 if ok[j] else 1.5,
                    label="candidates (feasible / rejected)" if n == j == 0 else None)  # fmt: skip
    second = max(1, round(1.0 / dt))
    e = result.ks
    ax.plot(e[:, 0], e[:, 1], color=EGO_COLOUR, lw=1.6, zorder=4, label="ego (driven, rear axle)")
    _markers(ax, result, max(1, round(MARKER_EVERY_S / dt)))
    for k in range(0, len(e), second):
        _rect(ax, sc.ego_footprint, e[k, [0, 1, 4]], EGO_COLOUR, 0.18, zorder=3)
    for i, (ob, pose) in enumerate(zip(sc.obstacles, _obstacle_poses(result), strict=True)):
        present = pose[:, 0] < FAR_AWAY_M / 2
        ax.plot(pose[present, 0], pose[present, 1], color=OBSTACLE_COLOUR, lw=1.2, zorder=4,
                label="other vehicles (scenario trajectories)" if i == 0 else None)  # fmt: skip
        for k in range(0, len(pose), second):
            if present[k]:
                _rect(ax, rectangle_of(ob), pose[k], OBSTACLE_COLOUR, 0.15, zorder=3)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{_title(result)}; markers every {MARKER_EVERY_S} s", fontsize=9)
    ax.legend(loc="best", fontsize=7, framealpha=0.9)
    ax_v = fig.add_subplot(grid[1])
    ax_v.plot(result.times, e[:, 3], color=EGO_COLOUR, label="ego")
    for i, ob in enumerate(sc.obstacles):
        speed = ob.speed(result.times) if hasattr(ob, "speed") else np.full(len(result.times), ob.v)
        ax_v.plot(result.times, speed, color=OBSTACLE_COLOUR, lw=0.8, alpha=0.7, label="others" if i == 0 else None)
    lo, hi = result.problem.goal.t_range
    if hi < result.times[-1] + 5.0:
        ax_v.axvspan(lo, hi, color=GOAL_COLOUR, alpha=0.15, label="goal time window")
    ax_v.set_xlabel("t [s]")
    ax_v.set_ylabel("v [m/s]")
    ax_v.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_animation(result: DriveResult, path: Path, frames: int = 40, dpi: int = 100) -> Path:
    """An animated GIF, 640 x 640 pixels: every few steps the candidate fan (a sample), the tracked plan and all
    vehicles, in a window that follows the ego (``_follow``: the whole goal region framed at once left the
    vehicles a few pixels in 360 x 360)."""
    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    sc = result.problem.scenario
    steps = len(result.plans)
    stride = max(1, int(np.ceil(steps / frames)))
    ks = list(range(0, max(steps, 1), stride))
    half = _follow_half_m(result)
    fig, ax = plt.subplots(figsize=(6.4, 6.4), dpi=dpi)
    _draw_lanelets(ax, result)
    ax.scatter(result.ks[0, 0], result.ks[0, 1], s=90, marker="*", color=EGO_COLOUR, ec="k", lw=0.5, zorder=6)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    fan_lines = [ax.plot([], [], lw=0.5, zorder=2)[0] for _ in range(result.fans.shape[1])]
    (plan_line,) = ax.plot([], [], color=EGO_COLOUR, lw=1.6, zorder=5)
    (past_line,) = ax.plot([], [], color=EGO_COLOUR, lw=1.0, alpha=0.5, zorder=4)
    poses = _obstacle_poses(result)
    patches: list[Any] = []
    title = ax.set_title(" ", fontsize=8)

    def draw(k: int) -> list[Any]:
        for p in patches:
            p.remove()
        patches.clear()
        if steps:
            fan, ok = result.fans[k], result.fan_feasible[k]
            for line, f, good in zip(fan_lines, fan, ok, strict=True):
                line.set_data(f[:, 0], f[:, 1])
                line.set_color(FAN_COLOUR if good else REJECTED_COLOUR)
            plan_line.set_data(result.plans[k][:, 0], result.plans[k][:, 1])
        past_line.set_data(result.ks[: k + 1, 0], result.ks[: k + 1, 1])
        patches.append(_rect(ax, sc.ego_footprint, result.ks[k, [0, 1, 4]], EGO_COLOUR, 0.6, zorder=6))
        for ob, pose in zip(sc.obstacles, poses, strict=True):
            if pose[k, 0] < FAR_AWAY_M / 2:
                patches.append(_rect(ax, rectangle_of(ob), pose[k], OBSTACLE_COLOUR, 0.6, zorder=6))
        x0, x1, y0, y1 = _follow(result, k, half)
        ax.set_xlim(x0, x1)
        ax.set_ylim(y0, y1)
        title.set_text(f"{result.problem.scenario_id}  t = {result.times[k]:4.1f} s  v = {result.ks[k, 3]:4.1f} m/s")
        return [*fan_lines, plan_line, past_line, *patches, title]

    fig.tight_layout()
    anim = FuncAnimation(fig, draw, frames=ks, blit=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    dt = float(result.times[1] - result.times[0]) if len(result.times) > 1 else 0.1
    anim.save(str(path), writer=PillowWriter(fps=max(1, round(1.0 / (dt * stride)))))
    plt.close(fig)
    return path


def margin_summary(rows: list[dict[str, Any]]) -> list[str]:
    """Per planner after the first of ``rows`` (``compare.json``'s objects): in how many scenarios with other
    vehicles its margin (``min_distance_m``) is at least the first planner's, and the mean and smallest difference.
    Only drives that reached the goal collision-free count (a drive that stops short keeps its distance); the line
    says how many others there were."""
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    solved = {(r["scenario"], r["planner"]): r.get("goal_reached", True) and r.get("collision_free", True)
              for r in rows}  # fmt: skip
    margin = {(r["scenario"], r["planner"]): r["min_distance_m"] for r in rows}
    lines = []
    for p in planners[1:]:
        pairs = [(s, m, margin[s, planners[0]]) for (s, q), m in margin.items()
                 if q == p and m is not None and margin.get((s, planners[0])) is not None]  # fmt: skip
        kept = [(m, base) for s, m, base in pairs if solved[s, p] and solved[s, planners[0]]]
        left_out = len(pairs) - len(kept)
        unsolved = f" ({left_out} left out: a drive short of its goal or colliding)" if left_out else ""
        if not kept:
            lines.append(f"{p} against {planners[0]}: no scenario where both drove among other vehicles{unsolved}")
            continue
        diff = np.array([m - base for m, base in kept])
        lines.append(f"{p} against {planners[0]}: margin at least as large in {int(np.sum(diff >= 0))} of "
                     f"{diff.size} scenarios with other vehicles; difference mean {diff.mean():+.3f} m, "
                     f"smallest {diff.min():+.3f} m{unsolved}")  # fmt: skip
    return lines


def plot_comparison(rows: list[dict[str, Any]], path: Path, j_long_max_m_s3: float = PAPER_J_LONG_MAX_M_S3) -> Path:
    """Bars per scenario and planner of ``rows`` (``compare.json``'s objects): the margin to the other vehicles [m],
    the driven max and RMS longitudinal jerk [m/s^3] (dashed: the OCP's bound ``j_long_max_m_s3``, the paper's
    vehicle's by default; compare drives the BMW 320i)."""
    plt = _pyplot()
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    planners = list(dict.fromkeys(r["planner"] for r in rows))
    by = {(r["scenario"], r["planner"]): r for r in rows}

    def figure(key: str) -> np.ndarray:  # [scenarios, planners]; NaN: not driven, or no other vehicle (no margin)
        values = [[by[s, p][key] if (s, p) in by and by[s, p][key] is not None else np.nan for p in planners]
                  for s in scenarios]  # fmt: skip
        return np.array(values, dtype=np.float64)

    fig, axes = plt.subplots(1, 3, figsize=(15, 0.45 * len(scenarios) + 1.8), sharey=True)
    y = np.arange(len(scenarios))
    h = 0.8 / len(planners)
    panels = (("min_distance_m", "margin [m]"), ("max_jerk_m_s3", "max |jerk| [m/s^3]"),
              ("rms_jerk_m_s3", "RMS jerk [m/s^3]"))  # fmt: skip
    for ax, (key, title) in zip(axes, panels, strict=True):
        values = figure(key)
        for i, p in enumerate(planners):
            ax.barh(y + (i - (len(planners) - 1) / 2) * h, values[:, i], height=h, label=p)
        ax.set_title(title)
        ax.grid(axis="x", alpha=0.3)
    axes[1].axvline(j_long_max_m_s3, color="k", lw=0.8, ls="--", label="OCP bound")
    axes[0].set_yticks(y, [s.replace("ZAM_", "").replace("_T-1", "") for s in scenarios])
    axes[0].invert_yaxis()
    axes[1].legend(loc="lower right", fontsize=8)
    fig.suptitle("mp-rbfn compare: each drive's margin to the other vehicles and its driven jerk")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
