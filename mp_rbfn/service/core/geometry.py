"""Vectorised geometry of queries and trajectories: the trained input domain, frames, and query grids."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import (
    QUERY_FIELDS,
    SamplingGrid,
    SteeringBounds,
    initial_gg_use,
    lateral_acceleration,
    r_max,
    r_min,
    steering_bounds,
    within_steering_bounds,
)
from mp_rbfn.kernel.errors import BatchTooLargeError, InvalidQueryError
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile

_GRID = SamplingGrid()
_EPS = 1e-6
_GRID_SLAB = 65_536  # grid points built and filtered at a time (~6 MB of float64 temporaries)
_MAX_STEPS = 1e15  # per range: far above any limit on queries, far below where floats stop counting


@dataclass(frozen=True)
class InputDomain:
    """The domain a model was trained on (manifest ``input_domain``, rule ``spec-annulus-v1``) for its vehicle
    profile (manifest ``vehicle``): the g-g ellipse at t = 0 and the annulus use that vehicle's numbers."""

    vehicle: VehicleProfile = PAPER
    v0_m_s: tuple[float, float] = (0.0, PAPER.v_max_m_s)
    delta0_rad: tuple[float, float] = (-PAPER.delta_max_rad, PAPER.delta_max_rad)
    thetaf_rad: tuple[float, float] = (_GRID.thetaf_min, _GRID.thetaf_max)
    a_max_lat_m_s2: float = PAPER.a_max_lat_m_s2
    # Rule data-support-v1 (manifests of models trained since): the training data's extent per query field
    # ([min, max], keys of QUERY_FIELDS) and its per-speed initial-steering range (kernel steering_support).
    extent: dict[str, tuple[float, float]] | None = None
    steering: dict[str, Any] | None = None
    # The model's query fields (QUERY_FIELDS, or QUERY_FIELDS_A0: a0 adds the g-g ellipse at t = 0 with a(0) = a0).
    fields: tuple[str, ...] = QUERY_FIELDS

    @staticmethod
    def from_manifest(
        domain: dict[str, Any], vehicle: VehicleProfile = PAPER, fields: tuple[str, ...] = QUERY_FIELDS
    ) -> InputDomain:
        """A manifest's ``input_domain``; ranges it does not record are the vehicle's own."""
        default = InputDomain.of_vehicle(vehicle)
        steering = domain.get("steering_support")
        extent = domain.get("data_extent") if steering is not None else None
        return InputDomain(
            vehicle=vehicle,
            v0_m_s=tuple(domain.get("v0_m_s", default.v0_m_s)),
            delta0_rad=tuple(domain.get("delta0_rad", default.delta0_rad)),
            thetaf_rad=tuple(domain.get("thetaf_rad", default.thetaf_rad)),
            a_max_lat_m_s2=float(domain.get("a_max_lat_m_s2", default.a_max_lat_m_s2)),
            extent={k: (float(v[0]), float(v[1])) for k, v in extent.items()} if extent else None,
            steering=steering,
            fields=fields,
        )

    @staticmethod
    def of_vehicle(vehicle: VehicleProfile) -> InputDomain:
        """The SPEC domain of ``vehicle`` (no data support)."""
        return InputDomain(
            vehicle=vehicle,
            v0_m_s=(0.0, vehicle.v_max_m_s),
            delta0_rad=(-vehicle.delta_max_rad, vehicle.delta_max_rad),
            a_max_lat_m_s2=vehicle.a_max_lat_m_s2,
        )

    def contains(self, queries: np.ndarray, data_support: bool = True) -> np.ndarray:
        """[N] bool for queries [N, F] of ``fields``: speed, steering and final-yaw ranges, the g-g ellipse at
        t = 0 (the lateral limit; in the a0 variant the whole ellipse with a(0) = a0, ``initial_gg_use`` <= 1),
        the reachable annulus r_min(v0) <= |(xf, yf)| <= r_max(v0) of paper eqs. 16-17 and, for models
        whose manifest records it and with ``data_support``, the support of the training data (extent of
        every field and the initial-steering range covered at that speed)."""
        q = np.asarray(queries, dtype=np.float64)
        column = {name: q[:, i] for i, name in enumerate(self.fields)}
        v0, d0, xf, yf = column["v0"], column["delta0"], column["xf"], column["yf"]
        radius = np.hypot(xf, yf)
        lateral = lateral_acceleration(v0, np.minimum(np.abs(d0), 1.5), self.vehicle)
        lo, hi = self._boxes[data_support]
        inside = (
            ((q >= lo) & (q <= hi)).all(axis=1)
            & (lateral <= self.a_max_lat_m_s2 * (1 + _EPS))
            & (radius >= r_min(v0, self.vehicle) - _EPS)
            & (radius <= r_max(v0, self.vehicle) + _EPS)
        )
        if "a0" in column:
            inside &= initial_gg_use(v0, np.clip(d0, -1.5, 1.5), column["a0"], self.vehicle) <= 1 + _EPS
        if self._steering_bounds is not None and data_support:
            inside &= within_steering_bounds(v0, d0, self._steering_bounds)
        return inside

    @functools.cached_property
    def _boxes(self) -> dict[bool, tuple[np.ndarray, np.ndarray]]:
        """Per query field [5], the lowest and highest value inside the speed, steering and final-yaw ranges and (with
        data support) the data's extent, each widened by _EPS: one comparison of the [N, 5] batch instead of one
        pass per range (a query is inside two ranges exactly when it is inside the tighter bound of each side)."""
        ranges = {"v0": self.v0_m_s, "delta0": self.delta0_rad, "thetaf": self.thetaf_rad}
        boxes = {}
        for data_support in (False, True):
            lo, hi = np.full(len(self.fields), -np.inf), np.full(len(self.fields), np.inf)
            for column, name in enumerate(self.fields):
                bounds = [ranges[name]] if name in ranges else []
                if data_support and self.extent is not None and name in self.extent:
                    bounds.append(self.extent[name])
                for low, high in bounds:
                    lo[column] = max(lo[column], low - _EPS)
                    hi[column] = min(hi[column], high + _EPS)
            boxes[data_support] = (lo, hi)
        return boxes

    @functools.cached_property
    def _steering_bounds(self) -> SteeringBounds | None:
        return None if self.steering is None else steering_bounds(self.steering)


# Bounds of an origin pose: beyond them float32 trajectories lose all precision or overflow to inf (1e39).
POSE_MAX_M = 1e9
POSE_MAX_RAD = 1e3
_F32_MAX = float(np.finfo(np.float32).max)


@dataclass(frozen=True)
class Pose:
    """A global pose of the vehicle frame's origin: x, y [m], theta [rad]; finite, |x|, |y| <= 1e9 m and
    |theta| <= 1e3 rad (InvalidQueryError otherwise), whichever transport built it."""

    x: float
    y: float
    theta: float

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.theta)
        if not all(np.isfinite(v) for v in values):
            raise InvalidQueryError(f"origin ({self.x}, {self.y}, {self.theta}) must be finite")
        if max(abs(self.x), abs(self.y)) > POSE_MAX_M or abs(self.theta) > POSE_MAX_RAD:
            raise InvalidQueryError(
                f"origin ({self.x}, {self.y}, {self.theta}) is out of range: |x|, |y| <= {POSE_MAX_M:g} m, "
                f"|theta| <= {POSE_MAX_RAD:g} rad"
            )


def to_global(trajectories: np.ndarray, origin: Pose) -> np.ndarray:
    """Trajectories [N, 31, 5] from the vehicle frame into the frame in which the vehicle is at ``origin``.

    Rotates (x, y) by theta and shifts them, adds theta to the heading; v and delta are frame-free.
    Works in place (the caller passes a writable array it owns) and returns it.
    """
    c, s = np.float32(np.cos(origin.theta)), np.float32(np.sin(origin.theta))
    x, y = trajectories[..., 0].copy(), trajectories[..., 1]
    trajectories[..., 0] = origin.x + c * x - s * y
    trajectories[..., 1] = origin.y + s * x + c * y
    trajectories[..., 4] += np.float32(origin.theta)
    return trajectories


@dataclass(frozen=True)
class Range:
    """min, min + step, ..., up to max (inclusive within 1e-9 of a step)."""

    min: float
    max: float
    step: float

    def count(self, name: str) -> int:
        if not (np.isfinite(self.min) and np.isfinite(self.max) and np.isfinite(self.step)):
            raise InvalidQueryError(f"{name}: min, max and step must be finite")
        if max(abs(self.min), abs(self.max)) > _F32_MAX:
            raise InvalidQueryError(f"{name}: {self.min}..{self.max} exceeds the float32 range of a query")
        if self.step <= 0 or self.max < self.min:
            raise InvalidQueryError(
                f"{name}: need step > 0 and max >= min, got {self.min}..{self.max} step {self.step}"
            )
        steps = (self.max - self.min) / self.step  # inf for a span over the float range: no int(inf) below
        if not np.isfinite(steps) or steps >= _MAX_STEPS:
            raise BatchTooLargeError(
                f"{name}: {self.min}..{self.max} step {self.step} has more than {_MAX_STEPS:.0e} points; narrow it"
            )
        return int(np.floor(steps + 1e-9)) + 1

    def values(self, name: str) -> np.ndarray:
        return self.min + self.step * np.arange(self.count(name))


@dataclass(frozen=True)
class GridSpec:
    """The planner's candidate set: one start state and ranges of end poses (defaults: the paper's grid).

    Unset ranges: xf from 0 to r_max(v0) in 3 m steps, yf over +-r_max(v0) in 1 m steps, thetaf over
    -1.6..1.6 rad in 0.16 rad steps. ``in_domain_only`` (default) keeps only the reachable points of the model's
    input domain; the full rectangle at high speed holds ~100 000 points, mostly unreachable. With ``a0`` (models of
    the a0 variant) every point is (v0, delta0, a0, xf, yf, thetaf).
    """

    @property
    def start(self) -> list[float]:
        """The start state's fields: (v0, delta0) or, with a0, (v0, delta0, a0)."""
        return [self.v0, self.delta0] if self.a0 is None else [self.v0, self.delta0, self.a0]

    v0: float
    delta0: float
    xf: Range | None = None
    yf: Range | None = None
    thetaf: Range | None = None
    in_domain_only: bool = True
    a0: float | None = None  # the a0 variant's initial acceleration [m/s^2]: a third query field; None for the paper's

    def queries(self, domain: InputDomain, max_queries: int) -> np.ndarray:
        reach = float(r_max(self.v0, domain.vehicle)) if np.isfinite(self.v0) else 0.0
        ranges = {
            "xf": self.xf or Range(0.0, reach, _GRID.xf_step),
            "yf": self.yf or _symmetric(reach, _GRID.yf_step),
            "thetaf": self.thetaf or Range(_GRID.thetaf_min, _GRID.thetaf_max, _GRID.thetaf_step),
        }
        total = int(np.prod([float(r.count(name)) for name, r in ranges.items()]))
        if total > 50 * max_queries:  # counted before anything is allocated
            raise BatchTooLargeError(f"the grid has {total} points; narrow the ranges (limit {max_queries} queries)")
        if not self.in_domain_only and total > max_queries:  # every point would be answered
            raise BatchTooLargeError(f"the grid has {total} points; the limit is {max_queries} queries")
        axes = [r.values(name) for name, r in ranges.items()]
        shape = tuple(len(a) for a in axes)
        # Built and filtered in slabs of _GRID_SLAB points: a 5 M-point rectangle (the most a request may name) is
        # never held whole (it took ~500 MB in float64 in one piece), only what is kept (<= max_queries) is.
        kept: list[np.ndarray] = []
        n_kept = 0
        initial = self.start
        for start in range(0, total, _GRID_SLAB):
            ix, iy, it = np.unravel_index(np.arange(start, min(start + _GRID_SLAB, total)), shape)
            q = np.empty((len(ix), len(initial) + 3), dtype=np.float32)
            q[:, : len(initial)] = initial
            q[:, -3], q[:, -2], q[:, -1] = axes[0][ix], axes[1][iy], axes[2][it]
            if self.in_domain_only:
                # Reachability only: the start state is the caller's, so the training data's steering support at
                # that speed would keep all or none of the fan. The answer's in_domain flags still apply it.
                q = q[domain.contains(q, data_support=False)]
            kept.append(q)
            n_kept += len(q)
            if n_kept > max_queries:
                raise BatchTooLargeError(
                    f"the grid keeps more than {max_queries} of its {total} points (the limit); narrow the ranges"
                )
        return np.concatenate(kept) if len(kept) != 1 else kept[0]


def _symmetric(reach: float, step: float) -> Range:
    half = np.floor(reach / step) * step
    return Range(-half, half, step)
