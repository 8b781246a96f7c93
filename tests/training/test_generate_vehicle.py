"""Generation for another vehicle profile (SPEC "Vehicle profiles"): the profile is in the dataset's identity, the
OCP and the screens use its numbers, and the paper's datasets keep the identity they had before profiles."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.vehicle import PAPER, built_in
from mp_rbfn.training.dataset.format import GenerationError, dataset_vehicle, load_dataset
from mp_rbfn.training.dataset.generate import GeneratorSettings, generate
from mp_rbfn.training.dataset.offgrid import sample_queries
from mp_rbfn.training.learning.data import Dataset

FORD = built_in("ford-escort")
# One continuous task near 8 m/s, final yaw within +-0.2 rad: a few hundred MPs in seconds.
SLICE = {"v0_range": (7.9, 8.3), "thetaf_range": (-0.2, 0.2), "fraction": 0.05}
# The settings keys of every dataset generated before profiles (their identity must not change).
LEGACY_KEYS = {f.name for f in fields(GeneratorSettings)} - {"vehicle", "variant", "accel_count"}


def test_a_ford_dataset_is_generated_within_the_fords_limits(tmp_path: Path) -> None:
    settings = GeneratorSettings.for_preset("continuous", FORD, **SLICE)  # type: ignore[arg-type]
    generate(tmp_path, settings, workers=1)
    assert dataset_vehicle(tmp_path) == FORD and Dataset.load(tmp_path).vehicle == FORD
    stored = json.loads((tmp_path / "settings.json").read_text())["settings"]["vehicle"]
    assert stored["name"] == "ford-escort" and stored["delta_max_rad"] == 0.91
    assert json.loads((tmp_path / "manifest.json").read_text())["vehicle"] == FORD.as_dict()
    data = load_dataset(tmp_path)
    assert len(data["queries"]) > 50
    v0, delta0 = data["queries"][:, 0].astype(np.float64), data["queries"][:, 1].astype(np.float64)
    # the continuous preset spreads delta0 over the Ford's own lateral limit (wheelbase 2.39268 m), not the paper's
    assert (v0**2 * np.tan(np.abs(delta0)) / FORD.wheelbase_m <= FORD.a_max_lat_m_s2 * (1 + 1e-5)).all()
    assert np.abs(data["trajectories"][..., 3]).max() <= FORD.delta_max_rad + 1e-6
    # another profile into the same directory is refused, and so is the paper's
    paper = GeneratorSettings.for_preset("continuous", PAPER, **SLICE)  # type: ignore[arg-type]
    with pytest.raises(GenerationError, match="other settings"):
        generate(tmp_path, paper, workers=1)


def test_the_paper_datasets_keep_their_identity_and_the_paper_grid_belongs_to_paper() -> None:
    for preset in ("paper", "continuous"):
        assert set(GeneratorSettings.for_preset(preset).to_json()) == LEGACY_KEYS
        assert "vehicle" in GeneratorSettings.for_preset(preset, FORD).to_json() or preset == "paper"
    legacy = GeneratorSettings.for_preset("continuous").to_json()
    assert GeneratorSettings.from_json(legacy).vehicle == PAPER
    with pytest.raises(GenerationError, match="paper grid preset belongs to the paper vehicle"):
        GeneratorSettings.for_preset("paper", FORD).validate()
    tasks = GeneratorSettings.for_preset("continuous", FORD).tasks()
    assert max(abs(t.delta0) for t in tasks) <= FORD.delta_max_rad and len(tasks) == 855


def test_off_grid_queries_are_drawn_for_the_vehicle() -> None:
    ford = sample_queries(4000, seed=5, vehicle=FORD)
    lateral = ford[:, 0] ** 2 * np.tan(np.abs(ford[:, 1])) / FORD.wheelbase_m
    assert (np.abs(ford[:, 1]) <= FORD.delta_max_rad).all() and (lateral <= FORD.a_max_lat_m_s2 + 1e-9).all()
    assert np.abs(sample_queries(4000, seed=5)[:, 1]).max() > FORD.delta_max_rad  # the paper's reach 1 rad
