"""``mp-rbfn solve`` and ``mp-rbfn generate`` as a user runs them: real processes, real files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest


def mp_rbfn(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "mp_rbfn.cli", *args], capture_output=True, text=True, timeout=300)


def test_help_explains_every_subcommand() -> None:
    for cmd in ([], ["solve"], ["generate"]):
        out = mp_rbfn(*cmd, "--help")
        assert out.returncode == 0
    assert "V0 DELTA0 XF YF THETAF" in mp_rbfn("solve", "--help").stdout
    assert "resume" in mp_rbfn("generate", "--help").stdout


def test_solve_one_query_prints_the_trajectory_as_json() -> None:
    out = mp_rbfn("solve", "10", "0", "30", "0", "0", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    assert report["feasible"] is True
    traj = np.array(report["trajectory"])
    assert traj.shape == (31, 5)
    np.testing.assert_allclose(traj[:, 2], 10.0, atol=1e-6)  # v column
    # the table's other columns and the npz's name for the time (issue 26: dropped, and solve_time_ms)
    assert all(len(report[k]) == 31 for k in ("a", "j_long", "v_delta")) and report["j_long"][-1] == 0.0
    assert report["solve_time_s"] > 0 and "solve_time_ms" not in report


def test_solve_reports_an_unreachable_query_as_infeasible() -> None:
    out = mp_rbfn("solve", "28", "0", "3", "0", "0")
    assert out.returncode == 1
    assert "feasible=False" in out.stdout and "INFEASIBLE" in out.stderr


def test_solve_answers_an_end_pose_beyond_r_max_without_a_solve(tmp_path: Path) -> None:
    """Issue 26 (beyond its list): fatrop did not return from xf = 1e10 (the command hung); beyond r_max(v0) no
    trajectory exists, and the command says so at once, as JSON too (valid JSON: no NaN)."""
    out = mp_rbfn("solve", "10", "0", "1e10", "0", "0")
    assert out.returncode == 1 and "beyond r_max(v0) = 65.0 m" in out.stderr and "no solve was run" in out.stderr
    out = mp_rbfn("solve", "10", "0", "1e10", "0", "0", "--json")
    report = json.loads(out.stdout)
    assert out.returncode == 1 and report["feasible"] is False and report["status"] == "UNREACHABLE"
    assert report["constraint_violation"] is None and report["trajectory"] is None
    src = tmp_path / "q.csv"
    src.write_text("10 0 1e10 0 0\n10 0 30 0 0\n")
    out = mp_rbfn("solve", "--queries", str(src), "--out", str(tmp_path / "r.npz"), "--workers", "1")
    assert out.returncode == 0, out.stderr
    with np.load(tmp_path / "r.npz") as data:
        assert data["feasible"].tolist() == [False, True] and data["status"][0] == "UNREACHABLE"


@pytest.mark.parametrize("suffix", [".npy", ".csv"])
def test_solve_a_file_on_two_workers(tmp_path: Path, suffix: str) -> None:
    queries = np.array([[10, 0, 30, 0, 0], [28, 0, 3, 0, 0], [8, 0.1, 21, 5, 0.64], [5, -0.2, 15, -3, -0.64]], float)
    src = tmp_path / f"q{suffix}"
    if suffix == ".npy":
        np.save(src, queries)
    else:
        src.write_text("v0,delta0,xf,yf,thetaf\n" + "\n".join(",".join(map(str, q)) for q in queries) + "\n")
    out_file = tmp_path / "result.npz"
    out = mp_rbfn("solve", "--queries", str(src), "--out", str(out_file), "--workers", "2")
    assert out.returncode == 0, out.stderr
    assert "solve: 4/4 queries" in out.stdout  # no terminal: progress lines (a log showed nothing until the end)
    with np.load(out_file) as data:
        np.testing.assert_allclose(data["queries"], queries)
        assert data["feasible"].tolist() == [True, False, True, True]
        assert data["trajectories"].shape == (4, 31, 5) and data["trajectories"].dtype == np.float32
        assert np.isnan(data["trajectories"][1]).all() and np.isfinite(data["trajectories"][[0, 2, 3]]).all()
        np.testing.assert_allclose(data["trajectories"][:, -1, [0, 1, 4]][data["feasible"]], queries[[0, 2, 3], 2:],
                                   atol=1e-4)  # fmt: skip


@pytest.mark.parametrize(
    "content, message",
    [
        ("1,2,3\n", "3 values, expected 5"),
        ("10,0,30,0,abc\n", "not numeric"),
        ("10,0,30,nan,0\n", "yf is nan"),
        ("-1,0,30,0,0\n", "v0 = -1.0 m/s is negative"),
        ("10,1.5,30,0,0\n", "steering limit"),
        ("29,0,30,0,0\n", "exceeds v_max = 28.0 m/s"),
        ("", "no queries"),
    ],
)
def test_bad_query_files_get_a_clear_error(tmp_path: Path, content: str, message: str) -> None:
    src = tmp_path / "bad.csv"
    src.write_text(content)
    out = mp_rbfn("solve", "--queries", str(src), "--out", str(tmp_path / "r.npz"))
    assert out.returncode == 2
    assert message in out.stderr
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["solve", "1", "2"], "a query is 5 numbers"),
        (["solve", "nan", "0", "30", "0", "0"], "v0 is nan"),
        (["solve", "-3", "0", "30", "0", "0"], "negative"),
        (["solve", "--queries", "missing.npy", "--out", "x.npz"], "no such file"),
        (["generate", "--out", "x", "--v0", "-2", "3"], "v0_range"),
        (["generate", "--out", "x", "--fraction", "1.5"], "fraction"),
        (["generate", "--out", "x", "--v0", "5.5", "5.7"], "no grid values of v0"),
        (["solve", "10", "0", "30", "0", "0", "--queries", "q.npy"], "not both"),
    ],
)
def test_bad_arguments_get_a_clear_error(tmp_path: Path, args: list[str], message: str) -> None:
    out = subprocess.run([sys.executable, "-m", "mp_rbfn.cli", *args], capture_output=True, text=True, cwd=tmp_path,
                         timeout=120)  # fmt: skip
    assert out.returncode == 2
    assert message in out.stderr


def test_unknown_option_is_refused() -> None:
    out = mp_rbfn("generate", "--out", "x", "--colour", "blue")
    assert out.returncode == 2 and "unrecognized arguments: --colour" in out.stderr


def test_generate_runs_a_small_slice_and_prints_a_summary(tmp_path: Path) -> None:
    out = mp_rbfn("generate", "--out", str(tmp_path / "d"), "--v0", "3", "3", "--delta0", "0", "0",
                  "--thetaf", "0", "0", "--workers", "1", "--no-progress")  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert "feasible:" in out.stdout and "content hash" in out.stdout
    manifest = json.loads((tmp_path / "d" / "manifest.json").read_text())
    assert manifest["counts"]["feasible"] > 0


def test_generate_logs_a_true_rate_without_a_terminal(tmp_path: Path) -> None:
    """Piped (a log, compose, CI), the progress lines' MP/s is this run's feasible MPs over its time (issue 26: the
    rate divided by tqdm's elapsed, 0 with the bar off, and every log said ~1.7e12 MP/s)."""
    out = mp_rbfn("generate", "--out", str(tmp_path / "d"), "--v0", "3", "4", "--delta0", "0", "0",
                  "--thetaf", "0", "0", "--workers", "1")  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("generate: ")]
    assert lines[0].endswith("starting") and lines[-1].startswith("generate: 2/2 tasks")
    rate = float(lines[-1].split(", ")[-1].removesuffix(" MP/s"))
    feasible = json.loads((tmp_path / "d" / "manifest.json").read_text())["counts"]["feasible"]
    wall = float(next(ln for ln in out.stdout.splitlines() if ln.startswith("this run:")).split()[2])
    assert 0.5 < rate / (feasible / wall) < 2.0, (rate, feasible, wall)


def test_log_progress_lines_come_every_5_percent_and_every_minute() -> None:
    from mp_rbfn.training.cli import LogProgress

    log = LogProgress(100)
    assert log.due(0, 0.0) and not log.due(3, 10.0) and log.due(5, 11.0)  # the start, then each 5 %
    assert not log.due(6, 30.0) and log.due(7, 80.0)  # within a bucket: once a minute while work finishes
    assert not log.due(7, 200.0) and log.due(100, 201.0)  # nothing new: no line; the end: always


def test_unreadable_query_files_get_a_clear_error(tmp_path: Path) -> None:
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((0, 5)))
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    for src, message in ((empty, "empty"), (binary, "not a text CSV")):
        out = mp_rbfn("solve", "--queries", str(src), "--out", str(tmp_path / "r.npz"))
        assert out.returncode == 2 and message in out.stderr, out.stderr


def test_an_output_path_that_is_a_file_gets_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    out = mp_rbfn("generate", "--out", str(blocker), "--v0", "3", "3", "--delta0", "0", "0")
    assert out.returncode == 2 and "error:" in out.stderr and "Traceback" not in out.stderr


def test_testset_add_accelerations_re_solves_the_stored_queries(tmp_path: Path) -> None:
    fixture = dict(np.load(Path(__file__).parents[1] / "fixtures" / "offgrid-ford-escort.npz"))
    assert "accelerations" in fixture  # the shipped fixtures hold the OCP's a(t)
    old = {k: v for k, v in fixture.items() if k != "accelerations"}
    old["queries"], old["trajectories"] = fixture["queries"][:3], fixture["trajectories"][:3]
    path = tmp_path / "old.npz"
    np.savez(path, **old)  # a test set made before they kept a(t)
    done = mp_rbfn("testset", "--out", str(path), "--add-accelerations")
    assert done.returncode == 0 and "a(t) of 3 feasible queries added" in done.stdout, done.stderr
    with np.load(path) as got:
        np.testing.assert_allclose(got["accelerations"], fixture["accelerations"][:3], atol=1e-3)  # the same OCP
        np.testing.assert_array_equal(got["trajectories"], old["trajectories"])  # nothing else changes
        assert got["accelerations"].shape == (3, 31) and np.all(np.abs(got["accelerations"][:, -1]) < 1e-6)
    again = mp_rbfn("testset", "--out", str(path), "--add-accelerations")
    assert again.returncode == 0 and "already holds accelerations" in again.stdout
