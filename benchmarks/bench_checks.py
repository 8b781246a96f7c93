"""The planner's checks and costs on recorded planning steps, this checkout's against a baseline revision's.

A real server (``mp-rbfn serve``, the default model) answers the candidate requests of the demo scenarios' planners
(``mp-rbfn demo``'s ``Planner``, gRPC stream) and, with a CommonRoad environment, of ``mp-rbfn drive`` on the two
shipped scenarios; every step's candidates, scenario and time are recorded (the request as the baseline's planner
would send it: ``trim_to_road`` off, and as this checkout's sends it). Then ``costs.evaluate`` of this checkout and
of the code at ``--baseline REV`` (a subprocess with that code on its path) run on the same recorded steps, in turn,
``--rounds`` times: CPU seconds per step of each, the ratio, and whether both keep the same candidates and choose
the same one.

    .venv/bin/python benchmarks/bench_checks.py [--quick] [--write-docs] [--baseline REV] [--rounds N]
"""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np

# The recorded steps are pickled Scenarios, which carry a vehicle profile since 51622be: a baseline must know them.
# docs/benchmarks.md's figures were measured against 4aefd7c (issue 27's branch point) before vehicle profiles landed;
# the default is now the first revision with both the profiles and issue 27's checks.
DEFAULT_BASELINE = "6912a1d"
FIXTURES = common.REPO / "tests" / "fixtures" / "scenarios"
HEAD = ["steps of", "request", "steps", "candidates (median)", "before p50 ms", "before p99 ms", "after p50 ms",
        "after p99 ms", "before / after (median per step)", "same"]  # fmt: skip
DRIVES = ("ZAM_Over-1_1_dynamic_1vehicle_10m-s.xml", "ZAM_Tjunction-1_23_T-1.xml")

# Run by the subprocess of each code version: evaluate every recorded step, print CPU times and the choices.
_TIMER = """
import json, pickle, sys, time
import numpy as np
from mp_rbfn.planner.costs import evaluate
steps = pickle.load(open(sys.argv[1], "rb"))
out = {"cpu_s": [], "feasible": [], "chosen": []}
for traj, scenario, t, weights, limit in steps:
    start = time.process_time()
    ev = evaluate(traj, scenario, t, weights, limit)
    out["cpu_s"].append(time.process_time() - start)
    out["feasible"].append(int(ev.feasible.sum()))
    out["chosen"].append(traj[int(np.argmin(ev.total))].round(4).tolist() if ev.feasible.any() else None)
out["module"] = evaluate.__module__ and sys.modules[evaluate.__module__].__file__
print(json.dumps(out))
"""


def record(steps_per_demo: int, drives: bool, trim: bool) -> dict[str, list[Any]]:
    """Each scenario's recorded steps: (candidates, scenario, t, weights, residual limit) per evaluate call."""
    import mp_rbfn.planner.planner as planner_module
    from mp_rbfn.planner import demo

    recorded: list[Any] = []
    plain = planner_module.evaluate  # type: ignore[attr-defined]

    def recording(traj: np.ndarray, scenario: Any, t0: float, weights: Any, limit: float) -> Any:
        if len(traj) > 1:  # the candidates (not the kept plan's remainder)
            recorded.append((np.array(traj), scenario, t0, weights, limit))
        return plain(traj, scenario, t0, weights, limit)

    init = planner_module.Planner.__init__

    def untrimmed(self: Any, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        self.trim_to_road = trim

    out: dict[str, list[Any]] = {}
    planner_module.evaluate = recording  # type: ignore[attr-defined, assignment]
    planner_module.Planner.__init__ = untrimmed  # type: ignore[method-assign]
    try:
        with common.start_server() as server:
            for name in ("overtake", "junction"):
                recorded.clear()
                demo.run(name, "grpc", server.grpc_target, steps=steps_per_demo)
                out[f"demo {name}"] = list(recorded)
            if drives:
                from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
                from mp_rbfn.planner.commonroad.drive import drive

                with CommonRoadWorker() as worker, tempfile.TemporaryDirectory() as tmp:
                    for scenario in DRIVES:
                        recorded.clear()
                        drive(FIXTURES / scenario, "grpc", server.grpc_target, Path(tmp), worker)
                        out[f"drive {scenario.split('_')[1]}"] = list(recorded)
    finally:
        planner_module.evaluate = plain  # type: ignore[attr-defined]
        planner_module.Planner.__init__ = init  # type: ignore[method-assign]
    return out


def timed(code: Path | None, steps_file: Path) -> dict[str, Any]:
    import os

    root = code or common.REPO
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    # run from the code's parent: ``python -c`` puts the working directory first on the path
    proc = subprocess.run([sys.executable, "-c", _TIMER, str(steps_file)], capture_output=True, text=True, env=env,
                          check=True, cwd=root.parent)  # fmt: skip
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


def _commonroad() -> bool:
    from mp_rbfn.planner.commonroad import bridge

    try:
        bridge.commonroad_python()
    except bridge.CommonRoadError:
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_checks.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--baseline", metavar="REV", default=DEFAULT_BASELINE, help="the code to compare with")
    p.add_argument("--rounds", type=int, default=3, help="runs of each code over the recorded steps")
    p.add_argument("--steps", type=int, default=100, help="planning steps of each demo scenario")
    args = p.parse_args(argv)
    drives = _commonroad() and not args.quick
    steps = 5 if args.quick else args.steps
    rounds = 1 if args.quick else args.rounds
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-checks-") as tmp:
        code = common.checkout(args.baseline, Path(tmp) / "baseline")
        sets = {"whole grid": record(steps, drives, trim=False), "grid cut to the road": record(steps, drives, True)}
        for request, scenarios in sets.items():
            for name, recorded in scenarios.items():
                path = Path(tmp) / "steps.pkl"
                path.write_bytes(pickle.dumps(recorded))
                runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
                for r in range(rounds):
                    for who in ("before", "after") if r % 2 == 0 else ("after", "before"):
                        runs[who].append(timed(code if who == "before" else None, path))
                before, after = (
                    np.median([run["cpu_s"] for run in runs[w]], axis=0) * 1e3 for w in ("before", "after")
                )
                # each ran its own code (a working directory first on the path once made both this checkout's)
                assert str(runs["before"][0]["module"]).startswith(str(code)), runs["before"][0]["module"]
                assert str(runs["after"][0]["module"]).startswith(str(common.REPO)), runs["after"][0]["module"]
                same = all(runs["before"][0][k] == runs["after"][0][k] for k in ("feasible", "chosen"))
                candidates = np.median([len(s[0]) for s in recorded])
                rows.append([
                    name, request, len(recorded), f"{candidates:.0f}", common.fmt(float(np.median(before))),
                    common.fmt(float(np.percentile(before, 99))), common.fmt(float(np.median(after))),
                    common.fmt(float(np.percentile(after, 99))), f"{float(np.median(before / after)):.2f}x",
                    "yes" if same else "**no**",
                ])  # fmt: skip
                common.log(f"  {name} ({request}): {rows[-1][-2]} faster, same choices: {rows[-1][-1]}")
    lines = common.header(argv, args.quick, ["numpy"])
    lines += [
        f"`costs.evaluate` (the planner's checks and costs of one step's candidates) of `{args.baseline}` "
        f"({common.revision(args.baseline)}, before) and of this checkout (after), each in its own process on the same "
        f"recorded steps, {rounds} runs each in turn; CPU ms per step (median over the runs), p50 and p99 over the "
        "steps; *same*: both keep the same number of candidates and choose the same one at every step. Steps "
        "recorded from a real server with the planner asking for the whole grid (as before) and for the grid cut to "
        "the road (`Planner.road_ranges`, as after)" + ("; CommonRoad drives included." if drives else "."),
        "",
        *common.table(HEAD, rows),
    ]
    return common.finish(args, "bench_checks", lines)


if __name__ == "__main__":
    sys.exit(main())
