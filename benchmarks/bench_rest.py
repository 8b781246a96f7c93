"""REST end-to-end latency: JSON, the default ``RestClient`` and raw float32, against a real server on loopback.

One ``mp-rbfn serve --threads 2`` subprocess (shipped defaults, no batching) and sequential requests from this
process: JSON both ways (httpx + orjson), ``RestClient()`` as configured by default (JSON request below 256 queries,
raw answer) and ``RestClient(binary_threshold=0)`` (raw both ways); each split into the server's own time and CPU,
beside bare onnxruntime on the same queries and the protocol's round-trip floor.

    .venv/bin/python benchmarks/bench_rest.py [--quick] [--write-docs]
"""

from __future__ import annotations

import functools
import sys
from collections.abc import Callable, Sequence
from typing import Any

import common
import numpy as np

TARGET_MS = 2.0  # REST p50 for 50 trajectories


def json_call(http: Any, q: np.ndarray) -> np.ndarray:
    """JSON both ways, decoded to numpy."""
    import orjson

    response = http.post(
        "/v1/trajectories",
        content=orjson.dumps({"queries": q.tolist()}),
        headers={"Content-Type": "application/json", "Accept": "application/json"},
    )
    response.raise_for_status()
    return np.asarray(orjson.loads(response.content)["trajectories"], dtype=np.float32)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_rest.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--budget-s", type=float, default=3.0, help="seconds of requests per transport and size")
    args = p.parse_args(argv)
    import httpx

    from mp_rbfn.service.clients.rest_client import RestClient

    sizes = (50, 1000) if args.quick else (50, 3500, 13000)
    budget = 0.1 if args.quick else args.budget_s
    bare = common.bare_session()
    rows: list[list[object]] = []
    p50_small: dict[str, float] = {}
    with (
        common.start_server() as server,
        httpx.Client(base_url=server.http_url, timeout=120) as http,
        RestClient(server.http_url, timeout_s=120) as default,
        RestClient(server.http_url, timeout_s=120, binary_threshold=0) as raw,
    ):
        calls: dict[str, Callable[[np.ndarray], np.ndarray]] = {
            "rest-json": functools.partial(json_call, http),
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
        f"Target: REST p50 for 50 trajectories <= {TARGET_MS:g} ms: "
        + ", ".join(f"{k} {v:.2f} ms ({'met' if v <= TARGET_MS else '**not met**'})" for k, v in p50_small.items())
        + ".",
    ]
    return common.finish(args, "bench_rest", lines)


if __name__ == "__main__":
    sys.exit(main())
