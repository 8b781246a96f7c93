"""``mp-rbfn drive SCENARIO.xml``: drive a CommonRoad planning problem through the service (SPEC, "Command line")."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

DRIVE_HELP = """\
Drive a CommonRoad scenario's planning problem with the receding-horizon sampling planner over the service.

The scenario and its (first) planning problem are read with commonroad-io; the reference path follows the
route through the lanelet network to the goal region; the other vehicles move as the scenario's trajectories
say. Every time step of the scenario the planner asks the service for the candidate grid at the ego's
current (v0, delta0) (one long-lived gRPC stream, or REST), checks and scores the candidates, and the ego
(CommonRoad's kinematic single-track model, BMW 320i) tracks the best one for one step, until the planning
problem's goal test passes or its time window ends. Then CommonRoad checks the drive: collisions with the
drivability checker, the goal with the planning problem's goal test, and the driven trajectory written as a
CommonRoad solution (KS model) with the solution / feasibility checker.

CommonRoad runs in its own environment (scripts/setup-commonroad.sh; docs/commonroad.md). With neither
--grpc nor --rest a server is started on free loopback ports with --models-dir.

Writes <out>/solution_*.xml, <out>/drive.json, <out>/<scenario>.png and .gif (default out:
runs/drive/<scenario id>/). Prints a summary, or with --json only the SPEC object. Exit 0 only when the goal
is reached, nothing is hit and the written solution is valid; 1 otherwise; 2 for a missing or unreadable
scenario file or a missing CommonRoad environment.
"""


def register(sub: Any) -> None:
    from mp_rbfn.kernel.contract import REPO_MODELS_DIR

    p = sub.add_parser(
        "drive", help="drive a CommonRoad scenario's planning problem through the service",
        description=DRIVE_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    p.add_argument("scenario", type=Path, metavar="SCENARIO.xml", help="a CommonRoad scenario with a planning problem")
    p.add_argument("--out", type=Path, default=None, help="output directory (default: runs/drive/<scenario id>/)")
    p.add_argument("--json", action="store_true", help="print only the SPEC summary object")
    p.add_argument("--grpc", metavar="HOST:PORT", help="a running server's gRPC address")
    p.add_argument("--rest", metavar="URL", help="a running server's REST base URL")
    p.add_argument("--models-dir", type=Path, default=REPO_MODELS_DIR,
                   help="registry of the server started when no address is given (default: models/)")  # fmt: skip
    p.add_argument("--model", default=None,
                   help="the model to plan with (default: the server's default, mp-rbfn); the ego is the CommonRoad "
                   "vehicle of its profile (mp-rbfn-ford-escort: a Ford Escort, KS1 solution)")  # fmt: skip
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many steps (default: the goal's time window)")  # fmt: skip
    p.add_argument("--no-figures", action="store_true", help="write no PNG / GIF")
    p.add_argument("--no-gif", action="store_true", help="write only the PNG")
    p.add_argument("--commonroad-python", metavar="PYTHON", default=None,
                   help="the CommonRoad environment's interpreter (default: $MPRBFN_COMMONROAD_PYTHON, "
                   "else .venv/commonroad/bin/python)")  # fmt: skip
    p.set_defaults(handler=run_drive)


def _check_file(path: Path) -> None:
    from mp_rbfn.planner.commonroad.bridge import CommonRoadError

    if not path.exists():
        raise CommonRoadError(f"no such scenario file: {path}")
    if not path.is_file():
        raise CommonRoadError(f"not a file: {path}")
    with path.open("rb") as f:
        head = f.read(4096).lstrip()
    if not head.startswith(b"<") or b"commonRoad" not in head:
        raise CommonRoadError(f"{path} is not a CommonRoad scenario (XML with a <commonRoad> root)")


def run_drive(args: argparse.Namespace) -> int:
    from mp_rbfn.kernel.errors import SettingsError
    from mp_rbfn.planner.commonroad.bridge import CommonRoadWorker

    if args.grpc and args.rest:
        raise SettingsError("give --grpc or --rest, not both")
    if args.max_steps is not None and args.max_steps < 1:
        raise SettingsError(f"--max-steps must be >= 1, got {args.max_steps}")
    _check_file(args.scenario)
    transport = "rest" if args.rest else "grpc"
    with CommonRoadWorker(args.commonroad_python) as worker:
        from mp_rbfn.planner.commonroad import drive

        problem_id = drive.load(args.scenario, worker).scenario_id  # fails fast on an unreadable scenario
        out = args.out or Path("runs") / "drive" / problem_id.replace(":", "_")
        server = None
        address = args.grpc or args.rest
        if address is None:
            from mp_rbfn.service.launch import start_server

            server = start_server(args.models_dir)
            address = server.grpc_target
            if not args.json:
                print(f"started a server on {server.http_url} (REST) and {server.grpc_target} (gRPC)")
        report = DriveProgress(problem_id)
        try:
            result = drive.drive(
                args.scenario,
                transport,
                address,
                out,
                worker,
                max_steps=args.max_steps,
                progress=report,
                model=args.model,
            )
        finally:
            if server is not None:
                server.stop()
    out.mkdir(parents=True, exist_ok=True)
    (out / "drive.json").write_text(json.dumps(_finite(result.details()), indent=2) + "\n")
    written = [out / "drive.json"]
    if not args.no_figures:
        from mp_rbfn.planner.commonroad import plots

        name = problem_id.replace(":", "_")
        report.say("drawing the figures (PNG" + ("" if args.no_gif else " and GIF") + ")")
        written.append(plots.plot_still(result, out / f"{name}.png"))
        if not args.no_gif:
            written.append(plots.plot_animation(result, out / f"{name}.gif"))
    if args.json:
        print(json.dumps(_finite(result.spec_summary())))
    else:
        for line in result.summary_lines():
            print(line)
        for path in written:
            print(f"wrote {path}")
    return 0 if result.ok else 1


class DriveProgress:
    """Progress of a drive on stderr (stdout stays the summary, or the --json object alone): a line every ~10 % of
    the steps or every 5 s, whichever comes first, and one per phase (a drive used to print nothing for ~50 s)."""

    def __init__(self, scenario: str, every_s: float = 5.0) -> None:
        self.scenario, self.every_s = scenario, every_s
        self.started = time.monotonic()
        self._last_line, self._last_step = self.started, 0

    def say(self, text: str) -> None:
        print(f"drive {self.scenario}: {text} ({time.monotonic() - self.started:.0f} s)", file=sys.stderr, flush=True)
        self._last_line = time.monotonic()

    def __call__(self, phase: str, step: int, steps: int, speed_m_s: float) -> None:
        if phase == "check":
            self.say(f"{step} steps driven; CommonRoad checks collisions, the goal and the solution")
            return
        tenth = max(1, steps // 10)
        if step == 1 or step // tenth != self._last_step // tenth or time.monotonic() - self._last_line >= self.every_s:
            self.say(f"step {step} of at most {steps}, v = {speed_m_s:.1f} m/s")
        self._last_step = step


def _finite(obj: Any) -> Any:
    """NaN / inf as null (JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj
