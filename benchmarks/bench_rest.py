"""REST end-to-end latency: JSON, the default ``RestClient`` and raw float32, against a real server on loopback.

One ``mp-rbfn serve --threads 2`` subprocess (shipped defaults, no batching) and sequential requests from this
process: JSON both ways (httpx + orjson: ``rest-json``; a keep-alive ``http.client`` connection + orjson:
``rest-json-lean``), ``RestClient()`` as configured by default (JSON request below 256 queries, raw answer) and
``RestClient(binary_threshold=0)`` (raw both ways); each split into the server's own time and CPU,
beside bare onnxruntime on the same queries and the protocol's round-trip floor. ``--baseline REV`` also starts a
server of the code at git revision REV and times the 50-query requests against both side by side (alternating
blocks, the other server idle), so that a change is judged by a ratio measured under the same load.

    .venv/bin/python benchmarks/bench_rest.py [--quick] [--write-docs] [--baseline REV]
"""

from __future__ import annotations

import functools
import itertools
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import common
import numpy as np

TARGET_MS = 2.0  # REST p50 for 50 trajectories; withdrawn (issue 27): below the stack's floor here (bench_floor.py)


JSON_HEADERS = {"Content-Type": "application/json", "Accept": "application/json"}


def json_trajectories(content: bytes) -> np.ndarray:
    """The trajectories of a JSON answer as float32 [N, 31, 5]: orjson, then one flat ``np.fromiter`` (0.49 ms for
    50 here against 0.58 ms for ``np.asarray`` of the nested lists, which first walks them to find the shape)."""
    import orjson

    rows = orjson.loads(content)["trajectories"]
    flat = itertools.chain.from_iterable
    return np.fromiter(flat(flat(rows)), np.float32, count=len(rows) * 31 * 5).reshape(len(rows), 31, 5)


def json_call(http: Any, q: np.ndarray) -> np.ndarray:
    """JSON both ways over httpx (the project's HTTP client), decoded to numpy."""
    import orjson

    response = http.post("/v1/trajectories", content=orjson.dumps({"queries": q.tolist()}), headers=JSON_HEADERS)
    response.raise_for_status()
    return json_trajectories(response.content)


class LeanClient:
    """One keep-alive ``http.client`` connection: about the least CPU a Python client spends per request (httpx
    spent 0.5-0.75 ms of client CPU per request here, http.client 0.13-0.26 ms)."""

    def __init__(self, url: str, timeout_s: float = 120) -> None:
        import http.client
        from urllib.parse import urlsplit

        parts = urlsplit(url)
        self.conn = http.client.HTTPConnection(parts.hostname or "127.0.0.1", parts.port, timeout=timeout_s)

    def post(self, path: str, body: bytes, headers: dict[str, str]) -> bytes:
        self.conn.request("POST", path, body=body, headers=headers)  # headers and body in one send: no Nagle stall
        response = self.conn.getresponse()
        data = response.read()
        if response.status != 200:
            raise RuntimeError(f"{path}: HTTP {response.status}: {data[:200]!r}")
        return data

    def __enter__(self) -> LeanClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.conn.close()


def lean_json_call(lean: LeanClient, q: np.ndarray) -> np.ndarray:
    """JSON both ways over ``LeanClient``, decoded to numpy as ``json_call`` does."""
    import orjson

    return json_trajectories(lean.post("/v1/trajectories", orjson.dumps({"queries": q.tolist()}), JSON_HEADERS))


def binary_call(http: Any, q: np.ndarray) -> np.ndarray:
    """Raw float32 both ways (``RestClient(binary_threshold=0)``'s wire format), the trajectories as numpy."""
    n = len(q)
    response = http.post(
        "/v1/trajectories",
        content=np.ascontiguousarray(q, dtype="<f4").tobytes(),
        headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"},
    )
    response.raise_for_status()
    return np.frombuffer(response.content, dtype="<f4", count=n * 31 * 5).reshape(n, 31, 5)


def side_by_side(rev: str, n: int, rounds: int, block_s: float, seed: int) -> list[str]:
    """50-query JSON and raw requests to a server of ``rev`` ("before") and one of this checkout ("after"), in
    alternating blocks of ``block_s`` seconds (the order flips every round); markdown lines."""
    import httpx
    import orjson

    q = common.queries(n, seed)
    json_body = orjson.dumps({"queries": q.tolist()})
    calls: dict[str, Callable[[Any, np.ndarray], np.ndarray]] = {
        "rest-json": lambda clients, q: json_call(clients[0], q),
        "rest-json-lean": lambda clients, q: lean_json_call(clients[1], q),
        "rest-binary": lambda clients, q: binary_call(clients[0], q),
    }
    with tempfile.TemporaryDirectory(prefix="bench-rest-baseline-") as tmp:
        code = common.checkout(rev, Path(tmp))
        with (
            common.start_server(code=code) as old,
            common.start_server() as new,
            httpx.Client(base_url=old.http_url, timeout=120) as http_old,
            httpx.Client(base_url=new.http_url, timeout=120) as http_new,
            LeanClient(old.http_url) as lean_old,
            LeanClient(new.http_url) as lean_new,
        ):
            servers = {"before": (old, (http_old, lean_old)), "after": (new, (http_new, lean_new))}
            answers = [orjson.loads(h.post("/v1/trajectories", content=json_body, headers=JSON_HEADERS).content)
                       for h in (http_old, http_new)]  # fmt: skip
            same = answers[0] == answers[1]
            rtt: dict[tuple[str, str], list[float]] = {(c, k): [] for c in calls for k in servers}
            cpu = dict.fromkeys(rtt, 0.0)
            requests = dict.fromkeys(rtt, 0)
            ratios: dict[str, list[float]] = {c: [] for c in calls}
            for r in range(rounds):
                for c, call in calls.items():
                    p50: dict[str, float] = {}
                    for k in ("before", "after") if r % 2 == 0 else ("after", "before"):
                        server, clients = servers[k]
                        start = common.process_cpu_s(server.proc.pid)
                        times = common.repeat(functools.partial(call, clients, q), block_s, 3, 5000)
                        cpu[c, k] += common.process_cpu_s(server.proc.pid) - start
                        requests[c, k] += len(times) + 3  # + the warm-up calls, which the CPU figure includes
                        rtt[c, k].extend(times)
                        p50[k] = common.median_ms(times)
                    ratios[c].append(p50["after"] / p50["before"])
                common.log(f"  round {r + 1}/{rounds}: " + ", ".join(f"{c} {ratios[c][-1]:.2f}x" for c in calls))
    rows = [[c, k, common.revision(rev) if k == "before" else "this checkout", common.fmt(common.pct(rtt[c, k], 50)),
             common.fmt(common.pct(rtt[c, k], 99)), common.fmt(1e3 * float(np.mean(rtt[c, k]))),
             common.fmt(1e3 * cpu[c, k] / requests[c, k]), len(rtt[c, k])]
            for c in calls for k in servers]  # fmt: skip
    lines = [
        "",
        f"Side by side, {n} queries: a server of `{rev}` ({common.revision(rev)}, before) and one of this checkout "
        f"(after), both `mp-rbfn serve --threads {common.SERVER_THREADS}`, {rounds} rounds of {block_s:g} s blocks to "
        "each in turn (order flipped every round, the other server idle); the same client calls as above.",
        "",
        *common.table(["transport", "server", "code", "p50 ms", "p99 ms", "mean ms", "server CPU ms", "requests"],
                      rows),
        "",
        "After / before: " + "; ".join(
            f"{c} p50 {common.pct(rtt[c, 'after'], 50) / common.pct(rtt[c, 'before'], 50):.2f}x "
            f"(median of the per-round ratios {float(np.median(ratios[c])):.2f}x)" for c in calls
        ) + f". JSON answers of both servers equal: {'yes' if same else '**no**'}.",
    ]  # fmt: skip
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_rest.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--budget-s", type=float, default=3.0, help="seconds of requests per transport and size")
    p.add_argument("--sizes", type=int, nargs="+", default=[50, 3500, 13000], help="queries per request")
    p.add_argument("--baseline", metavar="REV", help="also time 50-query requests side by side with a server of REV")
    p.add_argument("--rounds", type=int, default=10, help="--baseline: rounds of one block per server and transport")
    p.add_argument("--block-s", type=float, default=1.0, help="--baseline: seconds of requests per block")
    args = p.parse_args(argv)
    import httpx

    from mp_rbfn.service.clients.rest_client import RestClient

    sizes = (50, 1000) if args.quick else tuple(args.sizes)
    budget = 0.1 if args.quick else args.budget_s
    bare = common.bare_session()
    rows: list[list[object]] = []
    p50_small: dict[str, float] = {}
    with (
        common.start_server() as server,
        httpx.Client(base_url=server.http_url, timeout=120) as http,
        RestClient(server.http_url, timeout_s=120) as default,
        RestClient(server.http_url, timeout_s=120, binary_threshold=0) as raw,
        LeanClient(server.http_url) as lean,
    ):
        calls: dict[str, Callable[[np.ndarray], np.ndarray]] = {
            "rest-json": functools.partial(json_call, http),
            "rest-json-lean": functools.partial(lean_json_call, lean),
            "rest-client": lambda q: default.predict(q).trajectories,
            "rest-binary": lambda q: raw.predict(q).trajectories,
        }
        worst = 0.0
        for n in sizes:
            q = common.queries(n, args.seed)
            reference = bare(q)
            bare_s = common.repeat(functools.partial(bare, q), budget / 2, 3, 5000)
            for name, call in calls.items():
                worst = max(worst, float(np.abs(call(q) - reference).max()))
                row, p50 = common.e2e_row(server, "rest", name, functools.partial(call, q), bare_s, budget)
                rows.append(row)
                if n == 50:
                    p50_small[name] = p50
        one = common.queries(1, args.seed)
        floors = {
            "GET /v1/models": common.floor_ms(lambda: http.get("/v1/models").raise_for_status(), budget),
            "rest-binary, 1 query": common.floor_ms(lambda: raw.predict(one), budget),
        }
    lines = common.header(argv, args.quick, ["fastapi", "uvicorn", "httpx", "orjson", "onnxruntime"])
    lines += [common.E2E_NOTE, f"Server: `mp-rbfn serve --threads {common.SERVER_THREADS}` (defaults).", ""]
    lines += common.table(common.E2E_HEAD, rows)
    lines += [
        "",
        "Round-trip floors (p50 ms): " + "; ".join(f"{k} {common.fmt(v)}" for k, v in floors.items()) + ".",
        f"Max abs difference of every answer to bare onnxruntime: {worst:.1e}.",
        f"Target: REST p50 for 50 trajectories <= {TARGET_MS:g} ms (withdrawn: below the stack's floor on 2 cores; "
        "what the server adds above its floor is `bench_floor.py`'s figure): "
        + ", ".join(f"{k} {v:.2f} ms ({'met' if v <= TARGET_MS else '**not met**'})" for k, v in p50_small.items())
        + ".",
    ]
    if args.baseline:
        quick = args.quick
        lines += side_by_side(args.baseline, 50, 2 if quick else args.rounds, 0.1 if quick else args.block_s, args.seed)
    return common.finish(args, "bench_rest", lines)


if __name__ == "__main__":
    sys.exit(main())
