"""(De)serialisation cost of each transport, in this process, with the service's own public functions.

The answers are the server core's own (``InferenceCore.predict`` in this process).

No server: each step a request or an answer goes through on the way (client encode, server decode, server
encode, client decode) is timed alone on the same seeded queries and their trajectories, next to the server
core's own input checks. One core, median ms per call.

    .venv/bin/python benchmarks/bench_serialisation.py [--quick] [--write-docs]
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Callable, Sequence
from typing import Any

import common
import numpy as np

from mp_rbfn.kernel.contract import N_NODES, STATE_ORDER, validate_queries
from mp_rbfn.kernel.vehicle import PAPER


async def predictions(batches: list[np.ndarray]) -> list[Any]:
    """The server core's answers (``InferenceCore.predict`` in this process) for each batch of queries."""
    from mp_rbfn.service.core.dataplane import InferenceCore
    from mp_rbfn.service.settings import ServeSettings

    settings = ServeSettings.model_validate({"models_dir": common.MODELS_DIR, "threads": common.SERVER_THREADS})
    core = InferenceCore(settings)
    await core.start()
    try:
        return [await core.predict(q) for q in batches]
    finally:
        await core.drain(0.0)


def steps(pred: Any) -> dict[str, Callable[[], object]]:
    """Each (de)serialisation step of a request for ``pred.queries`` answered with ``pred``, as a call."""
    import orjson

    from mp_rbfn.service.clients.grpc_client import predict_request, trajectories_of
    from mp_rbfn.service.core.geometry import InputDomain
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
    from mp_rbfn.service.transports import grpc_domain as grpc_server
    from mp_rbfn.service.transports.grpc_common import parse
    from mp_rbfn.service.transports.rest_encoding import decode_queries, encode_prediction
    from mp_rbfn.service.transports.rest_validation import parse_body
    from mp_rbfn.service.transports.schemas import JSON, RAW, TrajectoriesBody

    q, traj, n = pred.queries, pred.trajectories, len(pred.queries)
    domain = InputDomain.from_manifest(common.manifest().get("input_domain", {}))
    json_body, raw_body = orjson.dumps({"queries": q.tolist()}), q.tobytes()
    json_answer = bytes(encode_prediction(pred, JSON, False).body)
    raw_answer = bytes(encode_prediction(pred, RAW, False).body)
    grpc_request = predict_request(q).SerializeToString()
    grpc_answer = mppb.PredictResponse(
        model=pred.model, version=pred.version, n=n, trajectories=traj.astype("<f4").tobytes(),
        in_domain=pred.in_domain.astype(np.uint8).tobytes(),
    ).SerializeToString()  # fmt: skip

    grpc_encode: dict[str, Callable[[], object]] = {}
    if hasattr(grpc_server, "encode_prediction"):  # the server's answer encoding (public since issue 15)
        grpc_encode["gRPC: server encode (`grpc_server.encode_prediction`)"] = lambda: grpc_server.encode_prediction(
            pred, "", False
        )

    def json_client_decode() -> object:
        return np.asarray(orjson.loads(json_answer)["trajectories"], dtype=np.float32)

    return {
        "core: validate + float32 + in-domain (server)": lambda: domain.contains(
            validate_queries(q, PAPER).astype("<f4")
        ),
        "JSON: client encode (`tolist` + orjson)": lambda: orjson.dumps({"queries": q.tolist()}),
        "JSON: server decode (orjson + pydantic + validate)": lambda: validate_queries(
            parse_body(TrajectoriesBody, json_body).queries, PAPER
        ),
        "JSON: server encode (orjson numpy)": lambda: encode_prediction(pred, JSON, False),
        "JSON: client decode (orjson + `np.asarray`)": json_client_decode,
        "raw: server decode (`frombuffer` + validate)": lambda: validate_queries(decode_queries(raw_body, RAW), PAPER),
        "raw: server encode (`tobytes` + join)": lambda: encode_prediction(pred, RAW, False),
        "raw: client decode (`frombuffer`)": lambda: np.frombuffer(
            raw_answer, dtype="<f4", count=n * N_NODES * len(STATE_ORDER)
        ),
        "gRPC: client encode (request + serialise)": lambda: predict_request(q).SerializeToString(),
        "gRPC: server parse (`grpc_server.parse`)": lambda: parse(mppb.PredictRequest, grpc_request),
        **grpc_encode,
        "gRPC: client decode (parse + `frombuffer`)": lambda: trajectories_of(
            mppb.PredictResponse.FromString(grpc_answer), with_queries=False
        ),
    }


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_serialisation.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--budget-s", type=float, default=0.5, help="seconds per step and size")
    args = p.parse_args(argv)
    sizes = (50, 1000) if args.quick else (50, 3500, 13000)
    budget = 0.02 if args.quick else args.budget_s
    medians: dict[str, list[float]] = {}
    for pred in asyncio.run(predictions([common.queries(n, args.seed) for n in sizes])):
        for step, fn in steps(pred).items():
            medians.setdefault(step, []).append(common.median_ms(common.repeat(fn, budget, 5, 5000)))
    lines = common.header(argv, args.quick, ["orjson", "pydantic", "google.protobuf"])
    lines += ["Median ms per call, one core, the service's own functions:", ""]
    lines += common.table(
        ["step", *(f"{n:,}" for n in sizes)], [[s, *(common.fmt(m, 3) for m in ms)] for s, ms in medians.items()]
    )
    big = -1
    json_ms = sum(medians[s][big] for s in medians if s.startswith("JSON"))
    raw_ms = sum(medians[s][big] for s in medians if s.startswith("raw"))
    lines += [
        "",
        f"At {sizes[big]:,} queries JSON's four steps take {json_ms:.2f} ms, raw float32's three {raw_ms:.2f} ms "
        f"({json_ms / raw_ms:.0f}x).",
        "The gRPC server's decode after parsing (`frombuffer`, no copy) is a private function of "
        "`mp_rbfn.service.transports.grpc_server` and is not timed here.",
    ]
    return common.finish(args, "bench_serialisation", lines)


if __name__ == "__main__":
    sys.exit(main())
