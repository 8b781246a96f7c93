"""Vectorised geometry for the planner: a polyline reference path (projection: arc length, signed
lateral offset, tangent heading, a curvature-limited speed) and vehicle footprints (a 4.5 m x 1.8 m
rectangle, approximated by three discs for collision checks, exact for distances).

All poses are of the rear axle (the frame of the served trajectories); the footprint's centre lies
``rear_axle_to_centre_m`` ahead of it along the heading.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


Scalar = np.ndarray | float  # one segment's number (Python float) or each point's segment's [M]


def _foot_along(
    px: np.ndarray, py: np.ndarray, ax: Scalar, ay: Scalar, ux: Scalar, uy: Scalar, length: Scalar,
    rx: np.ndarray, ry: np.ndarray, t: np.ndarray, scratch: np.ndarray,
) -> None:  # fmt: skip
    """Where the feet of points (px, py) [M] lie along segments from (ax, ay) with unit direction (ux, uy) [m],
    clipped to [0, length]: into ``t``, with the offsets from the segment's start in ``rx``, ``ry`` (all [M], in
    place; ``scratch`` is overwritten). ``Polyline.project``'s per-segment pass and its nearest-segment pass."""
    np.subtract(px, ax, out=rx)
    np.subtract(py, ay, out=ry)
    np.multiply(rx, ux, out=t)
    np.multiply(ry, uy, out=scratch)
    t += scratch
    np.maximum(t, 0.0, out=t)
    np.minimum(t, length, out=t)


@dataclass(frozen=True)
class Projection:
    """Of points ``[...]`` onto a polyline: arc length ``s`` [m] of the foot point, signed lateral offset ``d``
    [m] (left of the travel direction positive), ``heading`` [rad] of the segment there, its ``segment`` index."""

    s: np.ndarray
    d: np.ndarray
    heading: np.ndarray
    segment: np.ndarray

    def take(self, rows: np.ndarray) -> Projection:
        """The projections of the points ``rows`` (an index or mask over the first axis) selects."""
        return Projection(self.s[rows], self.d[rows], self.heading[rows], self.segment[rows])


@dataclass(frozen=True)
class Polyline:
    """A reference path through ``vertices`` [V, 2] (V >= 2), travelled from the first to the last vertex."""

    vertices: np.ndarray
    s: np.ndarray = field(init=False, repr=False)  # [V] arc length at each vertex
    headings: np.ndarray = field(init=False, repr=False)  # [V-1] heading of each segment
    curvature: np.ndarray = field(init=False, repr=False)  # [V] |heading change| / mean adjacent length

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 2:
            raise ValueError(f"a polyline needs vertices of shape [V >= 2, 2], got {list(v.shape)}")
        seg = np.diff(v, axis=0)
        length = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(length <= 0):
            raise ValueError("a polyline's consecutive vertices must differ")
        headings = np.arctan2(seg[:, 1], seg[:, 0])
        turn = np.abs(wrap_angle(np.diff(headings)))
        curvature = np.zeros(len(v))
        curvature[1:-1] = turn / (0.5 * (length[:-1] + length[1:]))
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "s", np.concatenate([[0.0], np.cumsum(length)]))
        object.__setattr__(self, "headings", headings)
        object.__setattr__(self, "curvature", curvature)

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def project(self, points: np.ndarray) -> Projection:
        """Nearest foot points of ``points`` [..., 2] on the polyline (exact: every segment is tried).

        One pass over the points per segment, on [M] arrays reused in place: the [M, S] temporaries of one
        broadcast (tens of MB for a candidate fan's corners) left the caches, this is ~3.5x faster with the same
        values bit for bit (the same operations per point and segment; ties keep the first segment)."""
        p = np.asarray(points, dtype=np.float64)
        shape = p.shape[:-1]
        flat = p.reshape(-1, 2)
        px, py = np.ascontiguousarray(flat[:, 0]), np.ascontiguousarray(flat[:, 1])
        a, u, seg_len, scalars = self._segments
        m = len(flat)
        best = np.full(m, np.inf)  # squared distance to the nearest segment so far [m^2]
        best_seg = np.zeros(m, dtype=np.int64)
        rx, ry, t, ex, ey = (np.empty(m) for _ in range(5))
        better = np.empty(m, dtype=bool)
        for j, (ax, ay, ux, uy, length) in enumerate(scalars):  # Python floats: the same doubles, cheaper to pass
            _foot_along(px, py, ax, ay, ux, uy, length, rx, ry, t, ex)  # t: along the segment [m]
            np.multiply(t, ux, out=ex)
            np.subtract(rx, ex, out=ex)
            np.multiply(t, uy, out=ey)
            np.subtract(ry, ey, out=ey)
            ex *= ex
            ey *= ey
            ex += ey  # squared distance to segment j
            if j:  # (segment 0: best_seg is 0 already)
                np.less(ex, best, out=better)
                np.copyto(best_seg, j, where=better)
            np.fmin(best, ex, out=best)  # = ex where ex < best (fmin: a NaN distance leaves best, as that test does)
        if len(scalars) > 1:
            # where along its nearest segment each point's foot lies [m]: the loop's operations, once, on that segment
            ax, ay = a[best_seg, 0], a[best_seg, 1]
            ux, uy = u[best_seg, 0], u[best_seg, 1]
            _foot_along(px, py, ax, ay, ux, uy, seg_len[best_seg], rx, ry, t, ex)
        best_t = t  # one segment: the loop's own
        best_t[best == np.inf] = 0.0  # no segment was nearer than inf (non-finite points): as the loop left them
        cross = ux * (flat[:, 1] - ay) - uy * (flat[:, 0] - ax)  # left of the segment: positive
        d = np.sqrt(best) * np.where(cross < 0, -1.0, 1.0)
        s = self.s[best_seg] + best_t
        return Projection(
            s.reshape(shape), d.reshape(shape), self.headings[best_seg].reshape(shape), best_seg.reshape(shape)
        )

    @functools.cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[tuple[float, float, float, float, float]]]:
        """Per segment: its start [S, 2], unit direction [S, 2], length [S] and these as Python floats (ax, ay, ux, uy,
        length), computed once per polyline rather than per projection."""
        a = self.vertices[:-1]
        ab = np.diff(self.vertices, axis=0)
        seg_len = np.diff(self.s)
        u = ab / seg_len[:, None]
        scalars = [tuple(row) for row in np.column_stack([a, u, seg_len]).tolist()]
        return a, u, seg_len, scalars

    def speed_limit(self, s: np.ndarray, v_max: float, a_lat_m_s2: float) -> np.ndarray:
        """min(v_max, sqrt(a_lat / curvature)) at arc lengths ``s``, linear between vertices."""
        with np.errstate(divide="ignore"):
            v_vertex = np.minimum(v_max, np.sqrt(a_lat_m_s2 / self.curvature))
        return np.interp(s, self.s, v_vertex)

    def approach_speed(
        self, s_now: float, v_max: float, a_lat_m_s2: float, decel_m_s2: float, ahead_m: float, window_m: float = 5.0
    ) -> float:
        """The fastest speed at ``s_now`` [m] from which braking at ``decel_m_s2`` reaches every point within
        ``ahead_m`` at no more than sqrt(a_lat / kappa): min over those points of sqrt(v_lim^2 + 2 b ds) [m/s],
        at most ``v_max``. kappa is the heading change over +-``window_m`` of arc divided by its length (a
        vertex's own curvature overstates a bend drawn with few vertices). A planner whose horizon (3 s) ends
        before a sharp turn otherwise arrives too fast for any candidate that turns in time to stay on the road."""
        at = s_now + np.arange(0.0, ahead_m, 1.0)  # [P] 1 m apart
        unwrapped = np.concatenate(
            [[self.headings[0]], self.headings[0] + np.cumsum(wrap_angle(np.diff(self.headings)))]
        )
        mid = 0.5 * (self.s[:-1] + self.s[1:])  # [V-1] the segments' midpoints carry their headings
        lo, hi = np.interp(at - window_m, mid, unwrapped), np.interp(at + window_m, mid, unwrapped)
        kappa = np.abs(hi - lo) / (2.0 * window_m)
        with np.errstate(divide="ignore"):
            v_lim = np.minimum(v_max, np.sqrt(a_lat_m_s2 / kappa))
        return float(np.min(np.sqrt(v_lim**2 + 2.0 * decel_m_s2 * (at - s_now)), initial=v_max))

    def point_at(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at arc length ``s`` (clipped to the path)."""
        s = float(np.clip(s, 0.0, self.length))
        j = int(np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.headings) - 1))
        h = float(self.headings[j])
        x, y = self.vertices[j] + (s - self.s[j]) * np.array([np.cos(h), np.sin(h)])
        return float(x), float(y), h

    def offset(self, d: float) -> np.ndarray:
        """The vertices shifted ``d`` to the left (for drawing road edges), [V, 2]."""
        normals = np.stack([-np.sin(self.headings), np.cos(self.headings)], axis=1)
        vertex_normals = np.concatenate([normals[:1], normals[:-1] + normals[1:], normals[-1:]])
        vertex_normals /= np.linalg.norm(vertex_normals, axis=1, keepdims=True)
        # the miter: keep the offset distance d from both adjacent segments
        cos_half = np.einsum("ij,ij->i", vertex_normals, np.concatenate([normals, normals[-1:]]))
        out: np.ndarray = self.vertices + d * vertex_normals / np.maximum(cos_half, 0.2)[:, None]
        return out


def straight_path(start: tuple[float, float], end: tuple[float, float]) -> Polyline:
    return Polyline(np.array([start, end], dtype=np.float64))


def left_turn_path(approach_m: float, radius_m: float, exit_m: float, step_deg: float = 5.0) -> Polyline:
    """Along +x from (0, 0) for ``approach_m``, a 90 degree left arc of ``radius_m``, then along +y for ``exit_m``."""
    angles = np.deg2rad(np.arange(0.0, 90.0 + 1e-9, step_deg))
    arc = np.stack([approach_m + radius_m * np.sin(angles), radius_m * (1.0 - np.cos(angles))], axis=1)
    end = arc[-1] + np.array([0.0, exit_m])
    return Polyline(np.vstack([[0.0, 0.0], arc, end]))


@dataclass(frozen=True)
class Footprint:
    """A vehicle's rectangle and its disc approximation (discs of equal radius covering the rectangle)."""

    length_m: float = 4.5
    width_m: float = 1.8
    rear_axle_to_centre_m: float = 1.3  # wheelbase / 2: equal overhangs of 0.95 m
    n_discs: int = 3

    @property
    def disc_offsets(self) -> np.ndarray:
        """Disc centres along the heading, from the rear axle [m]: the rectangle cut into n equal squares-ish."""
        piece = self.length_m / self.n_discs
        return self.rear_axle_to_centre_m - self.length_m / 2 + piece * (np.arange(self.n_discs) + 0.5)

    @property
    def disc_radius(self) -> float:
        """Each disc covers its piece of the rectangle: half the piece's diagonal."""
        return float(np.hypot(self.length_m / self.n_discs / 2, self.width_m / 2))

    def discs(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Disc centres [..., n_discs, 2] of rear-axle poses [...]."""
        off = self.disc_offsets
        c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
        return np.stack([np.asarray(x)[..., None] + off * c, np.asarray(y)[..., None] + off * s], axis=-1)

    def corners(self, x: np.ndarray, y: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """Rectangle corners [..., 4, 2] (counter-clockwise from rear right) of rear-axle poses [...]."""
        back = self.rear_axle_to_centre_m - self.length_m / 2
        front = back + self.length_m
        half = self.width_m / 2
        lx = np.array([back, front, front, back])
        ly = np.array([-half, -half, half, half])
        c, s = np.cos(theta)[..., None], np.sin(theta)[..., None]
        px = np.asarray(x)[..., None] + lx * c - ly * s
        py = np.asarray(y)[..., None] + lx * s + ly * c
        return np.stack([px, py], axis=-1)


def disc_clearance(a: np.ndarray, b: np.ndarray, radius_a: float, radius_b: float) -> np.ndarray:
    """Smallest gap between two disc sets a [..., Da, 2] and b [..., Db, 2] (broadcast): min centre distance
    minus both radii [m]; <= 0 means the discs overlap."""
    diff = a[..., :, None, :] - b[..., None, :, :]
    dist = np.sqrt(np.einsum("...k,...k->...", diff, diff))
    out: np.ndarray = dist.min(axis=(-2, -1)) - radius_a - radius_b
    return out


def footprint_clearance(
    ego: Footprint, x: np.ndarray, y: np.ndarray, theta: np.ndarray, other: Footprint, pose: np.ndarray
) -> np.ndarray:
    """``disc_clearance`` of the ego's discs at rear-axle poses ``x, y, theta`` [n, T] against ``other``'s discs at
    its poses ``pose`` [T, 3] (one per sample, the same for every candidate): [n, T], the smallest centre distance
    minus both radii [m] (<= 0: the discs overlap).

    The same minimum, without the [n, T, Da, Db, 2] differences: in the other vehicle's frame at each sample, the
    ego's disc k sits at (X_k, Y_k) and the other's discs on its x axis at equally spaced offsets b_l, so over l
    the nearest is the offset nearest X_k (clipped to the ends) and only the Da distances to those are computed:
    ~15x less work than every pair (5 x 5 discs), the same values up to rounding (tests/planner/test_costs.py)."""
    qx, qy, qt = pose[:, 0], pose[:, 1], pose[:, 2]  # [T]
    cw, sw = np.cos(qt), np.sin(qt)
    dx, dy = x - qx, y - qy  # [n, T] rear axle relative to the other's reference point
    along = dx * cw + dy * sw  # ... in its frame
    across = dy * cw - dx * sw
    rel = theta - qt
    c, s = np.cos(rel), np.sin(rel)  # the ego's heading in the other's frame
    offsets = other.disc_offsets
    first, last = float(offsets[0]), float(offsets[-1])
    spacing = (last - first) / (len(offsets) - 1) if len(offsets) > 1 else 0.0
    best: np.ndarray | None = None
    for a in ego.disc_offsets:
        px = along + a * c
        py = across + a * s
        if spacing > 0:
            nearest = np.rint((px - first) / spacing)
            np.clip(nearest, 0.0, len(offsets) - 1.0, out=nearest)
            nearest *= spacing
            nearest += first
            px -= nearest
        else:
            px -= first
        d2 = px * px
        d2 += py * py
        best = d2 if best is None else np.minimum(best, d2, out=best)
    assert best is not None
    out: np.ndarray = np.sqrt(best) - ego.disc_radius - other.disc_radius
    return out


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(np.einsum("...k,...k->...", p - a, ab) / np.einsum("...k,...k->...", ab, ab), 0.0, 1.0)
    e = p - (a + t[..., None] * ab)
    out: np.ndarray = np.sqrt(np.einsum("...k,...k->...", e, e))
    return out


def _separated(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Separating-axis test of convex quadrilaterals pa, pb [..., 4, 2]: True where they do not overlap."""
    separated = np.zeros(pa.shape[:-2], dtype=bool)
    for poly in (pa, pb):
        edges = np.roll(poly, -1, axis=-2) - poly
        normals = np.stack([-edges[..., 1], edges[..., 0]], axis=-1)  # [..., 4, 2]
        proj_a = np.einsum("...ek,...vk->...ev", normals, pa)
        proj_b = np.einsum("...ek,...vk->...ev", normals, pb)
        gap = (proj_a.min(-1) > proj_b.max(-1)) | (proj_b.min(-1) > proj_a.max(-1))
        separated |= gap.any(-1)
    return separated


def rectangle_distance(pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Exact distance between rectangles (corners [..., 4, 2], e.g. ``Footprint.corners``); 0 where they overlap."""
    ea, eb = np.roll(pa, -1, axis=-2), np.roll(pb, -1, axis=-2)
    d_ab = _point_segment_distance(pa[..., :, None, :], pb[..., None, :, :], eb[..., None, :, :])  # [..., 4, 4]
    d_ba = _point_segment_distance(pb[..., :, None, :], pa[..., None, :, :], ea[..., None, :, :])
    dist = np.minimum(d_ab.min(axis=(-2, -1)), d_ba.min(axis=(-2, -1)))
    out: np.ndarray = np.where(_separated(pa, pb), dist, 0.0)
    return out
