"""``mp-rbfn serve`` and ``mp-rbfn predict`` (no torch, no casadi: these run on a serve-only install)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from mp_rbfn.service.settings import ServeSettings

SERVE_HELP = """\
Serve the newest version of every model in the models directory (and any version a request pins)
over REST and gRPC. New versions published while the server runs are loaded in the background and
switched to atomically. Every flag can also be set by an environment variable MPRBFN_<FLAG>
(e.g. MPRBFN_HTTP_PORT=8080); flags win. SIGTERM drains in-flight requests and exits 0.

REST:  POST /v1/trajectories, POST /v1/trajectories/grid, GET /v1/models, /v2/... (Open
       Inference Protocol), GET /metrics, GET /docs
gRPC:  mprbfn.v1.MotionPrimitives, inference.GRPCInferenceService, grpc.health.v1.Health, reflection
"""

PREDICT_HELP = """\
Ask a running server for trajectories: one query on the command line (prints a table), or a file
of queries (.npy or .csv, [N, 5]) written to an .npz with queries, trajectories and in_domain.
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
    predict.add_argument("query", nargs="*", type=float, metavar="Q", help="V0 DELTA0 XF YF THETAF")
    predict.add_argument("--queries", type=Path, help="a .npy or .csv file of shape [N, 5]")
    predict.add_argument("--out", type=Path, help="the .npz to write for --queries")
    predict.add_argument("--url", default="http://localhost:8000", help="REST base URL (default: %(default)s)")
    predict.add_argument("--model", default=None, help="model name (default: the server's default)")
    predict.add_argument("--version", type=int, default=None, help="pin a version (default: the newest)")
    predict.add_argument("--json", action="store_true", help="print the single query's answer as JSON")
    predict.set_defaults(handler=run_predict)


def run_serve(args: argparse.Namespace) -> int:
    from mp_rbfn.service import server

    fields = ServeSettings.model_fields
    settings = ServeSettings.load(**{name: getattr(args, name) for name in fields})
    return server.main(settings)


def run_predict(args: argparse.Namespace) -> int:
    import numpy as np

    from mp_rbfn.kernel.contract import STATE_ORDER, TIME_GRID
    from mp_rbfn.kernel.errors import InvalidQueryError
    from mp_rbfn.service.clients.rest_client import RestClient

    if args.queries is not None:
        if args.out is None or args.out.suffix != ".npz":
            raise InvalidQueryError("--queries needs --out FILE.npz")
        from mp_rbfn.kernel.queries_io import load_queries

        queries = load_queries(args.queries)
    elif len(args.query) == 5:
        queries = np.array([args.query])
    else:
        raise InvalidQueryError(f"a query is 5 numbers (V0 DELTA0 XF YF THETAF), got {len(args.query)}")
    with RestClient(args.url) as client:
        result = client.predict(queries, model=args.model, version=args.version)
    if args.queries is not None:
        from mp_rbfn.kernel.atomic import atomic_write_bytes, npz_bytes

        arrays = {"queries": queries.astype(np.float32), "trajectories": result.trajectories,
                  "in_domain": result.in_domain}  # fmt: skip
        atomic_write_bytes(args.out, npz_bytes(arrays))
        print(f"{len(queries)} trajectories from {result.model} version {result.version}; wrote {args.out}")
        return 0
    traj = result.trajectories[0]
    if args.json:
        print(json.dumps({"model": result.model, "version": result.version, "time": TIME_GRID.tolist(),
                          "states": list(STATE_ORDER), "trajectory": traj.tolist(),
                          "in_domain": bool(result.in_domain[0])}, indent=2))  # fmt: skip
        return 0
    print(f"{result.model} version {result.version}; in domain: {bool(result.in_domain[0])}")
    print(f"{'t':>5} " + " ".join(f"{s:>9}" for s in STATE_ORDER))
    for t, row in zip(TIME_GRID, traj, strict=True):
        print(f"{t:5.1f} " + " ".join(f"{v:9.4f}" for v in row))
    return 0
