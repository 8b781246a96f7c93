"""Dataset generation end to end on tiny slices of the grid: shards, manifest, resume, Dask."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.contract import initial_state_admissible
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.dataset.format import GenerationError, dataset_hash, load_dataset
from mp_rbfn.training.dataset.generate import GeneratorSettings, generate
from mp_rbfn.training.ocp import JIT_COMPILER

TINY = GeneratorSettings(v0_range=(4.0, 5.0), delta0_range=(0.0, 0.1), thetaf_range=(0.0, 0.16))


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run on one local worker."""
    out = tmp_path_factory.mktemp("reference")
    generate(out, TINY, workers=1)
    return out


def test_generation_writes_shards_and_an_honest_manifest(reference: Path) -> None:
    manifest = json.loads((reference / "manifest.json").read_text())
    assert manifest["complete"] is True
    counts = manifest["counts"]
    assert len(manifest["shards"]) == 4  # v0 in {4, 5} x delta0 in {0, 0.1}
    assert counts["feasible"] > 100
    assert counts["attempted"] == counts["feasible"] + counts["infeasible"]
    assert counts["candidates"] == counts["skipped"] + counts["attempted"]
    assert manifest["content_hash"] == dataset_hash(reference)
    data = load_dataset(reference)
    assert data["queries"].shape == (counts["feasible"], 5)
    assert data["trajectories"].shape == (counts["feasible"], 31, 5)
    assert data["infeasible_queries"].shape == (counts["infeasible"], 5)
    # Trajectories start at the vehicle and end at the requested pose (SPEC state order x, y, v, delta, theta).
    np.testing.assert_allclose(data["trajectories"][:, 0, [0, 1, 4]], 0.0, atol=1e-5)
    np.testing.assert_allclose(data["trajectories"][:, 0, 2], data["queries"][:, 0], atol=1e-5)
    np.testing.assert_allclose(data["trajectories"][:, -1, [0, 1, 4]], data["queries"][:, 2:], atol=1e-4)
    # No duplicated sample.
    assert np.unique(data["queries"], axis=0).shape[0] == counts["feasible"]


def test_interrupted_run_resumes_to_the_same_dataset(tmp_path: Path, reference: Path) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "generate", "--out", str(out), "--workers", "1", "--no-progress",
           "--v0", "4", "5", "--delta0", "0", "0.1", "--thetaf", "0", "0.16"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while not list((out / "shards").glob("shard-*.npz")) and time.monotonic() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    before = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("shard-*.npz")}
    assert 1 <= len(before) < 4, "the kill must land mid-run"
    summary = generate(out, TINY, workers=1)
    assert summary.tasks_done_before == len(before)
    after = {p.name: p.stat().st_mtime_ns for p in (out / "shards").glob("shard-*.npz")}
    assert all(after[name] == mtime for name, mtime in before.items()), "finished shards were recomputed"
    assert not list((out / "shards").glob(".*.tmp"))
    assert summary.content_hash == dataset_hash(reference)


def test_two_local_workers_give_the_same_dataset(tmp_path: Path, reference: Path) -> None:
    summary = generate(tmp_path, TINY, workers=2)
    assert summary.content_hash == dataset_hash(reference)


@pytest.mark.skipif(shutil.which(JIT_COMPILER) is None, reason=f"no {JIT_COMPILER}: --jit needs a C compiler")
def test_a_jit_compiled_worker_gives_the_same_dataset(tmp_path: Path, reference: Path) -> None:
    """``mp-rbfn generate --jit``: the worker compiles its OCP (~17 s) and writes the very same dataset, so the
    content hash (the dataset's identity) does not depend on it."""
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "generate", "--out", str(tmp_path), "--workers", "1", "--no-progress",
           "--jit", "--v0", "4", "5", "--delta0", "0", "0.1", "--thetaf", "0", "0.16"]  # fmt: skip
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, timeout=600)
    assert dataset_hash(tmp_path) == dataset_hash(reference)
    assert (
        json.loads((tmp_path / "manifest.json").read_text())["settings"]
        == json.loads((reference / "manifest.json").read_text())["settings"]
    )


def test_jit_without_a_c_compiler_is_refused_before_any_worker_starts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(GenerationError, match=r"system C compiler.*leave --jit out"):
        generate(tmp_path / "out", TINY, workers=1, jit=True)
    assert not (tmp_path / "out").exists()


def test_dask_local_cluster_gives_the_same_dataset(tmp_path: Path, reference: Path) -> None:
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        summary = generate(tmp_path, TINY, scheduler=cluster.scheduler_address)
    assert summary.content_hash == dataset_hash(reference)


def test_a_second_run_on_the_same_directory_is_refused(tmp_path: Path) -> None:
    import fcntl

    with open(tmp_path / ".lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(GenerationError, match="another mp-rbfn generate"):
            generate(tmp_path, TINY, workers=1)


def test_a_directory_of_other_settings_is_refused(reference: Path) -> None:
    other = GeneratorSettings(v0_range=(4.0, 4.0))
    with pytest.raises(GenerationError, match="other settings"):
        generate(reference, other, workers=1)


@pytest.mark.parametrize(
    "settings, message",
    [
        (GeneratorSettings(v0_range=(-1.0, 3.0)), "v0_range"),
        (GeneratorSettings(v0_range=(5.0, 3.0)), "LO <= HI"),
        (GeneratorSettings(fraction=0.0), "fraction"),
        (GeneratorSettings(thetaf_range=(float("nan"), 1.0)), "finite"),
    ],
)
def test_bad_settings_get_a_clear_error(tmp_path: Path, settings: GeneratorSettings, message: str) -> None:
    with pytest.raises(GenerationError, match=message):
        generate(tmp_path, settings, workers=1)


def test_fraction_keeps_every_speed_and_spreads_delta0() -> None:
    full = GeneratorSettings().tasks()
    part = GeneratorSettings(fraction=0.2, seed=3).tasks()
    assert len(full) == 29 * 21
    assert {t.name for t in part} <= {t.name for t in full}
    assert {t.v0 for t in part} == {t.v0 for t in full}  # stratified: no speed is lost
    assert all(initial_state_admissible(t.v0, t.delta0, vehicle=PAPER) for t in part)
    low = sorted(t.delta0 for t in part if t.v0 == 0.0)  # 21 admissible values -> 4 evenly spaced picks
    assert len(low) == 4 and low[0] < -0.4 and low[-1] > 0.4 and min(np.diff(low)) >= 0.4
    assert [t.name for t in GeneratorSettings(fraction=0.2, seed=3).tasks()] == [t.name for t in part]
    assert [t.name for t in GeneratorSettings(fraction=0.2, seed=4).tasks()] != [t.name for t in part]


def test_max_count_stops_early(tmp_path: Path) -> None:
    summary = generate(tmp_path, TINY, workers=1, max_count=1)
    # Tasks already handed to the pool (two per worker) finish; no new ones start.
    assert 1 <= summary.tasks_run <= 2 < summary.tasks_total and summary.counts.feasible >= 1
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["complete"] is False and manifest["max_count"] == 1
