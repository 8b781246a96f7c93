"""``mp-rbfn serve`` and ``mp-rbfn predict`` (no torch, no casadi: these run on a serve-only install)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.service.settings import ServeSettings


class ServerUnreachableError(MpRbfnError):
    """No server answered at the address (not running, wrong port)."""


SERVE_HELP = """\
Serve every version of every model in the models directory over REST and gRPC: a request that pins a
version gets it (loaded on demand; the --max-loaded-versions most recently pinned stay loaded); an unpinned
request gets the model's default, its promoted version (mp-rbfn promote), or its newest when nothing was
ever promoted. New versions published while the server runs are loaded
in the background (publishing never changes the default); a promotion takes effect within one poll.
Every flag can also be set by an environment variable MPRBFN_<FLAG>
(e.g. MPRBFN_HTTP_PORT=8080); flags win. SIGTERM drains in-flight requests and exits 0.

REST:  POST /v1/trajectories, POST /v1/trajectories/grid, GET /v1/models, /v2/... (Open
       Inference Protocol), GET /metrics, GET /docs
gRPC:  mprbfn.v1.MotionPrimitives, inference.GRPCInferenceService, grpc.health.v1.Health, reflection
"""

PREDICT_HELP = """\
Ask a running server for trajectories: one query on the command line (prints a table), or a file
of queries (.npy or .csv, [N, 5]; [N, 6] for a model of the a0 variant) written to an .npz with queries,
trajectories, in_domain, p_feasible and kinematic_violation (and accelerations with --accelerations).
A model of the a0 variant (e.g. --model mp-rbfn-a0) takes six numbers: V0 DELTA0 A0 XF YF THETAF.
"""

PROMOTE_HELP = """\
Make VERSION the default of model NAME: what requests that pin no version get (SPEC "Version policy").
Publishing never changes the default; this does, atomically (NAME/default.json, rewritten in one rename;
a running server switches within its poll interval and logs it). A version whose held-out metrics
(manifest metrics.test: position, velocity and heading errors; for a feasibility classifier its
acceptance and rejection rates) are worse than the current default's is refused unless --force.

Roll back by promoting the earlier version (its number is in GET /v1/models/NAME under default.previous):
  mp-rbfn promote mp-rbfn 1 --force
"""


def register(sub: Any) -> None:
    serve = sub.add_parser(
        "serve", help="serve the models over REST and gRPC", description=SERVE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    for name, field in ServeSettings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        default = field.default
        helptext = f"{field.description} (default: {default}; env MPRBFN_{name.upper()})"
        if field.annotation is bool:
            serve.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=helptext)
        else:
            kind = Path if name == "models_dir" else (type(default) if default is not None else str)
            serve.add_argument(flag, dest=name, type=kind, default=None, metavar=name.upper(), help=helptext)
    serve.set_defaults(handler=run_serve)

    predict = sub.add_parser(
        "predict", help="query a running server", description=PREDICT_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    predict.add_argument(
        "query",
        nargs="*",
        type=float,
        metavar="Q",
        help="V0 DELTA0 XF YF THETAF (a0 variant: V0 DELTA0 A0 XF YF THETAF)",
    )
    predict.add_argument("--queries", type=Path, help="a .npy or .csv file of shape [N, 5] (a0 variant: [N, 6])")
    predict.add_argument("--out", type=Path, help="the .npz to write for --queries")
    predict.add_argument("--url", default="http://localhost:8000", help="REST base URL (default: %(default)s)")
    predict.add_argument("--model", default=None, help="model name (default: the server's default)")
    predict.add_argument(
        "--version", type=int, default=None, help="pin a version (default: the model's default, promoted or newest)"
    )
    predict.add_argument("--json", action="store_true", help="print the single query's answer as JSON")
    predict.add_argument(
        "--accelerations", action="store_true",
        help="also the model's accelerations a(t) [m/s^2]: a column of the table, a key of --json, an array of --out",
    )  # fmt: skip
    predict.add_argument(
        "--token-file", type=Path, default=None,
        help="a file holding the server's bearer token (default: the environment's MPRBFN_AUTH_TOKEN, if set)",
    )  # fmt: skip
    predict.add_argument("--root-cert", type=Path, default=None, help="PEM CA certificate to trust for an https URL")
    predict.set_defaults(handler=run_predict)

    promote = sub.add_parser(
        "promote", help="make a published version the default of its model", description=PROMOTE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    promote.add_argument("name", help="the model, e.g. mp-rbfn")
    promote.add_argument("version", type=int, help="the version to make the default")
    promote.add_argument(
        "--models-dir", type=Path, default=None, help="the registry (default: the repository's models/)"
    )
    promote.add_argument("--force", action="store_true", help="promote even if its held-out metrics are worse")
    promote.add_argument("--note", default="", help="why (recorded in default.json)")
    promote.set_defaults(handler=run_promote)


def run_promote(args: argparse.Namespace) -> int:
    import logging

    from mp_rbfn.kernel.contract import REPO_MODELS_DIR
    from mp_rbfn.service.registry import Registry, promote

    root = args.models_dir or REPO_MODELS_DIR
    before = Registry(root).default(args.name) if Registry(root).versions(args.name) else None
    result = promote(root, args.name, args.version, force=args.force, note=args.note)
    logging.getLogger("mp_rbfn.promote").info(
        "promoted %s version %d in %s (was %s)%s", args.name, result.version, root,
        f"version {before.version} ({before.why})" if before else "none", " with --force" if args.force else "",
    )  # fmt: skip
    print(f"{args.name}: default is now version {result.version} (was {before.version if before else 'none'})")
    return 0


def run_serve(args: argparse.Namespace) -> int:
    from mp_rbfn.service import server

    fields = ServeSettings.model_fields
    settings = ServeSettings.load(**{name: getattr(args, name) for name in fields})
    return server.main(settings)


def _client_token(token_file: Path | None) -> str | None:
    """The bearer token a client sends: the file's first line, else MPRBFN_AUTH_TOKEN, else none."""
    import os

    if token_file is not None:
        lines = token_file.read_text().splitlines()
        return lines[0].strip() if lines else None
    return os.environ.get("MPRBFN_AUTH_TOKEN") or None


def run_predict(args: argparse.Namespace) -> int:
    import logging

    import httpx
    import numpy as np

    from mp_rbfn.kernel.contract import STATE_ORDER, TIME_GRID
    from mp_rbfn.kernel.errors import InvalidQueryError
    from mp_rbfn.service.clients.rest_client import RestClient, checked_queries

    if args.queries is not None:
        if args.out is None or args.out.suffix != ".npz":
            raise InvalidQueryError("--queries needs --out FILE.npz")
        from mp_rbfn.kernel.queries_io import load_queries

        queries = load_queries(args.queries, fields=None)  # the model's fields are the client's to check
    elif not args.query:
        raise InvalidQueryError(
            "give one query, V0 DELTA0 XF YF THETAF (a0 variant: V0 DELTA0 A0 XF YF THETAF), or --queries FILE "
            "--out FILE.npz"
        )
    else:  # the clients' own check and messages: the width, finite numbers (nan on the command line)
        queries = checked_queries(args.query)
    logging.getLogger("httpx").setLevel(logging.WARNING)  # no INFO line per request
    try:
        with RestClient(args.url, token=_client_token(args.token_file), root_cert=args.root_cert) as client:
            result = client.predict(queries, model=args.model, version=args.version, accelerations=args.accelerations)
    except httpx.TransportError as exc:
        raise ServerUnreachableError(
            f"no answer from {args.url} ({type(exc).__name__}: {exc}); start one with mp-rbfn serve, or pass --url"
        ) from None
    if args.queries is not None:
        from mp_rbfn.kernel.atomic import atomic_write_bytes, npz_bytes

        arrays = {"queries": queries.astype(np.float32), "trajectories": result.trajectories,
                  "in_domain": result.in_domain}  # fmt: skip
        if result.p_feasible is not None and result.kinematic_violation is not None:
            arrays |= {"p_feasible": result.p_feasible, "kinematic_violation": result.kinematic_violation}
        if result.accelerations is not None:
            arrays["accelerations"] = result.accelerations
        atomic_write_bytes(args.out, npz_bytes(arrays))
        print(f"{len(queries)} trajectories from {result.model} version {result.version}; wrote {args.out}")
        return 0
    traj = result.trajectories[0]
    acc = result.accelerations[0] if result.accelerations is not None else None
    p = float(result.p_feasible[0]) if result.p_feasible is not None else float("nan")
    violation = float(result.kinematic_violation[0]) if result.kinematic_violation is not None else float("nan")
    if args.json:
        print(json.dumps({"model": result.model, "version": result.version, "time": TIME_GRID.tolist(),
                          "states": list(STATE_ORDER), "trajectory": traj.tolist(),
                          "in_domain": bool(result.in_domain[0]), "p_feasible": None if p != p else p,
                          "kinematic_violation": None if violation != violation else violation,
                          "feasibility_threshold": result.feasibility[2] if result.feasibility else None,
                          **({} if acc is None else {"accelerations": acc.tolist()})},
                         indent=2))  # fmt: skip
        return 0
    verdict = ""
    if result.feasibility is not None:
        verdict = " (feasible)" if p >= result.feasibility[2] else f" (below the threshold {result.feasibility[2]:.3f})"
    print(
        f"{result.model} version {result.version}; in domain: {bool(result.in_domain[0])}; "
        f"p_feasible: {p:.3f}{verdict}; kinematic violation: {violation:.3f}"
    )
    columns = [*STATE_ORDER, "a"] if acc is not None else list(STATE_ORDER)
    print(f"{'t':>5} " + " ".join(f"{s:>9}" for s in columns))
    for i, (t, row) in enumerate(zip(TIME_GRID, traj, strict=True)):
        values = [*row, acc[i]] if acc is not None else list(row)
        print(f"{t:5.1f} " + " ".join(f"{v:9.4f}" for v in values))
    return 0
