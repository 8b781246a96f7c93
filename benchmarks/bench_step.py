"""Planning steps of whole drives: ``mp-rbfn drive`` on the CommonRoad scenarios the tests drive, and ``mp-rbfn demo``.

Each drive is the command itself (``mp-rbfn drive SCENARIO --json --no-figures``, which starts its own server on
loopback, the default model), run as a subprocess: the two shipped scenarios (tests/fixtures/scenarios) and the five
variants ``tests/planner/test_commonroad_drive.py`` generates from them (``variants.py``, the same flags), then both
demo scenarios (``mp-rbfn demo NAME --json FILE --no-figures``). Per run: CommonRoad's verdict (goal reached,
collision-free, solution valid), the minimum distance, the planning step's p50 / p99 (SPEC's ``step_latency_ms``) and
where a step goes (``step_phases_ms``, ``planner.timing``). ``--baseline REV`` runs every scenario with the code of git
revision REV too, in turn with this checkout's (the order flipped every round), so that the ratios are measured under
the same load.

    .venv/bin/python benchmarks/bench_step.py [--quick] [--write-docs] [--baseline REV] [--rounds N]
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np

TARGET_MS = 50.0  # issue 27: step p99 <= 50 ms in every drive (2 cores, the server on the same machine)
FIXTURES = common.REPO / "tests" / "fixtures" / "scenarios"
OVERTAKE = FIXTURES / "ZAM_Over-1_1_dynamic_1vehicle_10m-s.xml"
JUNCTION = FIXTURES / "ZAM_Tjunction-1_23_T-1.xml"
# (name, source, variants.py flags): the drives of tests/planner/test_commonroad_drive.py
DRIVES: tuple[tuple[str, Path, tuple[str, ...]], ...] = (
    ("overtake (shipped)", OVERTAKE, ()),
    ("junction (shipped)", JUNCTION, ()),
    ("overtake, obstacle at 13 m/s", OVERTAKE, ("--obstacle-speed", "13")),
    ("overtake, 10 m back, obstacle at 7 m/s", OVERTAKE, ("--shift-start", "-10", "--obstacle-speed", "7")),
    ("overtake a platoon (+ 45 m at 10 m/s)", OVERTAKE, ("--add-follower", "45:10")),
    ("junction, crossing vehicles dropped", JUNCTION, ("--drop", "1,5")),
    ("junction, traffic 25 % faster, start 3 m on", JUNCTION, ("--speed-factor", "1.25", "--shift-start", "3")),
)
DEMOS = ("overtake", "junction")
PHASES = ("service", "server", "collision", "checks_costs", "bridge", "rest", "step")


def commonroad_python() -> Path | None:
    from mp_rbfn.planner.commonroad import bridge

    try:
        return bridge.commonroad_python()
    except bridge.CommonRoadError:
        return None


def variant(python: Path, src: Path, out: Path, flags: tuple[str, ...]) -> Path:
    if not flags:
        return src
    script = common.REPO / "mp_rbfn" / "planner" / "commonroad" / "variants.py"
    subprocess.run([str(python), "-I", str(script), str(src), str(out), *flags], check=True, capture_output=True)
    return out


def run_cli(code: Path | None, args: Sequence[str]) -> subprocess.CompletedProcess[str]:
    """``mp-rbfn ARGS`` with the package of ``code`` (None: this checkout) first on the path, run from ``code``'s
    parent (``python -m`` puts the working directory before PYTHONPATH: from this checkout it would import its
    package whatever PYTHONPATH says), serving this checkout's models/ (a checkout holds no models)."""
    root = code or common.REPO
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "mp_rbfn.cli", *args, "--models-dir", str(common.MODELS_DIR)],
                          capture_output=True, text=True, env=env, cwd=root.parent)  # fmt: skip


def drive(code: Path | None, scenario: Path, max_steps: int | None, out: Path) -> dict[str, Any]:
    extra = ["--max-steps", str(max_steps)] if max_steps else []
    proc = run_cli(code, ["drive", str(scenario), "--json", "--no-figures", "--out", str(out), *extra])
    if proc.returncode not in (0, 1) or not proc.stdout.strip():
        raise RuntimeError(f"mp-rbfn drive {scenario} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    summary: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return summary


def demo(code: Path | None, name: str, steps: int | None, out: Path) -> dict[str, Any]:
    extra = ["--steps", str(steps)] if steps else []
    proc = run_cli(code, ["demo", name, "--no-figures", "--json", str(out), *extra])
    if proc.returncode not in (0, 1) or not out.exists():
        raise RuntimeError(f"mp-rbfn demo {name} failed ({proc.returncode}): {proc.stderr[-2000:]}")
    s: dict[str, Any] = json.loads(out.read_text())
    return {
        "scenario": s["scenario"], "goal_reached": s["completed"], "collision_free": not s["collision"],
        "solution_valid": None, "min_distance_m": s["min_distance_m"], "steps": s["steps"],
        "step_latency_ms": {"p50": s["total_ms_p50"], "p99": s["total_ms_p99"]}, "step_phases_ms": s.get("phases_ms"),
    }  # fmt: skip


def _verdict(s: dict[str, Any]) -> str:
    yes = {True: "yes", False: "**no**", None: "-"}
    return " / ".join(yes[s.get(k)] for k in ("goal_reached", "collision_free", "solution_valid"))


def _ms(value: Any) -> str:
    return "n/a" if value is None else common.fmt(float(value), 1)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_step.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--baseline", metavar="REV", help="also run every drive with the code of git revision REV")
    p.add_argument("--rounds", type=int, default=1, help="runs of every drive per code")
    args = p.parse_args(argv)
    python = commonroad_python()
    drives = DRIVES[:1] if args.quick else DRIVES
    max_steps, demo_steps = (8, 5) if args.quick else (None, None)
    load = [os.getloadavg()[0]]
    runs: dict[tuple[str, str], list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-step-") as tmp:
        codes: dict[str, Path | None] = {"this checkout": None}
        if args.baseline:
            codes = {common.revision(args.baseline): common.checkout(args.baseline, Path(tmp) / "baseline"), **codes}
        scenarios: list[tuple[str, Path | None]] = []
        for i, (name, src, flags) in enumerate(drives):
            if python is None:
                common.log(f"  no CommonRoad environment: {name} not driven")
                continue
            (Path(tmp) / str(i)).mkdir()
            scenarios.append((name, variant(python, src, Path(tmp) / str(i) / "scenario.xml", flags)))
        scenarios += [(f"demo {name}", None) for name in DEMOS]
        for r in range(args.rounds):
            order = list(codes) if r % 2 == 0 else list(reversed(codes))
            for i, (name, path) in enumerate(scenarios):
                for who in order:
                    if path is not None:
                        summary = drive(codes[who], path, max_steps, Path(tmp) / f"out-{i}")
                    else:
                        summary = demo(codes[who], name.split()[-1], demo_steps, Path(tmp) / f"demo-{i}-{who}.json")
                    runs.setdefault((name, who), []).append(summary)
                    common.log(f"  {name} [{who}]: {_verdict(summary)}, step p99 {summary['step_latency_ms']['p99']}")
                    load.append(os.getloadavg()[0])
    rows, phase_rows, verdicts = [], [], []
    names = list(dict.fromkeys(name for name, _ in runs))
    for name in names:
        for who in (w for w in (*codes,) if (name, w) in runs):
            for s in runs[name, who]:
                lat = s["step_latency_ms"]
                distance = "n/a" if s["min_distance_m"] is None else f"{s['min_distance_m']:.2f}"
                row = [name, who, _verdict(s), distance, s["steps"], f"{_ms(lat['p50'])} / {_ms(lat['p99'])}",
                       f"{lat['p99'] / TARGET_MS:.2f}x"]  # fmt: skip
                if args.baseline:
                    before = [b["step_latency_ms"]["p99"] for b in runs.get((name, next(iter(codes))), [])]
                    row.append(f"{lat['p99'] / float(np.median(before)):.2f}x" if before and who != next(iter(codes))
                               else "")  # fmt: skip
                rows.append(row)
                phases = s.get("step_phases_ms")
                if phases:
                    phase_rows.append([name, who, *(f"{_ms(phases[k]['p50'])} / {_ms(phases[k]['p99'])}"
                                                    for k in PHASES)])  # fmt: skip
                    if who == "this checkout":
                        whole = phases["step"]["p99"]
                        met = "met" if max(lat["p99"], whole) <= TARGET_MS else "**not met**"
                        verdicts.append(f"{name} {lat['p99']:.1f} / {whole:.1f} ms ({met})")
    head = ["drive", "code", "goal / coll.-free / valid", "min distance m", "steps", "planning step p50 / p99 ms",
            "p99 / 50 ms"] + (["p99 / before"] if args.baseline else [])  # fmt: skip
    lines = common.header(argv, args.quick, ["onnxruntime", "grpc"])
    lines += [
        f"Each drive: `mp-rbfn drive SCENARIO --json --no-figures` (its own server on loopback, the default model) on "
        f"this machine's 2 cores; demos: `mp-rbfn demo NAME --no-figures --json FILE`. 1-min load average "
        f"{min(load):.2f}-{max(load):.2f} over the runs. Verdict: CommonRoad's goal test / drivability checker / "
        "solution checker (demos: maneuver completed / no collision / -).",
        "",
        *common.table(head, rows),
        "",
        "Where a step goes (`step_phases_ms`, p50 / p99 ms; `planner.timing`: service = the request's round trip, "
        "server = the server's own time inside it, collision and checks_costs = the planner's checks and costs, "
        "bridge = the CommonRoad worker, rest = everything else, step = the whole iteration):",
        "",
        *common.table(["drive", "code", *PHASES], phase_rows),
        "",
        f"Target: step p99 <= {TARGET_MS:g} ms in every drive (planning step / whole step, this checkout): "
        + (", ".join(verdicts) if verdicts else "n/a")
        + ".",
    ]
    return common.finish(args, "bench_step", lines)


if __name__ == "__main__":
    sys.exit(main())
