"""``mp-rbfn demo {overtake,junction}``: the sampling planner closed loop against the service, with figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

DEMO_HELP = """\
Drive a scenario with the receding-horizon sampling planner (planner/), a client of the service: every
0.1 s it asks for the candidate grid around the current speed (one long-lived gRPC stream by default,
or REST), checks and scores every candidate, and executes the best one for one step.

  overtake  the paper's Fig. 5: ego at 20 m/s, an obstacle 30 m ahead in its lane at 10 m/s
  junction  a 90 degree left turn (radius 12 m) at 8 m/s

The server filters the grid (feasible_only: its feasibility classifier and the trajectories' kinematic
violations), so only candidates worth scoring travel (--all-candidates: every grid point). With neither
--grpc nor --rest it starts a server on free loopback ports with --models-dir. Prints the summary (with
the planning step's p99 against the 100 ms replanning period) and a line every 20 steps, and writes
<out-dir>/<scenario>.png (and .gif); exits 1 if the maneuver was not completed.
"""

DEFAULT_STEPS = {"overtake": 120, "junction": 100}


def register(sub: Any) -> None:
    from mp_rbfn.kernel.contract import REPO_MODELS_DIR
    from mp_rbfn.planner.commonroad import cli as commonroad_cli
    from mp_rbfn.planner.commonroad import compare_cli

    commonroad_cli.register(sub)  # mp-rbfn drive SCENARIO.xml
    compare_cli.register(sub)  # mp-rbfn compare SCENARIO.xml...: beside CommonRoad's reactive planner

    demo = sub.add_parser(
        "demo", help="run the sampling-planner demo (overtake, junction) against the service",
        description=DEMO_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    demo.add_argument("scenario", choices=sorted(DEFAULT_STEPS), help="which scenario")
    demo.add_argument("--grpc", metavar="HOST:PORT", help="a running server's gRPC address")
    demo.add_argument("--rest", metavar="URL", help="a running server's REST base URL")
    demo.add_argument("--transport", choices=("grpc", "rest"), default=None,
                      help="how to ask for candidates (default: grpc, or rest when only --rest is given)")  # fmt: skip
    demo.add_argument("--steps", type=int, default=None, help="planning steps of 0.1 s (default: 120 / 100)")
    demo.add_argument("--out-dir", type=Path, default=Path("runs/demo"),
                      help="figures go here (default: %(default)s; the shipped figures are docs/img)")  # fmt: skip
    demo.add_argument("--version", type=int, default=None, help="pin a model version (default: the server's default)")
    demo.add_argument("--model", default=None, help="the model to plan with (default: the server's default, mp-rbfn); "
                      "the planner's limits and ego rectangle are that model's vehicle profile")  # fmt: skip
    demo.add_argument("--all-candidates", action="store_true",
                      help="ask for the whole grid (no feasible_only filtering on the server)")  # fmt: skip
    demo.add_argument("--no-gif", action="store_true", help="write only the PNG")
    demo.add_argument("--no-figures", action="store_true", help="write no figure")
    demo.add_argument("--models-dir", type=Path, default=REPO_MODELS_DIR,
                      help="registry of the server started when no address is given (default: models/)")  # fmt: skip
    demo.add_argument("--commit-margin", type=float, default=0.1,
                      help="keep the plan being executed unless a new candidate is cheaper by more than this; "
                      "negative: always take the best new candidate (default: %(default)s)")  # fmt: skip
    demo.add_argument("--json", type=Path, default=None, help="also write the summary to this JSON file")
    demo.set_defaults(handler=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from mp_rbfn.kernel.errors import SettingsError
    from mp_rbfn.planner import demo

    transport = args.transport or ("rest" if args.rest and not args.grpc else "grpc")
    address = args.grpc if transport == "grpc" else args.rest
    if address is None and (args.grpc or args.rest):
        raise SettingsError(f"--transport {transport} needs --{transport} (or neither address: a server is started)")
    steps = args.steps if args.steps is not None else DEFAULT_STEPS[args.scenario]
    if steps < 1:
        raise SettingsError(f"--steps must be >= 1, got {steps}")
    margin = None if args.commit_margin < 0 else args.commit_margin
    server = None
    if address is None:
        from mp_rbfn.service.launch import start_server

        server = start_server(args.models_dir)
        address = server.grpc_target if transport == "grpc" else server.http_url
        print(f"started a server on {server.http_url} (REST) and {server.grpc_target} (gRPC)")
    try:

        def progress(step: int, total: int) -> None:
            if step % 20 == 0 or step == total:
                print(f"step {step}/{total}", flush=True)

        result = demo.run(
            args.scenario, transport, address, steps, commit_margin=margin, feasible_only=not args.all_candidates,
            version=args.version, progress=progress, model=args.model,
        )  # fmt: skip
    finally:
        if server is not None:
            server.stop()
    for line in result.summary_lines():
        print(line)
    if not args.no_figures:
        from mp_rbfn.planner import plots

        print(f"wrote {plots.plot_still(result, args.out_dir / f'{args.scenario}.png')}")
        if not args.no_gif:
            print(f"wrote {plots.plot_animation(result, args.out_dir / f'{args.scenario}.gif')}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result.summary, indent=2) + "\n")
    return 0 if result.summary["completed"] else 1
