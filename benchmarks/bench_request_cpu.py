"""The server's CPU per request in its own process, without sockets: this checkout's against a baseline revision's.

``bench_floor.py`` times each route through loopback sockets against its floor; on a shared 2-core machine its p50 and
process CPU move by +-10 % between runs of the same code, more than a few microseconds saved a request. This script
measures what the server's own code costs: in a subprocess with the code of one revision on its path, the real ASGI
app (``create_app`` inside the request and body limits, as ``mp-rbfn serve`` stacks it) called directly with a POST
/v1/trajectories (JSON and raw float32 both ways), and the real gRPC handlers of ``Predict`` and one long-lived
``PredictStream`` called with the serialized requests, ``--blocks`` blocks of requests per route and size, CPU
seconds (``time.process_time``) per request; the two codes in turn, ``--rounds`` times. Then, in the same processes,
the parts of a request the core cannot skip: the two onnxruntime calls (v3 and the feasibility classifier), the
query validation, the domain test, the kinematic check.

    .venv/bin/python benchmarks/bench_request_cpu.py [--quick] [--write-docs] [--baseline REV] [--rounds N]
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

ROUTES = ("rest-json", "rest-binary", "grpc-unary", "grpc-stream")
PARTS = ("v3 (onnxruntime)", "classifier (onnxruntime)", "validate_queries", "InputDomain.contains",
         "kinematic check")  # fmt: skip
HEAD = ["route", "queries", "before median us", "after median us", "before / after (median)", "before lowest us",
        "after lowest us", "before / after (lowest)", "blocks"]  # fmt: skip
DEFAULT_BASELINE = "d1db5ad"  # main before issue 27's second pass

# Run by the subprocess of each code version (argv: models dir, sizes, blocks, requests a block); prints one JSON line.
_WORKER = r"""
import asyncio, json, sys, time, timeit
import numpy as np, orjson
from mp_rbfn.kernel.contract import validate_queries
from mp_rbfn.service.clients.grpc_client import predict_request
from mp_rbfn.service.core import dataplane
from mp_rbfn.service.core.dataplane import InferenceCore
from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
from mp_rbfn.service.settings import ServeSettings
from mp_rbfn.service.transports.grpc_common import AnswerLimit
from mp_rbfn.service.transports.grpc_domain import MotionPrimitivesServicer
from mp_rbfn.service.transports.http_limits import RequestLimits
from mp_rbfn.service.transports.rest import create_app
from mp_rbfn.service.transports.rest_body_limit import BodyLimit
from mp_rbfn.training.learning.export import random_domain_queries

models, sizes, blocks, reps = sys.argv[1], [int(n) for n in sys.argv[2].split(",")], int(sys.argv[3]), int(sys.argv[4])


class Context:
    async def abort(self, *args):
        raise RuntimeError(args)


def scope(body, media):
    return {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST", "scheme": "http",
            "path": "/v1/trajectories", "raw_path": b"/v1/trajectories", "query_string": b"", "root_path": "",
            "headers": [(b"host", b"bench"), (b"content-type", media), (b"accept", media),
                        (b"content-length", str(len(body)).encode())],
            "client": ("127.0.0.1", 1), "server": ("127.0.0.1", 2)}


async def main():
    settings = ServeSettings(models_dir=models, threads=2)
    core = InferenceCore(settings)
    await core.start()
    app = RequestLimits(BodyLimit(create_app(core), settings.max_body_bytes), settings.max_concurrent_requests,
                        settings.body_timeout_s)
    handlers = MotionPrimitivesServicer(core, AnswerLimit(settings.grpc_max_answer_queries)).handlers()
    context, sent = Context(), []
    requests, answers = asyncio.Queue(), asyncio.Queue()

    async def send(message):
        sent.append(message)

    async def incoming():
        while (item := await requests.get()) is not None:
            yield item

    async def pump():
        stream = handlers["PredictStream"]
        async for answer in stream.stream_stream(incoming(), context):
            answers.put_nowait(stream.response_serializer(answer))

    pumping = asyncio.create_task(pump())
    out = {"routes": {}, "parts": {}}
    for n in sizes:
        q = random_domain_queries(n, 0)
        bodies = {"rest-json": (orjson.dumps({"queries": q.tolist()}), b"application/json"),
                  "rest-binary": (np.ascontiguousarray(q, dtype="<f4").tobytes(), b"application/octet-stream")}
        unary = predict_request(q).SerializeToString()
        streamed = mppb.StreamRequest(predict=predict_request(q, request_id="1")).SerializeToString()

        async def once(route, count):
            if route in bodies:
                body, media = bodies[route]
                head = scope(body, media)

                async def receive():
                    return {"type": "http.request", "body": body, "more_body": False}

                for _ in range(count):
                    sent.clear()
                    await app(dict(head), receive, send)
                    assert sent[0]["status"] == 200, sent
            elif route == "grpc-unary":
                predict = handlers["Predict"]
                for _ in range(count):
                    predict.response_serializer(await predict.unary_unary(unary, context))
            else:
                for _ in range(count):
                    requests.put_nowait(streamed)
                    await answers.get()

        for route in bodies | {"grpc-unary": 0, "grpc-stream": 0}:
            await once(route, 50)  # warm-up
        cpu = {route: [] for route in ("rest-json", "rest-binary", "grpc-unary", "grpc-stream")}
        for _ in range(blocks):
            for route in cpu:
                start = time.process_time()
                await once(route, reps)
                cpu[route].append((time.process_time() - start) / reps)
        out["routes"][str(n)] = cpu
        loaded = core.store.get(settings.default_model)
        classifier = core.classifier_for(loaded)
        q32 = q.astype(np.float32)
        trajectories = loaded.run(q32)

        def best(fn, number):
            fn()
            return min(timeit.repeat(fn, number=number, repeat=5)) / number

        out["parts"][str(n)] = [
            best(lambda: loaded.run(q32), 200), best(lambda: classifier.run(q32), 200),
            best(lambda: validate_queries(q32, loaded.vehicle, loaded.fields), 1000),
            best(lambda: loaded.domain.contains(q32), 1000),
            best(lambda: dataplane._checked_violation(q32, trajectories, 8192, loaded.vehicle), 1000),
        ]
    requests.put_nowait(None)
    await pumping
    await core.drain(0)
    print(json.dumps(out))


import uvloop

uvloop.run(main())
"""


def measure(code: Path | None, sizes: Sequence[int], blocks: int, reps: int) -> dict[str, Any]:
    root = code or common.REPO
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    command = [sys.executable, "-c", _WORKER, str(common.MODELS_DIR), ",".join(map(str, sizes)), str(blocks), str(reps)]
    # run from the code's parent: ``python -c`` puts the working directory first on the path
    proc = subprocess.run(command, capture_output=True, text=True, env=env, check=True, cwd=root.parent)
    result: dict[str, Any] = json.loads(proc.stdout.strip().splitlines()[-1])
    return result


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_request_cpu.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--baseline", metavar="REV", default=DEFAULT_BASELINE, help="the code to compare with")
    p.add_argument("--rounds", type=int, default=6, help="runs of each code, in turn")
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 50], help="queries per request")
    args = p.parse_args(argv)
    rounds, blocks, reps = (1, 1, 20) if args.quick else (args.rounds, 5, 300)
    sizes = [1] if args.quick else args.sizes
    load = os.getloadavg()[0]
    runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory(prefix="bench-request-cpu-") as tmp:
        code = common.checkout(args.baseline, Path(tmp) / "baseline")
        for r in range(rounds):
            for who in ("before", "after") if r % 2 == 0 else ("after", "before"):
                runs[who].append(measure(code if who == "before" else None, sizes, blocks, reps))
                common.log(f"  round {r + 1}/{rounds}: {who} done")
    rows, parts = [], []
    for n in sizes:
        for route in ROUTES:
            b, a = (np.array([x for run in runs[w] for x in run["routes"][str(n)][route]]) * 1e6 for w in runs)
            rows.append([route, f"{n:,}", f"{np.median(b):.0f}", f"{np.median(a):.0f}",
                         f"{np.median(b) / np.median(a):.2f}x", f"{b.min():.0f}", f"{a.min():.0f}",
                         f"{b.min() / a.min():.2f}x", b.size])  # fmt: skip
        for i, name in enumerate(PARTS):
            b, a = (min(run["parts"][str(n)][i] for run in runs[w]) * 1e6 for w in runs)
            parts.append([name, f"{n:,}", f"{b:.1f}", f"{a:.1f}", f"{b / a:.2f}x"])
    lines = common.header(argv, args.quick, ["fastapi", "grpc", "onnxruntime"])
    lines += [
        f"CPU per request in the server's own process, no sockets (the ASGI app and the gRPC handlers called directly; "
        f"see the script's docstring): `{args.baseline}` ({common.revision(args.baseline)}, before) and this checkout "
        f"(after), each in its own process, {rounds} runs each in turn of {blocks} blocks of {reps} requests per route "
        f"and size; 1-min load average {load:.2f} at the start. Median and lowest over the blocks, us.",
        "",
        *common.table(HEAD, rows),
        "",
        "The parts of a request the core cannot skip (lowest of 5 x repeated calls in the same processes, us):",
        "",
        *common.table(["part", "queries", "before us", "after us", "before / after"], parts),
    ]
    return common.finish(args, "bench_request_cpu", lines)


if __name__ == "__main__":
    sys.exit(main())
