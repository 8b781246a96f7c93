"""A dataset directory is tied to the settings, the shard format and the CasADi build that made it: reopening it
with any of them different is refused, so shards of two solver builds are never mixed."""

from __future__ import annotations

import json
from pathlib import Path

import casadi
import pytest

from mp_rbfn.training.dataset.format import SETTINGS_FILE
from mp_rbfn.training.dataset.generate import GenerationError, GeneratorSettings, prepare_out_dir


def test_a_directory_of_another_casadi_build_is_refused(tmp_path: Path) -> None:
    settings = GeneratorSettings(v0_range=(4.0, 4.0))
    assert prepare_out_dir(tmp_path, settings) == set()
    recorded = json.loads((tmp_path / SETTINGS_FILE).read_text())
    assert recorded["casadi"] == casadi.__version__ and "format_version" in recorded
    assert prepare_out_dir(tmp_path, settings) == set()  # the same build reopens it
    for key, value in [("casadi", "0.0.1-other-build"), ("format_version", -1)]:
        (tmp_path / SETTINGS_FILE).write_text(json.dumps({**recorded, key: value}))
        with pytest.raises(GenerationError, match="generated with other settings"):
            prepare_out_dir(tmp_path, settings)
    (tmp_path / SETTINGS_FILE).write_text("{broken")
    with pytest.raises(GenerationError, match="corrupt"):
        prepare_out_dir(tmp_path, settings)
