"""Generation killed mid-run (issue 13, item 7): the coordinator's local workers die with it (SIGKILL and
SIGTERM), the killed run resumes to a complete dataset, and a truncated shard is detected, reported and
recomputed to the same content."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mp_rbfn.training.dataset.format import dataset_hash
from mp_rbfn.training.dataset.generate import GeneratorSettings, generate

TINY = GeneratorSettings(v0_range=(4.0, 5.0), delta0_range=(0.0, 0.1), thetaf_range=(0.0, 0.16))
ONE_TASK = GeneratorSettings(v0_range=(4.0, 4.0), delta0_range=(0.0, 0.0), thetaf_range=(0.0, 0.16))
TINY_FLAGS = ("--v0", "4", "5", "--delta0", "0", "0.1", "--thetaf", "0", "0.16")


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (an orphan's zombie waits for a reaper, it runs nothing)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False
    return state not in ("Z", "X")


def _workers_of(parent: int) -> list[int]:
    """The pool's worker processes of ``parent`` (spawned: ``multiprocessing.spawn`` in their command line)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
            cmdline = (stat.parent / "cmdline").read_bytes()
        except (FileNotFoundError, ProcessLookupError):
            continue
        if int(fields[1]) == parent and b"spawn_main" in cmdline:
            out.append(int(stat.parent.name))
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_the_workers_die_with_a_killed_coordinator(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "mp_rbfn.cli", "generate", "--out", str(out), "--workers", "2", "--no-progress",
           *TINY_FLAGS]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while len(workers := _workers_of(proc.pid)) < 2:
            assert proc.poll() is None and time.monotonic() < deadline, "no two workers started"
            time.sleep(0.05)
        time.sleep(1.0)  # the workers are solving now (spawned, casadi imported, first task started)
        assert all(_alive(pid) for pid in workers)
        proc.send_signal(sig)
        proc.wait(timeout=30)
        deadline = time.monotonic() + 10
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [pid for pid in workers if _alive(pid)], "workers outlived the coordinator"
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in set(workers) | set(_workers_of(proc.pid)):  # this test's workers only, by their pids
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
    if sig == signal.SIGKILL:  # and the killed run resumes to a complete dataset
        summary = generate(out, TINY, workers=2)
        assert summary.tasks_done_before + summary.tasks_run == summary.tasks_total == 4
        assert summary.content_hash == dataset_hash(out)


def test_a_truncated_shard_is_reported_and_recomputed(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    out = tmp_path / "truncated"
    first = generate(out, ONE_TASK, workers=1)
    (shard,) = (out / "shards").glob("shard-*.npz")
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])  # a full disk or a crash mid-write of a non-atomic copy
    with caplog.at_level(logging.WARNING, logger="mp_rbfn.training.dataset.format"):
        again = generate(out, ONE_TASK, workers=1)
    assert f"shard {shard} is incomplete (truncated or without counts)" in caplog.text
    assert again.tasks_done_before == 0 and again.tasks_run == 1
    assert shard.read_bytes() == data and again.content_hash == first.content_hash
