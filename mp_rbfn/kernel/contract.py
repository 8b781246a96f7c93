"""The contracts every part of mp-rbfn agrees on (``docs/spec.md``): frame, time grid, state orders,
the lateral-acceleration and g-g formulas, and the sampling domain.

The kernel imports nothing else of the project (numpy only), so service, training and planner all
import it and none of them depends on another for these facts.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mp_rbfn.kernel.vehicle import DOMAIN_V_MAX_M_S, VehicleProfile

# A query q = (v0 [m/s], delta0 [rad], xf [m], yf [m], thetaf [rad]), vehicle frame at t = 0.
QUERY_FIELDS: tuple[str, ...] = ("v0", "delta0", "xf", "yf", "thetaf")
# The a0 variant (SPEC "Initial acceleration"): a(0) = a0 [m/s^2] fixed, the query (v0, delta0, a0, xf, yf, thetaf).
QUERY_FIELDS_A0: tuple[str, ...] = ("v0", "delta0", "a0", "xf", "yf", "thetaf")
# The OCP's variants: "free-a0" (the paper's: a(0) free) and "a0".
VARIANTS: tuple[str, ...] = ("free-a0", "a0")


def query_fields(variant: str) -> tuple[str, ...]:
    """The query fields of an OCP variant (``VARIANTS``)."""
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    return QUERY_FIELDS_A0 if variant == "a0" else QUERY_FIELDS


def fields_of_width(width: int) -> tuple[str, ...]:
    """The query fields of queries ``width`` numbers wide: 5, the paper's; 6, the a0 variant's (ValueError else)."""
    if width not in (len(QUERY_FIELDS), len(QUERY_FIELDS_A0)):
        raise ValueError(f"queries must have 5 or 6 fields (the a0 variant), got {width}")
    return QUERY_FIELDS_A0 if width == len(QUERY_FIELDS_A0) else QUERY_FIELDS


def variant_of(fields: tuple[str, ...]) -> str:
    """The OCP variant whose queries have ``fields``: "a0" where a0 is one of them, else "free-a0"."""
    return "a0" if "a0" in fields else "free-a0"


# Served trajectory sample order (paper eq. 15): [x, y, v, delta, theta].
STATE_ORDER: tuple[str, ...] = ("x", "y", "v", "delta", "theta")
# OCP state order (SPEC): [x, y, delta, v, theta, a]; controls [j_long, v_delta].
OCP_STATE_ORDER: tuple[str, ...] = ("x", "y", "delta", "v", "theta", "a")
OCP_CONTROL_ORDER: tuple[str, ...] = ("j_long", "v_delta")

HORIZON_S = 3.0
N_NODES = 31  # samples at t = 0.0, 0.1, ..., 3.0 s
DT_S = HORIZON_S / (N_NODES - 1)
TIME_GRID: np.ndarray = np.linspace(0.0, HORIZON_S, N_NODES)

# Columns of the OCP state vector that make up a served trajectory, in STATE_ORDER.
OCP_TO_SERVED: tuple[int, ...] = tuple(OCP_STATE_ORDER.index(s) for s in STATE_ORDER)

# ONNX tensor names (SPEC "Model artifacts"): queries float32 [N, 5] -> trajectories float32 [N, 31, 5].
INPUT_NAME = "queries"
OUTPUT_NAME = "trajectories"
# The optional second output (SPEC "accelerations in the answer"): a(t) [m/s^2] float32 [N, 31], a(T) = 0 exactly.
ACCELERATIONS_NAME = "accelerations"
# The repository's registry (a source checkout; installed servers pass --models-dir).
REPO_MODELS_DIR = Path(__file__).resolve().parents[2] / "models"
# The final-yaw range of the SPEC domain [rad].
THETAF_RANGE_RAD: tuple[float, float] = (-1.6, 1.6)
# fatrop / IPOPT iteration cap of warm-started dataset solves: feasible grid solves converge in <= 31.
OCP_MAX_ITER = 35


# Cost weights (SPEC): both jerks normalised by the same 10 m/s^3.
JERK_NORMALISATION_M_S3 = 10.0


@dataclass(frozen=True)
class SamplingGrid:
    """The paper's sampling grid (Section III-A); all steps and ranges in SI units."""

    v0_min: float = 0.0
    v0_max: float = 28.0
    v0_step: float = 1.0
    delta0_min: float = -1.0
    delta0_max: float = 1.0
    delta0_step: float = 0.1
    thetaf_min: float = THETAF_RANGE_RAD[0]
    thetaf_max: float = THETAF_RANGE_RAD[1]
    thetaf_step: float = 0.16
    xf_step: float = 3.0
    yf_step: float = 1.0

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def v0_values(self) -> np.ndarray:
        return _inclusive_range(self.v0_min, self.v0_max, self.v0_step)

    def delta0_values(self) -> np.ndarray:
        return _inclusive_range(self.delta0_min, self.delta0_max, self.delta0_step)

    def thetaf_values(self) -> np.ndarray:
        return _inclusive_range(self.thetaf_min, self.thetaf_max, self.thetaf_step)


def _inclusive_range(lo: float, hi: float, step: float) -> np.ndarray:
    """lo, lo + step, ..., hi, computed from integer counts so that no float drift adds or drops a point."""
    n = int(np.floor((hi - lo) / step + 1e-9)) + 1
    return np.round(lo + step * np.arange(n), 10)


def lateral_acceleration(v: np.ndarray | float, delta: np.ndarray | float, vehicle: VehicleProfile) -> np.ndarray:
    """a_lat = v^2 tan(delta) / l_wb [m/s^2] (signed), the kinematic single-track model's (paper eq. 4)."""
    return np.asarray(v, dtype=np.float64) ** 2 * np.tan(delta) / vehicle.wheelbase_m


def initial_steering_limit(v0: np.ndarray | float, vehicle: VehicleProfile) -> np.ndarray:
    """The largest |delta0| [rad] the g-g ellipse admits at t = 0 (a(0) = 0 at best) and the steering bound.

    v0^2 tan|delta0| / l_wb <= a_max_lat, capped by delta_max; delta_max at v0 = 0.
    """
    v = np.maximum(np.asarray(v0, dtype=np.float64), 1e-9)
    return np.minimum(vehicle.delta_max_rad, np.arctan(vehicle.a_max_lat_m_s2 * vehicle.wheelbase_m / v**2))


def initial_state_admissible(v0: np.ndarray | float, delta0: np.ndarray | float, vehicle: VehicleProfile) -> np.ndarray:
    """The g-g ellipse at node 0 with the best free a(0) = 0: |v0^2 tan(delta0) / l| <= a_max_lat (and |delta0|
    within the steering bound). Exact, not a relaxation: both v0 and delta0 are fixed by the query."""
    d = np.abs(np.asarray(delta0, dtype=np.float64))
    steerable = d <= vehicle.delta_max_rad * (1.0 + 1e-9)
    lateral = lateral_acceleration(v0, np.minimum(d, vehicle.delta_max_rad), vehicle)
    return steerable & (lateral <= vehicle.a_max_lat_m_s2 * (1.0 + 1e-9))


# The initial-steering support of a model's training data (SPEC "Answers a planner can trust": in_domain):
# per v0 bin of this width, the [min, max] delta0 of the training queries. A query is supported when its
# delta0 lies in the union of its bin's and the two neighbouring bins' ranges, widened by the margin.
STEERING_SUPPORT_BIN_M_S = 0.5
STEERING_SUPPORT_MARGIN_RAD = 0.01


def steering_support(queries: np.ndarray, bin_m_s: float = STEERING_SUPPORT_BIN_M_S) -> dict[str, object]:
    """Per-speed initial-steering range of training queries [N, 5] (None where a bin holds no data)."""
    q = np.asarray(queries, dtype=np.float64)
    n_bins = int(np.ceil(DOMAIN_V_MAX_M_S / bin_m_s))
    index = np.clip((q[:, 0] / bin_m_s).astype(np.int64), 0, n_bins - 1)
    lo, hi = np.full(n_bins, np.inf), np.full(n_bins, -np.inf)
    np.minimum.at(lo, index, q[:, 1])
    np.maximum.at(hi, index, q[:, 1])
    empty = ~np.isfinite(lo)
    return {
        "v0_bin_m_s": bin_m_s,
        "delta0_min_rad": [None if e else round(float(v), 6) for v, e in zip(lo, empty, strict=True)],
        "delta0_max_rad": [None if e else round(float(v), 6) for v, e in zip(hi, empty, strict=True)],
    }


def within_steering_support(
    v0: np.ndarray, delta0: np.ndarray, support: dict[str, object], margin_rad: float = STEERING_SUPPORT_MARGIN_RAD
) -> np.ndarray:
    """[N] bool: delta0 inside the training data's steering range at (about) this speed, see above."""
    return within_steering_bounds(v0, delta0, steering_bounds(support, margin_rad))


SteeringBounds = tuple[float, np.ndarray, np.ndarray]  # (bin width [m/s], lowest [bins], highest [bins] delta0 [rad])


def steering_bounds(support: dict[str, object], margin_rad: float = STEERING_SUPPORT_MARGIN_RAD) -> SteeringBounds:
    """Per v0 bin of a ``steering_support``, the lowest and highest supported delta0: the union of the bin's and its
    two neighbours' ranges, widened by the margin (+-inf bounds where no data: nothing is supported). Built once
    per model version; ``within_steering_bounds`` then looks each query up."""
    width = float(support["v0_bin_m_s"])  # type: ignore[arg-type]
    lo = np.array([np.inf if v is None else v for v in support["delta0_min_rad"]], dtype=np.float64)  # type: ignore[attr-defined]
    hi = np.array([-np.inf if v is None else v for v in support["delta0_max_rad"]], dtype=np.float64)  # type: ignore[attr-defined]
    pad_lo, pad_hi = np.concatenate([[np.inf], lo, [np.inf]]), np.concatenate([[-np.inf], hi, [-np.inf]])
    index = np.arange(lo.size) + 1
    near_lo = np.minimum.reduce([pad_lo[index - 1], pad_lo[index], pad_lo[index + 1]])
    near_hi = np.maximum.reduce([pad_hi[index - 1], pad_hi[index], pad_hi[index + 1]])
    return width, near_lo - margin_rad, near_hi + margin_rad


def within_steering_bounds(v0: np.ndarray, delta0: np.ndarray, bounds: SteeringBounds) -> np.ndarray:
    """[N] bool: delta0 within the ``steering_bounds`` of its v0 bin (speeds beyond the bins: the end bins)."""
    width, lo, hi = bounds
    index = (np.asarray(v0, dtype=np.float64) / width).astype(np.int64)
    index = np.minimum(np.maximum(index, 0), lo.size - 1)  # np.clip of integers costs ~10 us a call (np.iinfo)
    d = np.asarray(delta0, dtype=np.float64)
    return (d >= lo[index]) & (d <= hi[index])


def a_long_bar(a: np.ndarray | float, v: np.ndarray | float, vehicle: VehicleProfile) -> np.ndarray:
    """Paper eq. 3: the longitudinal semi-axis of the g-g ellipse [m/s^2]: a_max * min(1, v_switch / v) when
    accelerating (a > 0: power-limited above v_switch), a_max when braking."""
    v = np.maximum(np.asarray(v, dtype=np.float64), 1e-9)
    powered = vehicle.a_max_long_m_s2 * np.minimum(1.0, vehicle.v_switch_m_s / v)
    return np.where(np.asarray(a) > 0, powered, vehicle.a_max_long_m_s2)


def initial_gg_use(
    v0: np.ndarray | float, delta0: np.ndarray | float, a0: np.ndarray | float, vehicle: VehicleProfile
) -> np.ndarray:
    """The g-g ellipse's value at t = 0 in the a0 variant (SPEC): (a0 / a_long_bar(a0, v0))^2 +
    (v0^2 tan(delta0) / wheelbase / a_max_lat)^2; the start is admissible where it is <= 1."""
    lateral = lateral_acceleration(v0, delta0, vehicle) / vehicle.a_max_lat_m_s2
    return (np.asarray(a0, dtype=np.float64) / a_long_bar(a0, v0, vehicle)) ** 2 + lateral**2


def initial_acceleration_range(
    v0: np.ndarray | float, delta0: np.ndarray | float, vehicle: VehicleProfile
) -> tuple[np.ndarray, np.ndarray]:
    """The [lowest, highest] a0 [m/s^2] the g-g ellipse admits at t = 0 for (v0, delta0) (NaN where even a0 = 0
    breaks it): -a_max sqrt(1 - u^2) .. a_long_bar(+, v0) sqrt(1 - u^2), u the lateral use."""
    lateral = lateral_acceleration(v0, delta0, vehicle) / vehicle.a_max_lat_m_s2
    with np.errstate(invalid="ignore"):
        room = np.sqrt(1.0 - lateral**2)
    return -vehicle.a_max_long_m_s2 * room, a_long_bar(1.0, v0, vehicle) * room


def r_min(v0: np.ndarray | float, vehicle: VehicleProfile) -> np.ndarray:
    """Paper eq. 16: stopping distance at full braking, v0^2 / (2 |a_min|) [m]."""
    v = np.asarray(v0, dtype=np.float64)
    return v**2 / (2.0 * abs(vehicle.a_min_m_s2))


def r_max(v0: np.ndarray | float, vehicle: VehicleProfile, horizon_s: float = HORIZON_S) -> np.ndarray:
    """Paper eq. 17, capped by v_max: distance under constant a_long_bar(v0) for T seconds [m].

    a_long_bar(v0) = a_max * min(1, v_s / v0) (eq. 3 for a >= 0). Once v reaches v_max the vehicle
    cruises, so the distance is v0 t1 + a t1^2 / 2 + v_max (T - t1) with t1 = (v_max - v0) / a.
    """
    v = np.asarray(v0, dtype=np.float64)
    a_bar = vehicle.a_max_long_m_s2 * np.minimum(1.0, vehicle.v_switch_m_s / np.maximum(v, 1e-9))
    # clip to [0, T] (maximum then minimum: np.clip's wrapper costs ~5 us a call; the same values, v_max - v is never
    # -0.0)
    t1 = np.minimum(np.maximum((vehicle.v_max_m_s - v) / a_bar, 0.0), horizon_s)
    return v * t1 + 0.5 * a_bar * t1**2 + vehicle.v_max_m_s * (horizon_s - t1)


def validate_queries(
    queries: object, vehicle: VehicleProfile | None, fields: tuple[str, ...] = QUERY_FIELDS
) -> np.ndarray:
    """Check a batch of queries and return it as float64 [N, len(fields)]; raise InvalidQueryError naming the problem.

    A single query of shape [len(fields)] is accepted and returned as [1, len(fields)]. ``vehicle``: the profile
    whose speed, steering (and a0: acceleration) limits the queries must respect; None where no vehicle is known yet
    (a client before it sends): the shape, finiteness and v0 >= 0 only (the server checks the answering model's
    limits). ``fields``: the answering model's query fields (``QUERY_FIELDS`` or, a0 variant, ``QUERY_FIELDS_A0``).
    """
    from mp_rbfn.kernel.errors import InvalidQueryError

    try:
        arr = np.asarray(queries, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidQueryError(f"queries must be numbers, shape [N, {len(fields)}]: {exc}") from None
    if arr.size == 0:
        raise InvalidQueryError("no queries: the batch is empty")
    if arr.ndim == 1 and arr.shape[0] == len(fields):
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != len(fields):
        raise InvalidQueryError(
            f"queries must have shape [N, {len(fields)}] ({', '.join(fields)}), got {list(arr.shape)}"
        )
    lo, hi = _query_box(vehicle, fields)
    if ((arr >= lo) & (arr <= hi)).all():  # the common case: every check below passes (4 numpy calls, not ~12)
        return arr
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise InvalidQueryError(f"query {row}: {fields[col]} is {arr[row, col]} (must be finite)")
    negative = np.nonzero(arr[:, 0] < 0)[0]
    if negative.size:
        row = int(negative[0])
        raise InvalidQueryError(f"query {row}: v0 = {arr[row, 0]} m/s is negative (the vehicle drives forward)")
    if vehicle is not None:
        _check_vehicle_limits(arr, vehicle)
        if "a0" in fields:
            _check_acceleration(arr[:, fields.index("a0")], vehicle)
    return arr


@functools.lru_cache(maxsize=64)
def _query_box(vehicle: VehicleProfile | None, fields: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Per query field, the lowest and highest value ``validate_queries`` lets pass: v0 in [0, v_max], delta0 in
    [-delta_max, delta_max], a0 in [a_min, a_max_long] of ``vehicle`` (None: v0 >= 0 only), the others finite. NaN and
    +-inf fail a comparison with these finite bounds, so a batch inside the box passes every one of its checks (a
    query outside it gets the detailed checks and their message)."""
    big = float(np.finfo(np.float64).max)
    lo, hi = np.full(len(fields), -big), np.full(len(fields), big)
    lo[0] = 0.0  # v0 (the first field of every variant)
    if vehicle is not None:
        hi[0] = vehicle.v_max_m_s
        lo[1], hi[1] = -vehicle.delta_max_rad, vehicle.delta_max_rad  # |delta0| <= delta_max, exactly
        if "a0" in fields:
            lo[fields.index("a0")], hi[fields.index("a0")] = vehicle.a_min_m_s2, vehicle.a_max_long_m_s2
    lo.flags.writeable = hi.flags.writeable = False  # shared by every call
    return lo, hi


def _check_acceleration(a0: np.ndarray, vehicle: VehicleProfile) -> None:
    """a_min <= a0 <= a_max_long of ``vehicle`` [m/s^2], or InvalidQueryError naming the query."""
    from mp_rbfn.kernel.errors import InvalidQueryError

    bad = np.nonzero((a0 < vehicle.a_min_m_s2) | (a0 > vehicle.a_max_long_m_s2))[0]
    if bad.size:
        row = int(bad[0])
        raise InvalidQueryError(
            f"query {row}: a0 = {a0[row]} m/s^2 lies outside [{vehicle.a_min_m_s2}, {vehicle.a_max_long_m_s2}] "
            f"m/s^2 of vehicle {vehicle.name!r}"
        )


def _check_vehicle_limits(arr: np.ndarray, vehicle: VehicleProfile) -> None:
    """v0 <= v_max and |delta0| <= delta_max of ``vehicle`` for queries [N, 5], or InvalidQueryError naming both."""
    from mp_rbfn.kernel.errors import InvalidQueryError

    fast = np.nonzero(arr[:, 0] > vehicle.v_max_m_s)[0]
    if fast.size:
        row = int(fast[0])
        raise InvalidQueryError(
            f"query {row}: v0 = {arr[row, 0]} m/s exceeds v_max = {vehicle.v_max_m_s} m/s of vehicle {vehicle.name!r}"
        )
    steer = np.nonzero(np.abs(arr[:, 1]) > vehicle.delta_max_rad)[0]
    if steer.size:
        row = int(steer[0])
        raise InvalidQueryError(
            f"query {row}: |delta0| = {abs(arr[row, 1])} rad exceeds the steering limit {vehicle.delta_max_rad} rad "
            f"of vehicle {vehicle.name!r}"
        )
