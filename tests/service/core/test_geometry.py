"""The trained input domain (``InputDomain``), the origin transform and the query grid, checked directly
against their definitions: every clause of the in_domain rule at its edge, and laws (hypothesis) where the
geometry has them."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mp_rbfn.kernel.contract import initial_steering_limit, r_max, r_min, steering_support
from mp_rbfn.kernel.errors import BatchTooLargeError, InvalidQueryError
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.core.geometry import GridSpec, InputDomain, Pose, Range, to_global

FAST = settings(max_examples=60, deadline=None)
DOMAIN = InputDomain()


def one(domain: InputDomain, query: list[float], data_support: bool = True) -> bool:
    out = domain.contains(np.array([query], dtype=np.float64), data_support=data_support)
    assert out.shape == (1,) and out.dtype == bool
    return bool(out[0])


def at_radius(v0: float, delta0: float, radius: float, bearing: float = 0.3, thetaf: float = 0.0) -> list[float]:
    return [v0, delta0, radius * np.cos(bearing), radius * np.sin(bearing), thetaf]


# ---------------------------------------------------------------------------------------------------------------
# InputDomain.contains: each clause at its edge (inside by less than the 1e-6 slack, outside by more)
# ---------------------------------------------------------------------------------------------------------------
def test_the_defaults_are_the_spec_domain() -> None:
    assert DOMAIN.v0_m_s == (0.0, 28.0) and DOMAIN.delta0_rad == (-1.0, 1.0) and DOMAIN.thetaf_rad == (-1.6, 1.6)
    assert DOMAIN.a_max_lat_m_s2 == 4.9 and DOMAIN.extent is None and DOMAIN.steering is None


@pytest.mark.parametrize("v0", [0.0, 28.0])
def test_speed_edges(v0: float) -> None:
    radius = float(r_min(v0, vehicle=PAPER) + r_max(v0, vehicle=PAPER)) / 2
    assert one(DOMAIN, at_radius(v0, 0.0, radius))
    beyond = v0 + 3e-6 if v0 else -3e-6
    assert not one(DOMAIN, at_radius(beyond, 0.0, radius))
    assert not one(InputDomain(v0_m_s=(1.0, 27.0)), at_radius(v0, 0.0, radius))


def test_speed_range_slack_is_one_micro_unit_on_both_sides() -> None:
    domain = InputDomain(v0_m_s=(10.0, 12.0), a_max_lat_m_s2=100.0)
    edges = [(10.0, True), (10.0 - 5e-7, True), (10.0 - 2e-6, False), (12.0 + 5e-7, True), (12.0 + 2e-6, False)]
    for v0, want in edges:
        assert one(domain, at_radius(v0, 0.0, 30.0)) is want, v0


@pytest.mark.parametrize("edge", [-1.0, 1.0])
def test_steering_edges_at_standstill(edge: float) -> None:
    # At v0 = 0 the g-g ellipse admits any steering: only the steering range decides.
    assert one(DOMAIN, at_radius(0.0, edge, 20.0))
    assert one(DOMAIN, at_radius(0.0, edge * (1 + 5e-7), 20.0))
    assert not one(DOMAIN, at_radius(0.0, edge * (1 + 3e-6), 20.0))
    assert not one(InputDomain(delta0_rad=(-0.5, 0.5)), at_radius(0.0, edge * 0.6, 20.0))


@pytest.mark.parametrize("edge", [-1.6, 1.6])
def test_final_yaw_edges(edge: float) -> None:
    assert one(DOMAIN, at_radius(10.0, 0.0, 20.0, thetaf=edge))
    assert one(DOMAIN, at_radius(10.0, 0.0, 20.0, thetaf=edge * (1 + 3e-7)))
    assert not one(DOMAIN, at_radius(10.0, 0.0, 20.0, thetaf=edge * (1 + 3e-6)))
    assert not one(InputDomain(thetaf_rad=(-1.0, 1.0)), at_radius(10.0, 0.0, 20.0, thetaf=edge * 0.7))


@pytest.mark.parametrize("v0", [3.0, 10.0, 25.0])
@pytest.mark.parametrize("sign", [-1.0, 1.0])
def test_the_g_g_ellipse_at_t0_bounds_the_steering_of_either_sign(v0: float, sign: float) -> None:
    limit = float(initial_steering_limit(v0, vehicle=PAPER))
    radius = float(r_min(v0, vehicle=PAPER) + r_max(v0, vehicle=PAPER)) / 2
    assert one(DOMAIN, at_radius(v0, sign * limit, radius))
    assert not one(DOMAIN, at_radius(v0, sign * limit * 1.001, radius))
    # the lateral limit is the domain's own (manifest a_max_lat), not the vehicle's
    assert not one(InputDomain(a_max_lat_m_s2=2.0), at_radius(v0, sign * limit, radius))
    assert one(InputDomain(a_max_lat_m_s2=9.8), at_radius(v0, sign * limit * 1.3 if limit < 0.7 else sign * limit,
                                                          radius))  # fmt: skip


def test_the_lateral_acceleration_slack_is_relative() -> None:
    v0, radius = 10.0, 20.0
    # lateral = a_max * (1 + 5e-7): inside; a_max * (1 + 5e-6): outside
    for factor, want in [(1 + 5e-7, True), (1 + 5e-6, False)]:
        delta = float(np.arctan(PAPER.a_max_lat_m_s2 * factor * PAPER.wheelbase_m / v0**2))
        assert one(InputDomain(), at_radius(v0, delta, radius)) is want


def test_steering_past_the_tangent_pole_is_never_admissible() -> None:
    # A domain (from a manifest) wider than the tangent's pole: tan is clamped at 1.5 rad, so |delta0| = 2 rad
    # (where tan is negative) still breaks the g-g ellipse at speed.
    wide = InputDomain(delta0_rad=(-3.0, 3.0))
    assert not one(wide, at_radius(5.0, 2.0, 20.0))
    assert not one(wide, at_radius(5.0, -2.0, 20.0))
    assert one(wide, at_radius(0.0, 2.0, 20.0))


@pytest.mark.parametrize("v0", [0.0, 5.0, 12.0, 28.0])
def test_annulus_edges(v0: float) -> None:
    lo, hi = float(r_min(v0, vehicle=PAPER)), float(r_max(v0, vehicle=PAPER))
    for radius, want in [(lo, True), (hi, True), (hi + 2e-6, False), (hi - 1e-3, True)]:
        assert one(DOMAIN, at_radius(v0, 0.0, radius, bearing=0.0)) is want, (v0, radius)
    if lo > 0:
        assert not one(DOMAIN, at_radius(v0, 0.0, lo - 2e-6, bearing=0.0))
        assert one(DOMAIN, at_radius(v0, 0.0, lo - 5e-7, bearing=0.0))
        assert one(DOMAIN, at_radius(v0, 0.0, hi + 5e-7, bearing=0.0))


def test_the_annulus_is_a_radius_not_a_forward_distance() -> None:
    v0 = 12.0
    lo = float(r_min(v0, vehicle=PAPER))
    # inside the annulus only through yf: |(xf, yf)| = hypot, not xf alone
    assert one(DOMAIN, [v0, 0.0, 0.0, lo + 1.0, 0.0])
    assert one(DOMAIN, [v0, 0.0, 0.0, -(lo + 1.0), 0.0])
    assert not one(DOMAIN, [v0, 0.0, lo - 1.0, 0.0, 0.0])


# ---------------------------------------------------------------------------------------------------------------
# from_manifest and the data-support rule
# ---------------------------------------------------------------------------------------------------------------
SUPPORT_QUERIES = np.array([[v, d, 20.0, 0.0, 0.0] for v in (4.0, 4.2) for d in (-0.3, 0.3)] + [[15.0, 0.0, 40, 0, 0]])


def test_from_manifest_reads_every_field() -> None:
    manifest = {
        "rule": "data-support-v1", "v0_m_s": [2.0, 20.0], "delta0_rad": [-0.5, 0.4], "thetaf_rad": [-1.0, 1.2],
        "a_max_lat_m_s2": 3.5, "steering_support": steering_support(SUPPORT_QUERIES),
        "data_extent": {"xf": [0, 50], "yf": [-5, 6]},
    }  # fmt: skip
    got = InputDomain.from_manifest(manifest)
    assert got.v0_m_s == (2.0, 20.0) and got.delta0_rad == (-0.5, 0.4) and got.thetaf_rad == (-1.0, 1.2)
    assert got.a_max_lat_m_s2 == 3.5 and isinstance(got.a_max_lat_m_s2, float)
    assert got.extent == {"xf": (0.0, 50.0), "yf": (-5.0, 6.0)}
    assert got.steering == manifest["steering_support"]
    assert isinstance(got.v0_m_s, tuple) and isinstance(got.delta0_rad, tuple) and isinstance(got.thetaf_rad, tuple)


def test_from_manifest_defaults_and_the_extent_counts_only_with_a_steering_support() -> None:
    assert InputDomain.from_manifest({}) == InputDomain()
    assert InputDomain.from_manifest({"rule": "spec-annulus-v1", "data_extent": {"xf": [0, 1]}}).extent is None
    partial = InputDomain.from_manifest({"v0_m_s": [1.0, 2.0]})
    assert partial.v0_m_s == (1.0, 2.0) and partial.delta0_rad == (-1.0, 1.0) and partial.thetaf_rad == (-1.6, 1.6)
    assert partial.a_max_lat_m_s2 == 4.9


def test_the_shipped_manifest_domain_is_the_spec_domain_plus_its_data_extent() -> None:
    import json

    from mp_rbfn.kernel.contract import REPO_MODELS_DIR

    manifest = json.loads((REPO_MODELS_DIR / "mp-rbfn" / "1" / "manifest.json").read_text())
    domain = InputDomain.from_manifest(manifest["input_domain"])
    assert domain.v0_m_s == (0.0, 28.0) and domain.thetaf_rad == (-1.6, 1.6)


def test_data_extent_and_steering_support_narrow_in_domain_unless_switched_off() -> None:
    domain = InputDomain(
        extent={"xf": (0.0, 50.0), "yf": (-5.0, 5.0), "thetaf": (-1.0, 1.0)}, steering=steering_support(SUPPORT_QUERIES)
    )
    cases = [
        ([4.1, 0.2, 20.0, 1.0, 0.1], True),
        ([4.1, 0.2, 20.0, 6.0, 0.1], False),  # yf beyond the extent
        ([4.1, 0.2, 20.0, -5.0, 0.1], True),  # yf at the extent's edge
        ([4.1, 0.2, 20.0, 1.0, 1.2], False),  # thetaf beyond the extent
        ([4.1, 0.35, 20.0, 1.0, 0.1], False),  # steering beyond the data at 4 m/s
        ([15.1, 0.005, 40.0, 1.0, 0.0], True),  # straight start at 15 m/s, within the margin
        ([15.1, 0.05, 40.0, 1.0, 0.0], False),  # steered start at 15 m/s: never in the data
        ([9.0, 0.0, 25.0, 0.0, 0.0], False),  # no data at 9 m/s
    ]
    queries = np.array([q for q, _ in cases])
    assert domain.contains(queries).tolist() == [w for _, w in cases]
    # reachability alone (grid building): only the SPEC annulus, g-g and ranges
    assert domain.contains(queries, data_support=False).tolist() == DOMAIN.contains(queries).tolist()
    assert DOMAIN.contains(queries).all()


def test_an_extent_of_unknown_fields_is_ignored() -> None:
    domain = InputDomain(extent={"speed": (100.0, 200.0)}, steering=None)
    assert one(domain, at_radius(10.0, 0.0, 20.0))


# ---------------------------------------------------------------------------------------------------------------
# in_domain is monotone in the annulus: for fixed start state, bearing and final yaw, the radii that are in the
# domain form exactly the interval [r_min(v0), r_max(v0)]
# ---------------------------------------------------------------------------------------------------------------
@FAST
@given(
    v0=st.floats(0.0, 28.0),
    steer=st.floats(-1.0, 1.0),
    bearing=st.floats(-np.pi, np.pi),
    thetaf=st.floats(-1.6, 1.6),
    radii=st.lists(st.floats(0.0, 100.0), min_size=3, max_size=12),
)
def test_in_domain_is_the_annulus_interval_in_the_radius(
    v0: float, steer: float, bearing: float, thetaf: float, radii: list[float]
) -> None:
    delta0 = steer * float(initial_steering_limit(v0, vehicle=PAPER)) * 0.999
    queries = np.array([at_radius(v0, delta0, r, bearing, thetaf) for r in sorted(radii)])
    inside = DOMAIN.contains(queries)
    radius = np.hypot(queries[:, 2], queries[:, 3])
    want = (radius >= r_min(v0, vehicle=PAPER) - 1e-6) & (radius <= r_max(v0, vehicle=PAPER) + 1e-6)
    assert inside.tolist() == want.tolist()
    # monotone: no radius between two in-domain radii is out of the domain
    idx = np.flatnonzero(inside)
    if idx.size:
        assert inside[idx[0] : idx[-1] + 1].all()


@FAST
@given(v0=st.floats(0.0, 28.0), v1=st.floats(0.0, 28.0))
def test_the_annulus_is_never_empty_and_its_inner_edge_grows_with_speed(v0: float, v1: float) -> None:
    # (its outer edge does not: eq. 17 holds a_long_bar(v0) constant, so r_max dips just above v_s = 7.4 m/s)
    lo, hi = sorted((v0, v1))
    assert r_min(lo, vehicle=PAPER) <= r_min(hi, vehicle=PAPER) and r_min(hi, vehicle=PAPER) < r_max(hi, vehicle=PAPER)


# ---------------------------------------------------------------------------------------------------------------
# The origin transform (to_global) and its inverse
# ---------------------------------------------------------------------------------------------------------------
def test_to_global_rotates_then_shifts_and_adds_the_heading() -> None:
    t = np.zeros((1, 2, 5), dtype=np.float32)
    t[0, 1] = [1.0, 0.0, 7.0, 0.2, 0.1]
    out = to_global(t.copy(), Pose(10.0, -2.0, np.pi / 2))
    np.testing.assert_allclose(out[0, 1], [10.0, -1.0, 7.0, 0.2, 0.1 + np.pi / 2], atol=1e-6)
    np.testing.assert_allclose(out[0, 0], [10.0, -2.0, 0.0, 0.0, np.pi / 2], atol=1e-6)
    t[0, 1] = [0.0, 1.0, 7.0, 0.2, 0.1]
    out = to_global(t.copy(), Pose(0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(out[0, 1, :2], [-1.0, 0.0], atol=1e-6)


def test_to_global_works_in_place() -> None:
    t = np.ones((2, 31, 5), dtype=np.float32)
    assert to_global(t, Pose(1.0, 2.0, 0.5)) is t


def inverse(trajectories: np.ndarray, origin: Pose) -> np.ndarray:
    c, s = np.cos(origin.theta), np.sin(origin.theta)
    out = trajectories.astype(np.float64).copy()
    dx, dy = out[..., 0] - origin.x, out[..., 1] - origin.y
    out[..., 0], out[..., 1] = c * dx + s * dy, -s * dx + c * dy
    out[..., 4] -= origin.theta
    return out


POSES = st.builds(Pose, st.floats(-500, 500), st.floats(-500, 500), st.floats(-np.pi, np.pi))
TRAJECTORIES = st.integers(0, 2**32 - 1).map(
    lambda seed: np.random.default_rng(seed).uniform(-60, 60, (3, 31, 5)).astype(np.float32)
)


@FAST
@given(trajectories=TRAJECTORIES, origin=POSES)
def test_to_global_and_its_inverse_round_trip(trajectories: np.ndarray, origin: Pose) -> None:
    moved = to_global(trajectories.copy(), origin)
    back = inverse(moved, origin)
    np.testing.assert_allclose(back, trajectories, atol=2e-3)  # float32 at |x| ~ 600 m
    # distances between samples and speeds/steering are frame-free
    np.testing.assert_array_equal(moved[..., 2:4], trajectories[..., 2:4])
    step = np.hypot(*np.diff(trajectories[..., :2].astype(np.float64), axis=1).transpose(2, 0, 1))
    moved_step = np.hypot(*np.diff(moved[..., :2].astype(np.float64), axis=1).transpose(2, 0, 1))
    np.testing.assert_allclose(moved_step, step, atol=2e-3)


@FAST
@given(trajectories=TRAJECTORIES, a=POSES, b=POSES)
def test_to_global_composes_like_poses(trajectories: np.ndarray, a: Pose, b: Pose) -> None:
    # placing at a, then placing that frame at b = placing at b * a
    c, s = np.cos(b.theta), np.sin(b.theta)
    ab = Pose(b.x + c * a.x - s * a.y, b.y + s * a.x + c * a.y, a.theta + b.theta)
    twice = to_global(to_global(trajectories.copy(), a), b)
    once = to_global(trajectories.copy(), ab)
    np.testing.assert_allclose(twice[..., :2], once[..., :2], atol=5e-3)
    np.testing.assert_allclose(twice[..., 4], once[..., 4], atol=1e-4)


# ---------------------------------------------------------------------------------------------------------------
# Ranges and grids
# ---------------------------------------------------------------------------------------------------------------
def test_range_counts_inclusively_and_survives_float_drift() -> None:
    assert Range(0.0, 0.3, 0.1).count("x") == 4
    assert Range(0.0, 0.29, 0.1).count("x") == 3
    assert Range(1.0, 1.0, 0.5).count("x") == 1
    np.testing.assert_allclose(Range(-1.6, 1.6, 0.16).values("t"), np.linspace(-1.6, 1.6, 21))
    np.testing.assert_allclose(Range(2.0, 5.0, 1.5).values("x"), [2.0, 3.5, 5.0])


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (Range(0.0, 1.0, 0.0), "step > 0"),
        (Range(0.0, 1.0, -1.0), "step > 0"),
        (Range(1.0, 0.0, 0.1), "max >= min"),
        (Range(float("nan"), 1.0, 0.1), "finite"),
        (Range(0.0, float("inf"), 0.1), "finite"),
        (Range(0.0, 1.0, float("nan")), "finite"),
    ],
)
def test_bad_ranges_are_named(bad: Range, message: str) -> None:
    with pytest.raises(InvalidQueryError, match=message) as err:
        bad.count("yf")
    assert str(err.value).startswith("yf: ")


def test_the_default_grid_is_the_paper_grid_inside_the_annulus() -> None:
    v0 = 10.0
    q = GridSpec(v0=v0, delta0=0.1).queries(DOMAIN, 100_000)
    reach = float(r_max(v0, vehicle=PAPER))
    assert set(np.round(np.unique(q[:, 2]), 4)) <= {round(3.0 * k, 4) for k in range(int(reach // 3) + 1)}
    assert np.unique(q[:, 4]).size == 21 and np.unique(q[:, 3]).min() >= -np.floor(reach)
    assert (q[:, 0] == v0).all() and (q[:, 1] == np.float32(0.1)).all() and q.dtype == np.float32
    assert DOMAIN.contains(q).all()
    full = GridSpec(v0=v0, delta0=0.1, in_domain_only=False).queries(DOMAIN, 100_000)
    xs, ys = int(np.floor(reach / 3.0)) + 1, 2 * int(np.floor(reach)) + 1
    assert len(full) == xs * ys * 21
    assert full[:, 2].max() == pytest.approx(3.0 * (xs - 1)) and full[:, 3].max() == pytest.approx(np.floor(reach))
    assert full[:, 3].min() == pytest.approx(-np.floor(reach))


def test_a_grid_over_the_limit_is_refused_before_it_is_built() -> None:
    # thetaf 2 rad: outside the domain, so nothing is kept and only the rectangle's size counts
    spec = GridSpec(v0=10.0, delta0=0.0, xf=Range(0, 99, 1), yf=Range(0, 9, 1), thetaf=Range(2, 2, 1))
    assert len(spec.queries(DOMAIN, 20)) == 0  # 1000 points = 50 x 20: allowed
    with pytest.raises(BatchTooLargeError, match="1000 points"):
        spec.queries(DOMAIN, 19)


def test_a_non_finite_speed_gives_a_one_point_fan() -> None:
    q = GridSpec(v0=float("nan"), delta0=0.0, in_domain_only=False).queries(DOMAIN, 10_000)
    assert len(q) == 21 and (q[:, 2] == 0).all() and (q[:, 3] == 0).all()


RANGES = st.builds(
    Range,
    st.floats(-30, 60).map(lambda x: round(x, 2)),
    st.floats(-30, 60).map(lambda x: round(x, 2)),
    st.sampled_from([0.25, 0.5, 1.0, 3.0, 7.5]),
).filter(lambda r: r.max >= r.min and (r.max - r.min) / r.step < 40)


@settings(max_examples=30, deadline=None)
@given(
    v0=st.floats(0.0, 28.0),
    delta0=st.floats(-0.05, 0.05),
    xf=st.one_of(st.none(), RANGES),
    yf=st.one_of(st.none(), RANGES),
    thetaf=st.one_of(st.none(), st.sampled_from([Range(-0.32, 0.32, 0.16), Range(1.6, 1.6, 1.0)])),
    in_domain_only=st.booleans(),
)
def test_grid_building_matches_a_direct_enumeration(
    v0: float, delta0: float, xf: Range | None, yf: Range | None, thetaf: Range | None, in_domain_only: bool
) -> None:
    reach = float(r_max(v0, vehicle=PAPER))
    xs = [0.0 + 3.0 * k for k in range(int(np.floor(reach / 3.0 + 1e-9)) + 1)] if xf is None else _enumerate(xf)
    half = np.floor(reach)
    ys = [-half + k for k in range(int(2 * half) + 1)] if yf is None else _enumerate(yf)
    ts = [-1.6 + 0.16 * k for k in range(21)] if thetaf is None else _enumerate(thetaf)
    want = [[v0, delta0, x, y, t] for x, y, t in itertools.product(xs, ys, ts)]
    if in_domain_only and want:
        want = [q for q, keep in zip(want, DOMAIN.contains(np.array(want, dtype=np.float32)), strict=True) if keep]
    got = GridSpec(v0, delta0, xf, yf, thetaf, in_domain_only).queries(DOMAIN, 10**6)
    assert got.shape == (len(want), 5) and got.dtype == np.float32
    if want:
        np.testing.assert_allclose(got, np.array(want, dtype=np.float32), atol=1e-4)


def _enumerate(r: Range) -> list[float]:
    out, k = [], 0
    while r.min + k * r.step <= r.max + 1e-9 * r.step:
        out.append(r.min + k * r.step)
        k += 1
    return out


# ---------------------------------------------------------------------------------------------------------------
# Edges exactly on the slack, pose and range limits, names in errors (each kills a mutant of scripts/mutation.sh)
# ---------------------------------------------------------------------------------------------------------------
def test_the_slack_itself_is_inside() -> None:
    domain = InputDomain(v0_m_s=(10.0, 12.0), a_max_lat_m_s2=100.0)
    assert one(domain, at_radius(12.0 + 1e-6, 0.0, 30.0)) and one(domain, at_radius(10.0 - 1e-6, 0.0, 30.0))
    for v0 in (5.0, 20.0):
        assert one(DOMAIN, [v0, 0.0, float(r_max(v0, vehicle=PAPER)) + 1e-6, 0.0, 0.0])
        assert one(DOMAIN, [v0, 0.0, float(r_min(v0, vehicle=PAPER)) - 1e-6, 0.0, 0.0])


@pytest.mark.parametrize(
    ("pose", "message"),
    [
        ((float("nan"), 0.0, 0.0), r"origin \(nan, 0.0, 0.0\) must be finite"),
        ((0.0, float("inf"), 0.0), "must be finite"),
        ((0.0, 0.0, float("-inf")), "must be finite"),
        ((1e9 * (1 + 1e-12), 0.0, 0.0), r"out of range: \|x\|, \|y\| <= 1e\+09 m, \|theta\| <= 1000 rad"),
        ((0.0, -1.0000001e9, 0.0), "out of range"),
        ((0.0, 0.0, 1000.0001), "out of range"),
    ],
)
def test_origin_poses_are_bounded(pose: tuple[float, float, float], message: str) -> None:
    with pytest.raises(InvalidQueryError, match=message):
        Pose(*pose)


def test_origin_poses_at_their_limits_are_accepted() -> None:
    assert Pose(1e9, -1e9, 1000.0).theta == 1000.0
    assert Pose(-1e9, 1e9, -1000.0).x == -1e9
    assert Pose(1e10 * 0, 0.0, 999.0).theta == 999.0


def test_range_limits() -> None:
    f32 = float(np.finfo(np.float32).max)
    assert Range(0.0, f32, f32 / 4).count("xf") == 5
    with pytest.raises(InvalidQueryError, match=r"^xf: .* exceeds the float32 range of a query$"):
        Range(0.0, f32 * 1.0001, 1.0).count("xf")
    with pytest.raises(InvalidQueryError, match="float32 range"):
        Range(-f32 * 1.0001, 0.0, 1.0).count("xf")
    assert Range(0.0, 1e15 - 2, 1.0).count("yf") == 10**15 - 1
    with pytest.raises(BatchTooLargeError, match=r"^yf: 0.0..1000000000000000.0 step 1.0 has more than 1e\+15 points"):
        Range(0.0, 1e15, 1.0).count("yf")
    with pytest.raises(BatchTooLargeError, match="more than"):
        Range(-f32, f32, 1e-30).count("yf")


def test_grid_errors_name_the_range() -> None:
    for field in ("xf", "yf", "thetaf"):
        bad = {field: Range(1.0, 0.0, 1.0)}
        with pytest.raises(InvalidQueryError, match=f"^{field}: need step > 0"):
            GridSpec(v0=10.0, delta0=0.0, **bad).queries(DOMAIN, 10_000)  # type: ignore[arg-type]


def test_the_grid_limit_is_fifty_times_the_query_limit() -> None:
    spec = GridSpec(v0=10.0, delta0=0.0, xf=Range(0, 100, 1), yf=Range(0, 9, 1), thetaf=Range(2, 2, 1))
    with pytest.raises(BatchTooLargeError, match="1010 points"):
        spec.queries(DOMAIN, 20)  # 1010 > 50 x 20
    assert len(spec.queries(DOMAIN, 21)) == 0


def test_grids_filter_by_reachability_not_by_the_data_support() -> None:
    # a model whose data never started at 10 m/s: in_domain is false for its whole fan, yet the grid keeps the
    # reachable end poses (the answer's in_domain flags say the rest)
    domain = InputDomain(steering=steering_support(np.array([[20.0, 0.0, 50.0, 0.0, 0.0]])), extent={"xf": (40, 60)})
    q = GridSpec(v0=10.0, delta0=0.0).queries(domain, 100_000)
    assert len(q) == len(GridSpec(v0=10.0, delta0=0.0).queries(DOMAIN, 100_000)) > 100
    assert not domain.contains(q).any()


def test_a_full_rectangle_counts_every_point_against_the_limit() -> None:
    spec = GridSpec(v0=10.0, delta0=0.0, xf=Range(0, 9, 1), yf=Range(0, 0, 1), thetaf=Range(0, 0, 1),
                    in_domain_only=False)  # fmt: skip
    assert len(spec.queries(DOMAIN, 10)) == 10
    with pytest.raises(BatchTooLargeError, match=r"^the grid has 10 points; the limit is 9 queries$"):
        spec.queries(DOMAIN, 9)


def test_the_kept_points_count_against_the_limit_across_slabs() -> None:
    # 22 x 10 001 = 220 022 points (xf 0..63 m): four slabs of 65 536; the kept count is summed over all of them
    spec = GridSpec(v0=10.0, delta0=0.0, yf=Range(-50.0, 50.0, 0.01), thetaf=Range(0, 0, 1))
    xs = np.arange(int(r_max(10.0, vehicle=PAPER) // 3) + 1) * 3.0
    ys = -50.0 + 0.01 * np.arange(10_001)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    full = np.zeros((gx.size, 5), np.float32)
    full[:, 0], full[:, 2], full[:, 3] = 10.0, gx.ravel(), gy.ravel()
    want = full[DOMAIN.contains(full)]
    assert 100_000 < len(want) < len(full)
    got = spec.queries(DOMAIN, len(want))
    np.testing.assert_array_equal(got, want)
    with pytest.raises(BatchTooLargeError, match=f"^the grid keeps more than {len(want) - 1} of its 220022 points"):
        spec.queries(DOMAIN, len(want) - 1)


def test_an_exactly_full_grid_is_answered() -> None:
    spec = GridSpec(v0=10.0, delta0=0.0, xf=Range(20, 29, 1), yf=Range(0, 0, 1), thetaf=Range(0, 0, 1))
    assert len(spec.queries(DOMAIN, 10)) == 10  # all ten reachable: exactly the limit
    with pytest.raises(BatchTooLargeError, match="keeps more than 9 of its 10 points"):
        spec.queries(DOMAIN, 9)
