"""``mp-rbfn compare SCENARIO.xml...``: MP-RBFN's planner beside CommonRoad's reactive planner (``compare.py``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

COMPARE_HELP = """\
Drive each CommonRoad scenario with MP-RBFN's sampling planner (mp-rbfn drive, over the service: mp-rbfn with the
paper's model, mp-rbfn-a0 with the a0 variant's, carrying the car's acceleration from plan to plan) and with
CommonRoad's reactive planner (commonroad-reactive-planner: quintic / quartic Frenet polynomials sampled from
the current state), with its defaults and with the tuned configuration its repository ships for the scenario's
map (ZAM_Over, ZAM_Tjunction), and evaluate every drive the same way: the planning problem's goal test,
collisions of each ego rectangle (drivability checker), the driven states written as a KS solution (BMW 320i)
and checked by valid_solution, the minimum rectangle-to-rectangle distance to the other vehicles, max / RMS
longitudinal jerk, max |a| and max lateral acceleration of the written states, time to goal, and the planning
time per call and per 0.1 s driven.

The reactive planner runs in the CommonRoad environment (scripts/setup-commonroad.sh installs it there), as a
worker process; nothing of it enters the project's environment. With neither --grpc nor --rest a server is
started on free loopback ports with --models-dir.

Prints a markdown table (with --json: one JSON object per scenario and planner, with a "planner" field:
mp-rbfn, mp-rbfn-a0, reactive, reactive-tuned) and writes <out>/compare.json and each drive's CommonRoad solution under
<out>/<scenario id>/<planner>/ (default out: runs/compare/). With --plot PNG also draws each drive's margin and
max / RMS jerk side by side and prints, per planner after the first, in how many scenarios its margin is at least
the first's (scripts/drive-variants.sh: eleven scenarios, docs/commonroad.md "The margin"). Exit 0 when every
drive was evaluated (whatever its verdict); 2 for a missing or unreadable scenario, a missing CommonRoad
environment or reactive planner.
"""


def register(sub: Any) -> None:
    from mp_rbfn.kernel.contract import REPO_MODELS_DIR
    from mp_rbfn.planner.commonroad.compare import PLANNERS

    p = sub.add_parser(
        "compare", help="drive CommonRoad scenarios with mp-rbfn and CommonRoad's reactive planner, evaluated alike",
        description=COMPARE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("scenarios", type=Path, nargs="+", metavar="SCENARIO.xml", help="CommonRoad scenarios")
    p.add_argument("--json", action="store_true", help="print one JSON object per scenario and planner")
    p.add_argument("--out", type=Path, default=Path("runs/compare"), help="output directory (default: %(default)s)")
    p.add_argument("--planners", default=",".join(PLANNERS),
                   help="which planners, comma-separated (default: %(default)s)")  # fmt: skip
    p.add_argument("--grpc", metavar="HOST:PORT", help="a running server's gRPC address")
    p.add_argument("--rest", metavar="URL", help="a running server's REST base URL")
    p.add_argument("--models-dir", type=Path, default=REPO_MODELS_DIR,
                   help="registry of the server started when no address is given (default: models/)")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop every drive after this many steps (default: the goal's time window)")  # fmt: skip
    p.add_argument("--plot", type=Path, metavar="PNG", default=None,
                   help="also draw each drive's margin and max / RMS jerk per scenario and planner, and print how "
                   "each planner's margins compare with the first's")  # fmt: skip
    p.add_argument("--commonroad-python", metavar="PYTHON", default=None,
                   help="the CommonRoad environment's interpreter (default: $MPRBFN_COMMONROAD_PYTHON, "
                   "else .venv/commonroad/bin/python)")  # fmt: skip
    p.set_defaults(handler=run_compare)


def run_compare(args: argparse.Namespace) -> int:
    from mp_rbfn.kernel.errors import SettingsError
    from mp_rbfn.planner.commonroad import compare, drive
    from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker
    from mp_rbfn.planner.commonroad.cli import _check_file

    if args.grpc and args.rest:
        raise SettingsError("give --grpc or --rest, not both")
    if args.max_steps is not None and args.max_steps < 1:
        raise SettingsError(f"--max-steps must be >= 1, got {args.max_steps}")
    planners = [p.strip() for p in args.planners.split(",") if p.strip()]
    unknown = sorted(set(planners) - set(compare.PLANNERS))
    if unknown or not planners:
        raise SettingsError(f"--planners takes some of {', '.join(compare.PLANNERS)}; got {args.planners!r}")
    for path in args.scenarios:
        _check_file(path)
    if args.plot is not None:  # before the drives, not after: a figure that cannot be written says so at once
        try:
            args.plot.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SettingsError(f"--plot {args.plot}: cannot write there ({exc.strerror})") from None
    transport = "rest" if args.rest else "grpc"
    evaluations: list[compare.Evaluation] = []
    with CommonRoadWorker(args.commonroad_python) as worker:
        server = None
        address = args.grpc or args.rest
        if address is None and set(planners) & set(compare.OUR_PLANNERS):
            from mp_rbfn.service.launch import start_server

            server = start_server(args.models_dir)
            address = server.grpc_target
            if not args.json:
                print(f"started a server on {server.http_url} (REST) and {server.grpc_target} (gRPC)")
        try:
            for path in args.scenarios:
                scenario_id = drive.load(path, worker).scenario_id
                out = args.out / scenario_id.replace(":", "_")
                found = compare.compare(path, planners, transport, address or "", out, worker,
                                        python=args.commonroad_python, max_steps=args.max_steps)  # fmt: skip
                for e in found:
                    print(json.dumps(e.as_json()) if args.json else f"{e.planner} on {e.scenario}: {e.stopped}",
                          flush=True)  # fmt: skip
                evaluations += found
        finally:
            if server is not None:
                server.stop()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = [e.as_json() for e in evaluations]
    (args.out / "compare.json").write_text(json.dumps(rows, indent=2) + "\n")
    if not args.json:
        print(compare.TABLE_HEAD)
        for e in evaluations:
            print(compare.table_row(e))
        print(f"wrote {args.out / 'compare.json'}")
    if args.plot is not None:
        from mp_rbfn.planner.commonroad.plots import margin_summary, plot_comparison

        plot_comparison(rows, args.plot)
        report = sys.stderr if args.json else sys.stdout  # --json keeps stdout to its objects
        for line in [*margin_summary(rows), f"wrote {args.plot}"]:
            print(line, file=report)
    return 0
