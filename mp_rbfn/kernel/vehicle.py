"""Vehicle profiles (SPEC "Vehicle profiles"): every vehicle number the OCP, the domain, the trust fields and
the planner use, with a name.

The kernel holds the formulas (``mp_rbfn.kernel.contract``); a profile is passed to them. ``paper`` is built in
(the paper's BMW 320i, Table V, with CommonRoad vehicle 2's rectangle); ``ford-escort``, ``bmw-320i`` and
``vw-vanagon`` are read at run time from the ``commonroad-vehicle-models`` package (training side only: the
service reads a model's profile from its manifest); a user's profile is a TOML file with a ``base`` and the fields
it overrides. Every way in ends in ``VehicleProfile.checked``, so a bad number is refused with its field named.
"""

from __future__ import annotations

import functools
import math
import tomllib
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.errors import MpRbfnError

V_MIN_M_S = 0.0  # every profile drives forward only (SPEC: v >= 0)
# The sampling domain's speed cap [m/s]: a CommonRoad profile's v_max is min(its own, this).
DOMAIN_V_MAX_M_S = 28.0
# CommonRoad has no lateral limit and a jerk bound of 10 000: every profile keeps the paper's (SPEC).
PAPER_A_MAX_LAT_M_S2 = 4.9
PAPER_J_LONG_MAX_M_S3 = 10.0


class VehicleProfileError(MpRbfnError, ValueError):
    """A vehicle profile that cannot be used: unknown name or key, missing or out-of-range value."""


@dataclass(frozen=True)
class VehicleProfile:
    """One vehicle's kinematic single-track parameters, the OCP's bounds and the ego's rectangle (SI units)."""

    name: str
    wheelbase_m: float  # l_wb, rear axle to front axle
    delta_max_rad: float  # steering angle bound |delta| <= delta_max
    v_delta_max_rad_s: float  # steering rate bound
    v_max_m_s: float  # speed bound (also the sampling domain's v0 range)
    a_max_long_m_s2: float  # a_max of eq. 3 (accelerating, below v_switch)
    a_min_m_s2: float  # braking bound (negative)
    v_switch_m_s: float  # above it acceleration is power-limited: a_max * v_switch / v
    a_max_lat_m_s2: float  # g-g ellipse's lateral semi-axis
    j_long_max_m_s3: float  # longitudinal jerk bound
    length_m: float  # ego rectangle (collision checks of the planner)
    width_m: float

    @property
    def v_min_m_s(self) -> float:
        return V_MIN_M_S

    def numbers(self) -> dict[str, float]:
        """Every number, no name: what makes two profiles the same vehicle."""
        return dict(zip(NUMBER_FIELDS, self._number_values, strict=True))

    @functools.cached_property
    def _number_values(self) -> tuple[float, ...]:
        # computed once per profile: the service compares a model's profile with its classifier's on every request
        return tuple(getattr(self, k) for k in NUMBER_FIELDS)

    def as_dict(self) -> dict[str, Any]:
        """The manifest / metadata form: the name and every number."""
        return asdict(self)

    def same_vehicle(self, other: VehicleProfile) -> bool:
        return self._number_values == other._number_values

    def checked(self) -> VehicleProfile:
        """This profile, or VehicleProfileError naming the first field out of its range."""
        if not isinstance(self.name, str) or not self.name.strip():
            raise VehicleProfileError("vehicle profile: name must be a non-empty string")
        for f in fields(self):
            if f.name == "name":
                continue
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise VehicleProfileError(f"vehicle profile {self.name!r}: {f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise VehicleProfileError(f"vehicle profile {self.name!r}: {f.name} is {value} (must be finite)")
            rule = _RANGES[f.name]
            if not rule[0](float(value)):
                raise VehicleProfileError(f"vehicle profile {self.name!r}: {f.name} = {value} {rule[1]}")
        numbers = {f.name: float(getattr(self, f.name)) for f in fields(self) if f.name != "name"}
        return replace(self, **numbers)  # type: ignore[arg-type]


_RANGES: dict[str, tuple[Callable[[float], bool], str]] = {
    "wheelbase_m": (lambda v: v > 0, "must be > 0 m"),
    "delta_max_rad": (lambda v: 0 < v < math.pi / 2, "must lie in (0, pi/2) rad"),
    "v_delta_max_rad_s": (lambda v: v > 0, "must be > 0 rad/s"),
    "v_max_m_s": (lambda v: 0 < v <= DOMAIN_V_MAX_M_S, f"must lie in (0, {DOMAIN_V_MAX_M_S}] m/s (the domain's cap)"),
    "a_max_long_m_s2": (lambda v: v > 0, "must be > 0 m/s^2"),
    "a_min_m_s2": (lambda v: v < 0, "must be < 0 m/s^2 (a braking bound)"),
    "v_switch_m_s": (lambda v: v > 0, "must be > 0 m/s"),
    "a_max_lat_m_s2": (lambda v: v > 0, "must be > 0 m/s^2"),
    "j_long_max_m_s3": (lambda v: v > 0, "must be > 0 m/s^3"),
    "length_m": (lambda v: v > 0, "must be > 0 m"),
    "width_m": (lambda v: v > 0, "must be > 0 m"),
}
NUMBER_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(VehicleProfile) if f.name != "name")

# The paper's BMW 320i (Table V); length and width of CommonRoad vehicle 2 (SPEC).
PAPER = VehicleProfile(
    name="paper",
    wheelbase_m=2.6,
    delta_max_rad=1.0,
    v_delta_max_rad_s=0.4,
    v_max_m_s=28.0,
    a_max_long_m_s2=11.5,
    a_min_m_s2=-11.5,
    v_switch_m_s=7.4,
    a_max_lat_m_s2=PAPER_A_MAX_LAT_M_S2,
    j_long_max_m_s3=PAPER_J_LONG_MAX_M_S3,
    length_m=4.508,
    width_m=1.61,
)

# CommonRoad's vehicles (commonroad-vehicle-models 3.0.2): name -> its parameters_vehicleN module's number.
COMMONROAD_VEHICLES: dict[str, int] = {"ford-escort": 1, "bmw-320i": 2, "vw-vanagon": 3}
BUILT_IN: tuple[str, ...] = ("paper", *COMMONROAD_VEHICLES)


def commonroad_profile(name: str) -> VehicleProfile:
    """A CommonRoad vehicle read from ``commonroad-vehicle-models`` with SPEC's mapping (not copied numbers)."""
    import importlib

    number = COMMONROAD_VEHICLES[name]
    try:
        module = importlib.import_module(f"vehiclemodels.parameters_vehicle{number}")
    except ImportError:
        raise VehicleProfileError(
            f"vehicle profile {name!r} is read from the commonroad-vehicle-models package, which is not installed "
            "(pip install -c constraints.txt -e '.[train]')"
        ) from None
    p = getattr(module, f"parameters_vehicle{number}")()
    return VehicleProfile(
        name=name,
        wheelbase_m=round(p.a + p.b, 10),  # a + b in float leaves 1e-16 tails: 2.39268, not ...0004
        delta_max_rad=p.steering.max,
        v_delta_max_rad_s=p.steering.v_max,
        v_max_m_s=min(p.longitudinal.v_max, DOMAIN_V_MAX_M_S),
        a_max_long_m_s2=p.longitudinal.a_max,
        a_min_m_s2=-p.longitudinal.a_max,
        v_switch_m_s=p.longitudinal.v_switch,
        a_max_lat_m_s2=PAPER_A_MAX_LAT_M_S2,
        j_long_max_m_s3=PAPER_J_LONG_MAX_M_S3,
        length_m=p.l,
        width_m=p.w,
    ).checked()


def commonroad_vehicle_type(vehicle: VehicleProfile) -> int:
    """The CommonRoad vehicle type (1, 2, 3) whose KS model and rectangle stand for ``vehicle`` in a CommonRoad
    scenario: ``paper`` is type 2 (the BMW 320i's rectangle, SPEC); a profile of another name has none."""
    if vehicle.name == "paper":
        return 2
    if vehicle.name in COMMONROAD_VEHICLES:
        return COMMONROAD_VEHICLES[vehicle.name]
    raise VehicleProfileError(
        f"vehicle profile {vehicle.name!r} has no CommonRoad vehicle type: a CommonRoad solution is written for "
        f"{', '.join(BUILT_IN)} only"
    )


def built_in(name: str) -> VehicleProfile:
    if name == "paper":
        return PAPER
    if name in COMMONROAD_VEHICLES:
        return commonroad_profile(name)
    raise VehicleProfileError(f"unknown vehicle profile {name!r}: the built-in ones are {', '.join(BUILT_IN)} "
                              "(or give a TOML file)")  # fmt: skip


def from_overrides(base: VehicleProfile, overrides: Mapping[str, object], name: str, source: str) -> VehicleProfile:
    """``base`` with ``overrides`` (number fields only) applied, named ``name``; unknown keys are refused."""
    unknown = sorted(set(overrides) - set(NUMBER_FIELDS))
    if unknown:
        raise VehicleProfileError(f"{source}: unknown key {unknown[0]!r} (the fields are {', '.join(NUMBER_FIELDS)})")
    return replace(base, name=name, **overrides).checked()  # type: ignore[arg-type]


def load_toml(path: Path) -> VehicleProfile:
    """A user's profile: ``base = "<built-in>"`` (default paper), optional ``name`` (default the file's stem), and
    any fields to override."""
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise VehicleProfileError(f"vehicle profile {path}: cannot read it ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise VehicleProfileError(f"vehicle profile {path}: not valid TOML ({exc})") from None
    base_name = data.pop("base", "paper")
    name = data.pop("name", path.stem)
    if not isinstance(base_name, str):
        raise VehicleProfileError(f"vehicle profile {path}: base must be the name of a built-in profile")
    if not isinstance(name, str):
        raise VehicleProfileError(f"vehicle profile {path}: name must be a string, got {name!r}")
    return from_overrides(built_in(base_name), data, name, f"vehicle profile {path}")


def resolve(spec: str | Path) -> VehicleProfile:
    """``--vehicle NAME|FILE``: a built-in name, else a TOML file's path."""
    text = str(spec)
    if text in BUILT_IN:
        return built_in(text)
    path = Path(text)
    if path.suffix == ".toml" or path.exists():
        return load_toml(path)
    return built_in(text)  # raises: an unknown name


def from_dict(data: Mapping[str, object], source: str = "manifest") -> VehicleProfile:
    """A profile as a manifest records it. A manifest written before profiles (no ``name``) is ``paper``: its
    numbers must be the paper's."""
    raw = dict(data)
    raw.pop("v_min_m_s", None)  # manifests before profiles recorded it; every profile's is V_MIN_M_S
    if "name" not in raw:
        legacy = {k: v for k, v in raw.items() if k in NUMBER_FIELDS}
        if any(float(v) != getattr(PAPER, k) for k, v in legacy.items()):  # type: ignore[arg-type]
            raise VehicleProfileError(f"{source}: a vehicle without a name must be the paper's numbers, got {legacy}")
        return PAPER
    missing = [k for k in NUMBER_FIELDS if k not in raw]
    if missing:
        raise VehicleProfileError(f"{source}: vehicle {raw['name']!r} misses {missing[0]!r}")
    unknown = sorted(set(raw) - {"name", *NUMBER_FIELDS})
    if unknown:
        raise VehicleProfileError(f"{source}: vehicle has an unknown key {unknown[0]!r}")
    return VehicleProfile(**raw).checked()  # type: ignore[arg-type]


def of_manifest(manifest: Mapping[str, Any]) -> VehicleProfile:
    """The profile a model or dataset manifest records (``paper`` when it records none)."""
    vehicle = manifest.get("vehicle")
    return PAPER if vehicle is None else from_dict(vehicle, f"manifest of {manifest.get('name', '?')}")
