"""The service against its stack's floor: each route of ``mp-rbfn serve`` beside the same stack giving the same bytes.

One ``mp-rbfn serve --threads 2`` subprocess and one ``floor_server.py`` subprocess: the same uvicorn + uvloop +
httptools and grpc.aio in one process, its routes at the real paths parsing the request (orjson / numpy / protobuf)
and answering with the real server's own answer bytes for that many queries, recorded first (no validation, model,
checks, middleware or metrics). The same client against both, in alternating blocks (the order flipped every round,
the other server idle), bytes in and bytes out (no decoding, which costs the client the same for both answers): a
keep-alive ``http.client`` connection for REST JSON and raw float32 (``application/octet-stream`` both ways), and a
grpc channel sending serialized messages for ``Predict`` (unary) and one long-lived ``PredictStream``.

    .venv/bin/python benchmarks/bench_floor.py [--quick] [--write-docs] [--sizes 1 50 3500] [--rounds 10]

The ratio server / floor is what the server adds above its stack; the target is <= TARGET_RATIO at 1 and 50 queries.
"""

from __future__ import annotations

import contextlib
import functools
import os
import pickle
import queue
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np
from bench_rest import LeanClient

TARGET_RATIO = 1.25  # issue 27: every route <= 1.25x its floor at 1 and 50 queries
TARGET_SIZES = (1, 50)
ROUTES = ("rest-json", "rest-binary", "grpc-unary", "grpc-stream")
PATH = "/v1/trajectories"
PREDICT = "/mprbfn.v1.MotionPrimitives/Predict"
STREAM = "/mprbfn.v1.MotionPrimitives/PredictStream"
JSON_HEADERS = {"Content-Type": "application/json", "Accept": "application/json"}
RAW_HEADERS = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}
HEAD = ["route", "queries", "server p50 ms", "floor p50 ms", "server / floor p50", "server p99 ms", "floor p99 ms",
        "server CPU ms", "floor CPU ms", "requests"]  # fmt: skip
BASELINE_HEAD = ["before p50 ms", "before / floor p50", "server / before p50", "before CPU ms"]
_HOP_HEADERS = {"content-length", "date", "server", "connection", "transfer-encoding"}


class Reconnecting(LeanClient):
    """``LeanClient`` that opens its connection again when the server closed it (the real server closes idle
    keep-alive connections after ``--idle-timeout-s``, and a block to the other servers can take longer)."""

    def post(self, path: str, body: bytes, headers: dict[str, str]) -> bytes:
        import http.client

        try:
            return super().post(path, body, headers)
        except (BrokenPipeError, ConnectionResetError, http.client.RemoteDisconnected):
            self.conn.close()
            return super().post(path, body, headers)


class RawStream:
    """One long-lived bidirectional stream sending serialized requests and returning serialized answers in turn."""

    def __init__(self, channel: Any) -> None:
        self._requests: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._responses: Iterator[bytes] = channel.stream_stream(STREAM)(iter(self._requests.get, None))

    def call(self, request: bytes) -> bytes:
        self._requests.put(request)
        return next(self._responses)

    def close(self) -> None:
        self._requests.put(None)
        for _ in self._responses:
            pass


def requests_for(q: np.ndarray) -> dict[str, bytes]:
    """Each route's request body for queries ``q``, serialized once (the same bytes to the server and its floor)."""
    import orjson

    from mp_rbfn.service.clients.grpc_client import predict_request
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb

    return {
        "rest-json": orjson.dumps({"queries": q.tolist()}),
        "rest-binary": np.ascontiguousarray(q, dtype="<f4").tobytes(),
        "grpc-unary": predict_request(q).SerializeToString(),
        "grpc-stream": mppb.StreamRequest(predict=predict_request(q, request_id="1")).SerializeToString(),
    }


def calls(url: str, target: str, stack: list[Any]) -> dict[str, Callable[[bytes], bytes]]:
    """The same client calls for a server at ``url`` (REST) and ``target`` (gRPC); what they open goes on ``stack``."""
    import grpc

    lean = Reconnecting(url)
    channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", -1)])
    unary = channel.unary_unary(PREDICT)
    stream = RawStream(channel)
    stack += [stream, channel, lean.conn]
    return {
        "rest-json": lambda body: lean.post(PATH, body, JSON_HEADERS),
        "rest-binary": lambda body: lean.post(PATH, body, RAW_HEADERS),
        "grpc-unary": lambda body: unary(body, timeout=120),
        "grpc-stream": stream.call,
    }


def record(url: str, sizes: Sequence[int], bodies: dict[int, dict[str, bytes]]) -> dict[str, dict[int, Any]]:
    """The real server's answers (REST: body and headers; gRPC: the serialized PredictResponse of Predict)."""
    import http.client
    from urllib.parse import urlsplit

    out: dict[str, dict[int, Any]] = {route: {} for route in ROUTES}
    parts = urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=120)
    for n in sizes:
        for route, headers in (("rest-json", JSON_HEADERS), ("rest-binary", RAW_HEADERS)):
            conn.request("POST", PATH, body=bodies[n][route], headers=headers)
            response = conn.getresponse()
            body = response.read()
            assert response.status == 200, (route, n, body[:200])
            kept = {k: v for k, v in response.getheaders() if k.lower() not in _HOP_HEADERS}
            out[route][n] = (body, kept)
    conn.close()
    return out


def record_grpc(target: str, sizes: Sequence[int], bodies: dict[int, dict[str, bytes]], out: dict[str, Any]) -> None:
    import grpc

    with grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", -1)]) as channel:
        unary = channel.unary_unary(PREDICT)
        for n in sizes:
            out["grpc-unary"][n] = (unary(bodies[n]["grpc-unary"], timeout=120), {})
            out["grpc-stream"][n] = out["grpc-unary"][n]


def start_floor(directory: Path) -> tuple[subprocess.Popen[str], str, str]:
    proc = subprocess.Popen([sys.executable, str(Path(__file__).with_name("floor_server.py")), str(directory)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert proc.stdout is not None
    line = proc.stdout.readline().split()  # floor REST http://H:P gRPC H:P
    if len(line) != 5:
        proc.kill()
        raise RuntimeError(f"the floor server did not start: {line}")
    return proc, line[2], line[4]


def measure(targets: dict[str, tuple[int, dict[str, Callable[[bytes], bytes]]]], bodies: dict[int, dict[str, bytes]],
            rounds: int, block_s: float) -> dict[tuple[str, int, str], tuple[list[float], float, int]]:  # fmt: skip
    """Per (route, size, target): round trips [s], the target process's CPU seconds and its request count, from
    ``rounds`` blocks of ``block_s`` seconds to each target in turn (the order rotated every round)."""
    out: dict[tuple[str, int, str], tuple[list[float], float, int]] = {}
    order = list(targets)
    for n, routes in bodies.items():
        for route, body in routes.items():
            for r in range(rounds):
                for who in order[r % len(order) :] + order[: r % len(order)]:
                    pid, route_calls = targets[who]
                    start = common.process_cpu_s(pid)
                    times = common.repeat(functools.partial(route_calls[route], body), block_s, 3, 5000, warmup=1)
                    spent = common.process_cpu_s(pid) - start
                    before = out.get((route, n, who), ([], 0.0, 0))
                    out[route, n, who] = (before[0] + list(times), before[1] + spent, before[2] + len(times) + 1)
            p50 = {who: common.pct(out[route, n, who][0], 50) for who in order}
            common.log(f"  {route:12s} n={n:5d}: " + ", ".join(f"{w} {v:.3f} ms" for w, v in p50.items()))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_floor.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[1, 50, 3500], help="queries per request")
    p.add_argument("--rounds", type=int, default=10, help="rounds of one block per server, route and size")
    p.add_argument("--block-s", type=float, default=0.5, help="seconds of requests per block")
    p.add_argument("--baseline", metavar="REV", help="also a server of the code at git revision REV in the rotation")
    args = p.parse_args(argv)
    sizes = (1, 50) if args.quick else tuple(args.sizes)
    rounds, block_s = (2, 0.05) if args.quick else (args.rounds, args.block_s)
    bodies = {n: requests_for(common.queries(n, args.seed)) for n in sizes}
    load = os.getloadavg()[0]
    with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory(prefix="bench-floor-") as tmp:
        server = stack.enter_context(common.start_server())
        answers = record(server.http_url, sizes, bodies)
        record_grpc(server.grpc_target, sizes, bodies, answers)
        (Path(tmp) / "answers.pkl").write_bytes(pickle.dumps(answers))
        floor, floor_url, floor_target = start_floor(Path(tmp))
        stack.callback(_stop_floor, floor)
        opened: list[Any] = []
        stack.callback(lambda: [item.close() for item in opened])
        targets = {"server": (server.proc.pid, calls(server.http_url, server.grpc_target, opened)),
                   "floor": (floor.pid, calls(floor_url, floor_target, opened))}  # fmt: skip
        if args.baseline:
            code = common.checkout(args.baseline, Path(tmp) / "baseline")
            before = stack.enter_context(common.start_server(code=code))
            targets["before"] = (before.proc.pid, calls(before.http_url, before.grpc_target, opened))
        same = all(targets["server"][1][r](bodies[n][r]) == targets["floor"][1][r](bodies[n][r])
                   for r in ("rest-json", "rest-binary", "grpc-unary") for n in sizes)  # fmt: skip
        results = measure(targets, bodies, rounds, block_s)
    rows, verdicts = [], []
    for n in sizes:
        for route in ROUTES:
            (s, s_cpu, s_n), (f, f_cpu, f_n) = results[route, n, "server"], results[route, n, "floor"]
            ratio = common.pct(s, 50) / common.pct(f, 50)
            row: list[object] = [
                route, f"{n:,}", common.fmt(common.pct(s, 50)), common.fmt(common.pct(f, 50)), f"{ratio:.2f}x",
                common.fmt(common.pct(s, 99)), common.fmt(common.pct(f, 99)), common.fmt(1e3 * s_cpu / s_n),
                common.fmt(1e3 * f_cpu / f_n),
            ]  # fmt: skip
            if args.baseline:
                b, b_cpu, b_n = results[route, n, "before"]
                row += [common.fmt(common.pct(b, 50)), f"{common.pct(b, 50) / common.pct(f, 50):.2f}x",
                        f"{common.pct(s, 50) / common.pct(b, 50):.2f}x", common.fmt(1e3 * b_cpu / b_n)]  # fmt: skip
            rows.append([*row, s_n + f_n])
            if n in TARGET_SIZES:
                verdicts.append(f"{route} at {n} {ratio:.2f}x ({'met' if ratio <= TARGET_RATIO else '**not met**'})")
    head = HEAD[:-1] + (BASELINE_HEAD if args.baseline else []) + HEAD[-1:]
    lines = common.header(argv, args.quick, ["fastapi", "uvicorn", "uvloop", "httptools", "grpc", "orjson"])
    lines += [
        f"Server: `mp-rbfn serve --threads {common.SERVER_THREADS}` (defaults); floor: `benchmarks/floor_server.py` "
        "(the same stack, the server's own answer bytes)"
        + (f"; before: the server of `{args.baseline}` ({common.revision(args.baseline)})" if args.baseline else "")
        + f". {rounds} rounds of {block_s:g} s blocks to each in turn per route and size (the order rotated every "
        f"round); 1-min load average {load:.2f} at the start. The floor's answers equal the server's byte for byte: "
        f"{'yes' if same else '**no**'}. CPU: ms per request of each server process.",
        "",
        *common.table(head, rows),
        "",
        f"Target: every route <= {TARGET_RATIO:g}x its floor (p50) at {' and '.join(map(str, TARGET_SIZES))} "
        "queries: " + ", ".join(verdicts) + ".",
    ]
    return common.finish(args, "bench_floor", lines)


def _stop_floor(floor: subprocess.Popen[str]) -> None:
    if floor.stdin is not None:
        floor.stdin.close()
    try:
        floor.wait(timeout=30)
    except subprocess.TimeoutExpired:
        floor.kill()
        floor.wait()


if __name__ == "__main__":
    sys.exit(main())
