"""Vehicle profiles (SPEC "Vehicle profiles"): the built-in ones, users' TOML files, manifests, refusals."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from mp_rbfn.kernel.vehicle import (
    BUILT_IN,
    NUMBER_FIELDS,
    PAPER,
    VehicleProfileError,
    built_in,
    commonroad_vehicle_type,
    from_dict,
    load_toml,
    of_manifest,
    resolve,
)


def test_paper_is_the_spec_vehicle() -> None:
    assert (PAPER.wheelbase_m, PAPER.delta_max_rad, PAPER.v_delta_max_rad_s, PAPER.v_max_m_s) == (2.6, 1.0, 0.4, 28.0)
    assert (PAPER.a_max_long_m_s2, PAPER.a_min_m_s2, PAPER.v_switch_m_s) == (11.5, -11.5, 7.4)
    assert (PAPER.a_max_lat_m_s2, PAPER.j_long_max_m_s3, PAPER.length_m, PAPER.width_m) == (4.9, 10.0, 4.508, 1.61)


def test_the_commonroad_vehicles_follow_the_spec_mapping() -> None:
    ford = built_in("ford-escort")
    assert ford.wheelbase_m == 2.39268 and ford.delta_max_rad == 0.91 and ford.v_delta_max_rad_s == 0.4
    assert ford.v_switch_m_s == 4.755 and ford.v_max_m_s == 28.0 and (ford.length_m, ford.width_m) == (4.298, 1.674)
    for name in ("ford-escort", "bmw-320i", "vw-vanagon"):
        p = built_in(name)
        assert p.name == name and p.a_max_lat_m_s2 == 4.9 and p.j_long_max_m_s3 == 10.0  # CommonRoad has neither
        assert p.a_min_m_s2 == -p.a_max_long_m_s2 and p.v_max_m_s <= 28.0
    assert built_in("bmw-320i").delta_max_rad == 1.066 and built_in("vw-vanagon").width_m == 1.844
    assert [commonroad_vehicle_type(built_in(n)) for n in BUILT_IN] == [2, 1, 2, 3]


def test_a_toml_profile_overrides_its_base(tmp_path: Path) -> None:
    path = tmp_path / "my-car.toml"
    path.write_text('base = "ford-escort"\nwheelbase_m = 2.45\ndelta_max_rad = 0.6\n')
    car = resolve(path)
    assert car.name == "my-car" and car.wheelbase_m == 2.45 and car.delta_max_rad == 0.6
    assert car.v_switch_m_s == 4.755  # the rest is the base's
    path.write_text('name = "van"\nv_max_m_s = 20\n')  # base defaults to paper; integers are numbers
    van = load_toml(path)
    assert van.name == "van" and van.v_max_m_s == 20.0 and isinstance(van.v_max_m_s, float) and van.wheelbase_m == 2.6
    with pytest.raises(VehicleProfileError, match="no CommonRoad vehicle type"):
        commonroad_vehicle_type(van)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("wheelbase_m = 0", "wheelbase_m = 0 must be > 0"),
        ("delta_max_rad = 1.6", "delta_max_rad = 1.6 must lie in \\(0, pi/2\\)"),
        ("v_max_m_s = 30", "v_max_m_s = 30 must lie in \\(0, 28"),
        ("a_min_m_s2 = 2", "a_min_m_s2 = 2 must be < 0"),
        ("width_m = nan", "width_m is nan \\(must be finite\\)"),
        ("j_long_max_m_s3 = inf", "j_long_max_m_s3 is inf"),
        ('length_m = "long"', "length_m must be a number"),
        ("wheel_base = 2.5", "unknown key 'wheel_base'"),
        ('base = "tesla"', "unknown vehicle profile 'tesla'"),
        ("wheelbase_m = ", "not valid TOML"),
    ],
)
def test_a_bad_profile_is_refused_with_the_field_named(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text + "\n")
    with pytest.raises(VehicleProfileError, match=message):
        resolve(path)


def test_unknown_names_and_missing_files_are_refused(tmp_path: Path) -> None:
    with pytest.raises(VehicleProfileError, match=r"unknown vehicle profile 'ford'.*paper, ford-escort"):
        resolve("ford")
    with pytest.raises(VehicleProfileError, match="cannot read it"):
        resolve(tmp_path / "missing.toml")


def test_a_manifest_round_trip_and_manifests_from_before_profiles() -> None:
    ford = built_in("ford-escort")
    assert from_dict(json.loads(json.dumps(ford.as_dict()))) == ford
    legacy = {k: getattr(PAPER, k) for k in NUMBER_FIELDS if k not in ("length_m", "width_m")} | {"v_min_m_s": 0.0}
    assert from_dict(legacy) == PAPER and of_manifest({}) == PAPER and of_manifest({"vehicle": {}}) == PAPER
    with pytest.raises(VehicleProfileError, match="without a name must be the paper's"):
        from_dict({"wheelbase_m": 3.0})
    incomplete = ford.as_dict()
    del incomplete["width_m"]
    with pytest.raises(VehicleProfileError, match="misses 'width_m'"):
        from_dict(incomplete)
    assert ford.same_vehicle(dataclasses.replace(ford, name="other")) and not ford.same_vehicle(PAPER)


def test_the_vehicles_command_lists_the_profiles_and_refuses_a_bad_one(tmp_path: Path) -> None:
    run = [sys.executable, "-m", "mp_rbfn.cli"]
    listed = subprocess.run([*run, "vehicles", "--json"], capture_output=True, text=True, check=True)
    profiles = {p["name"]: p for p in json.loads(listed.stdout)}
    assert list(profiles) == list(BUILT_IN) and profiles["ford-escort"]["delta_max_rad"] == 0.91
    table = subprocess.run([*run, "vehicles"], capture_output=True, text=True, check=True).stdout
    assert "ford-escort" in table and "2.39268" in table and "v_switch_m_s" in table
    bad = tmp_path / "bad.toml"
    bad.write_text('base = "paper"\ndelta_max_rad = -1\n')
    out = tmp_path / "data"
    refused = subprocess.run([*run, "generate", "--vehicle", str(bad), "--out", str(out)], capture_output=True,
                             text=True)  # fmt: skip
    assert refused.returncode == 2 and "delta_max_rad = -1" in refused.stderr and not out.exists()
