"""Load: requests/s and latency at concurrency 1, 8, 32 and 128, REST and gRPC, against a real server on loopback;
memory and health latency around maximum-size requests.

One ``mp-rbfn serve --threads 2`` subprocess (shipped defaults: no batching, the default connection and concurrency
limits) and, in this process, an asyncio client per transport with C requests always outstanding: REST raw float32
both ways over C keep-alive connections (httpx), gRPC unary ``Predict`` over one channel (grpc.aio). Each request
is ``--queries`` in-domain queries (50: one planner's batch). Every cell is bounded in time (``--cell-s``) and count
(``--max-requests``); the client shares the 2 cores with the server, so these are the figures of the pair.

Then, on the same server, ``--big`` queries (the default ``--max-queries``, 100 000) twice as raw float32 and twice
as JSON, while another process starts a REST ``/v2/health/ready`` and a gRPC ``Health/Check`` every 20 ms (open
loop: a stall delays every check due meanwhile): the server's RSS (``/proc``: idle, peak ``VmHWM``, 3 s after) and
the health round trips, idle and during the requests.

``--parts grpc-big`` (not run by default): health probed the same way during maximum-size gRPC answers, before
and after the answer cap: ``--big-calls`` unary ``Predict`` calls of ``--big`` queries (62.9 MB answers at 100 000)
to a server started with ``--grpc-max-answer-queries`` ``--big``, and the same trajectories in calls of the cap
(``--grpc-max-answer-queries``, read from ``ServeSettings`` as the server reads it) to a server with the defaults.

    .venv/bin/python benchmarks/bench_load.py [--quick] [--write-docs] [--parts load,memory,grpc-big]
"""

from __future__ import annotations

import asyncio
import sys
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any

import common
import numpy as np

CONCURRENCY = (1, 8, 32, 128)
RAW = "application/octet-stream"
TARGET_PEAK_MB = 600.0  # peak RSS above idle for a maximum-size request
TARGET_AFTER_MB = 50.0  # RSS above idle afterwards
TARGET_HEALTH_MS = 50.0  # health p99 while one is handled


def rss_mb(pid: int, field: str = "VmRSS") -> float:
    from pathlib import Path

    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    return float("nan")


PROBE_PERIOD_S = 0.02  # a REST and a gRPC health check started every 20 ms


def _probe(url: str, grpc_target: str, stop: Any, out: Any) -> None:
    """Health checks started every PROBE_PERIOD_S whether or not earlier ones were answered (open loop: a stall of
    the server delays every check due meanwhile), until ``stop``; in its own process (no GIL shared with the big
    requests' client)."""
    import grpc
    import httpx
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    async def run() -> tuple[list[float], list[float]]:
        rest: list[float] = []
        grpc_: list[float] = []
        async with (
            grpc.aio.insecure_channel(grpc_target) as channel,
            httpx.AsyncClient(base_url=url, timeout=60, limits=httpx.Limits(max_connections=500)) as client,
        ):
            check = health_pb2_grpc.HealthStub(channel).Check

            async def one_rest() -> None:
                t = time.perf_counter()
                await client.get("/v2/health/ready")
                rest.append(time.perf_counter() - t)

            async def one_grpc() -> None:
                t = time.perf_counter()
                await check(health_pb2.HealthCheckRequest(), timeout=60)
                grpc_.append(time.perf_counter() - t)

            tasks = []
            due = time.perf_counter()
            while not stop.is_set():
                tasks += [asyncio.create_task(one_rest()), asyncio.create_task(one_grpc())]
                due += PROBE_PERIOD_S
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
            await asyncio.gather(*tasks)
        return rest, grpc_

    out.put(asyncio.run(run()))


def _health(server: Any, during: Callable[[], None]) -> tuple[float, float, int]:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    stop, out = ctx.Event(), ctx.Queue()
    proc = ctx.Process(target=_probe, args=(server.http_url, server.grpc_target, stop, out))
    proc.start()
    try:
        time.sleep(2.0)  # the probe is polling
        during()
    finally:
        stop.set()
        rest, grpc_ = out.get(timeout=120)
        proc.join(timeout=60)
    return common.pct(rest, 99), common.pct(grpc_, 99), len(rest)


def _memory(server: Any, n: int, seed: int) -> list[str]:
    import httpx
    import orjson

    q = common.queries(n, seed)
    bodies = [(q.astype("<f4").tobytes(), {"content-type": RAW, "accept": RAW})] * 2
    bodies += [
        (orjson.dumps({"queries": q.astype(np.float64).round(5).tolist()}), {"content-type": "application/json"})
    ] * 2
    pid = server.proc.pid
    times: list[float] = []

    def big() -> None:
        with httpx.Client(base_url=server.http_url, timeout=600) as client:
            for body, headers in bodies:
                t = time.perf_counter()
                with client.stream("POST", "/v1/trajectories", content=body, headers=headers) as r:
                    r.raise_for_status()
                    for _ in r.iter_bytes():
                        pass
                times.append(time.perf_counter() - t)

    time.sleep(1.0)
    idle = rss_mb(pid)
    idle_rest, idle_grpc, _ = _health(server, lambda: time.sleep(2.0))
    rest, grpc_, polls = _health(server, big)
    peak = rss_mb(pid, "VmHWM")
    time.sleep(3.0)
    after = rss_mb(pid)
    common.log(f"  memory: idle {idle:.0f} MB, peak +{peak - idle:.0f}, after +{after - idle:.0f}; health p99 "
               f"REST {rest:.1f} ms, gRPC {grpc_:.1f} ms")  # fmt: skip

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    lines = ["", f"Maximum-size requests: {n:,} queries, twice raw float32 and twice JSON "
             f"({len(bodies[2][0]) / 1e6:.1f} MB body), back to back; {polls} REST health checks.", ""]  # fmt: skip
    lines += common.table(["figure", "value", "target"], [
        ["server RSS idle", f"{idle:.0f} MB", ""],
        ["peak above idle (VmHWM)", f"{peak - idle:.0f} MB",
         f"<= {TARGET_PEAK_MB:.0f} MB: {verdict(peak - idle <= TARGET_PEAK_MB)}"],
        ["3 s after, above idle", f"{after - idle:.0f} MB",
         f"<= {TARGET_AFTER_MB:.0f} MB: {verdict(after - idle <= TARGET_AFTER_MB)}"],
        ["request time raw / JSON (s, each)", " / ".join(f"{t:.2f}" for t in times), ""],
        ["REST health p99, idle / during", f"{common.fmt(idle_rest)} / {common.fmt(rest)} ms",
         f"<= {TARGET_HEALTH_MS:.0f} ms: {verdict(rest <= TARGET_HEALTH_MS)}"],
        ["gRPC health p99, idle / during", f"{common.fmt(idle_grpc)} / {common.fmt(grpc_)} ms",
         f"<= {TARGET_HEALTH_MS:.0f} ms: {verdict(grpc_ <= TARGET_HEALTH_MS)}"],
        ["health p99 during / idle", f"REST {rest / idle_rest:.2f}x, gRPC {grpc_ / idle_grpc:.2f}x", ""],
    ])  # fmt: skip
    return lines


def _big_grpc_calls(server: Any, n: int, seed: int, calls: int) -> dict[str, Any]:
    """Health idle and during ``calls`` gRPC ``Predict`` calls of ``n`` queries, back to back (one channel)."""
    import grpc

    from mp_rbfn.service.clients.grpc_client import channel_options, predict_request
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

    request = predict_request(common.queries(n, seed))
    times: list[float] = []
    sizes: list[int] = []
    with grpc.insecure_channel(server.grpc_target, options=channel_options()) as channel:
        stub = mpgrpc.MotionPrimitivesStub(channel)
        stub.Predict(predict_request(common.queries(10, seed)), timeout=60)  # connected, sessions loaded

        def big() -> None:
            for _ in range(calls):
                t = time.perf_counter()
                answer = stub.Predict(request, timeout=600)
                times.append(time.perf_counter() - t)
                if answer.n != n:
                    raise RuntimeError(f"{answer.n} trajectories for {n} queries")
                sizes.append(answer.ByteSize())

        idle_rest, idle_grpc, _ = _health(server, lambda: time.sleep(2.0))
        rest, grpc_, polls = _health(server, big)
    common.log(f"  gRPC answers of {n:,} queries: health p99 idle / during REST {idle_rest:.1f} / {rest:.1f} ms, "
               f"gRPC {idle_grpc:.1f} / {grpc_:.1f} ms")  # fmt: skip
    return {"n": n, "calls": calls, "mb": max(sizes) / 1e6, "times": times, "polls": polls,
            "idle_rest": idle_rest, "rest": rest, "idle_grpc": idle_grpc, "grpc": grpc_}  # fmt: skip


def _refused_above(server: Any, cap: int, seed: int) -> str:
    """The status and message of one ``Predict`` of ``cap + 1`` queries (the server must refuse it)."""
    import grpc

    from mp_rbfn.service.clients.grpc_client import channel_options, predict_request
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

    with grpc.insecure_channel(server.grpc_target, options=channel_options()) as channel:
        try:
            mpgrpc.MotionPrimitivesStub(channel).Predict(predict_request(common.queries(cap + 1, seed)), timeout=60)
        except grpc.RpcError as exc:
            return f"{exc.code().name}: {exc.details()}"
    raise RuntimeError(f"a Predict of {cap + 1} queries was answered; the cap is {cap}")


def _big_grpc(n: int, seed: int, calls: int, rounds: int, threads: int) -> list[str]:
    """Maximum-size gRPC answers before and after ``--grpc-max-answer-queries``: a server answering ``n`` queries
    a message (``--grpc-max-answer-queries n``, as every server did before the cap) and one with the shipped cap
    (``ServeSettings``' default, the environment's ``MPRBFN_GRPC_MAX_ANSWER_QUERIES`` if set: what the server
    reads), answering the same ``calls * n`` trajectories in answers of the cap. Both servers run for the whole
    measurement, measured in turn (the other idle), ``rounds`` times, order flipped every round; ``threads``
    onnxruntime threads each (1: the event loop keeps a core of the 2 while onnxruntime runs, as in
    tests/service/test_limits.py, so health measures the loop's own stalls more than the CPU's)."""
    from mp_rbfn.service.settings import ServeSettings

    cap = ServeSettings.load().grpc_max_answer_queries
    cap_calls = max(1, round(calls * n / cap))
    runs: dict[str, list[dict[str, Any]]] = {"before": [], "after": []}
    threads_flag = ("--threads", str(threads))  # the last --threads wins over start_server's
    with (
        common.start_server("--grpc-max-answer-queries", str(n), *threads_flag) as before,
        common.start_server(*threads_flag) as after,
    ):
        refusal = _refused_above(after, cap, seed)
        common.log(f"  a Predict of {cap + 1:,} queries: {refusal[:120]}")
        for r in range(rounds):
            order = [("before", before, n, calls), ("after", after, cap, cap_calls)]
            for label, server, size, count in order if r % 2 == 0 else order[::-1]:
                runs[label].append(_big_grpc_calls(server, size, seed, count))

    def verdict(ok: bool) -> str:
        return "met" if ok else "**not met**"

    rows = []
    for label, server_flags in (("before", f"--grpc-max-answer-queries {n}"), ("after", "the default cap")):
        for i, m in enumerate(runs[label]):
            rows.append([label, server_flags, i + 1, f"{m['calls']} x {m['n']:,} ({m['mb']:.1f} MB)",
                         common.fmt(float(np.median(m["times"]))),
                         f"{common.fmt(m['idle_rest'])} / {common.fmt(m['rest'])}",
                         f"{common.fmt(m['idle_grpc'])} / {common.fmt(m['grpc'])}",
                         verdict(max(m["rest"], m["grpc"]) <= TARGET_HEALTH_MS)])  # fmt: skip
    lines = ["", f"Maximum-size gRPC answers, before and after the answer cap (`--grpc-max-answer-queries`, "
             f"{cap:,} queries here): {calls * n:,} trajectories per measurement as unary `Predict` calls back to "
             f"back, {calls} answers of {n:,} queries from a server allowing them, {cap_calls} of {cap:,} from one "
             f"with the cap; `--threads {threads}`; both servers up throughout, measured in turn, order flipped "
             f"every round; health probed every {PROBE_PERIOD_S * 1e3:.0f} ms (REST and gRPC, open loop) from another "
             "process. A Predict of "
             f"{cap + 1:,} queries to the capped server: `{refusal.split('. ')[0]}`.", ""]  # fmt: skip
    head = ["server", "flags", "round", "answers", "call p50 s", "REST health p99 idle / during ms",
            "gRPC health p99 idle / during ms", f"<= {TARGET_HEALTH_MS:.0f} ms during"]  # fmt: skip
    lines += common.table(head, rows)
    for label in ("before", "after"):
        worst = max(max(m["rest"], m["grpc"]) for m in runs[label])
        median = float(np.median([max(m["rest"], m["grpc"]) for m in runs[label]]))
        lines.append(f"- {label}: health p99 during (the worse of REST and gRPC) median over rounds "
                     f"{common.fmt(median)} ms, worst {common.fmt(worst)} ms; gRPC p99s "
                     f"{', '.join(common.fmt(m['grpc']) for m in runs[label])} ms")  # fmt: skip
    return lines


async def _load(
    call: Callable[[], Awaitable[bool]], concurrency: int, seconds: float, max_requests: int
) -> dict[str, Any]:
    """``concurrency`` workers calling ``call`` back to back until ``seconds`` or ``max_requests`` in all."""
    latencies: list[float] = []
    errors = 0
    started = 0
    deadline = time.perf_counter() + seconds

    async def worker() -> None:
        nonlocal errors, started
        while started < max_requests and time.perf_counter() < deadline:
            started += 1
            t = time.perf_counter()
            ok = await call()
            latencies.append(time.perf_counter() - t)
            errors += not ok

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(concurrency)))
    elapsed = time.perf_counter() - start
    return {"requests": len(latencies), "errors": errors, "rps": len(latencies) / elapsed,
            "p50": common.pct(latencies, 50), "p99": common.pct(latencies, 99)}  # fmt: skip


async def _measure(server: Any, q: np.ndarray, seconds: float, max_requests: int) -> list[list[object]]:
    import grpc
    import httpx

    from mp_rbfn.service.clients.grpc_client import predict_request
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

    body = q.astype("<f4").tobytes()
    expected = len(q) * 31 * 5 * 4
    rows: list[list[object]] = []
    limits = httpx.Limits(max_connections=max(CONCURRENCY), max_keepalive_connections=max(CONCURRENCY))
    async with (
        httpx.AsyncClient(base_url=server.http_url, timeout=60, limits=limits) as http,
        grpc.aio.insecure_channel(server.grpc_target) as channel,
    ):
        stub = mpgrpc.MotionPrimitivesStub(channel)
        request = predict_request(q)

        async def rest() -> bool:
            r = await http.post("/v1/trajectories", content=body, headers={"content-type": RAW, "accept": RAW})
            return r.status_code == 200 and len(r.content) >= expected

        async def grpc_call() -> bool:
            try:
                response = await stub.Predict(request, timeout=60)
            except grpc.aio.AioRpcError:
                return False
            return response.n == len(q)

        for name, call in (("rest-binary", rest), ("grpc-unary", grpc_call)):
            await _load(call, 8, min(seconds, 1.0), 50)  # warm-up: connections open, sessions hot
            for c in CONCURRENCY:
                r = await _load(call, c, seconds, max_requests)
                common.log(
                    f"  {name:11s} c={c:3d}: {r['rps']:8.1f} req/s, p50 {r['p50']:.2f} ms, p99 {r['p99']:.2f} ms"
                )
                rows.append([name, c, r["requests"], r["errors"], common.fmt(r["rps"], 1), common.fmt(r["p50"]),
                             common.fmt(r["p99"]), common.count(r["rps"] * len(q))])  # fmt: skip
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = common.parser("bench_load.py", (__doc__ or "").split("\n")[0])
    p.add_argument("--cell-s", type=float, default=4.0, help="seconds of load per transport and concurrency")
    p.add_argument("--max-requests", type=int, default=20_000, help="most requests per transport and concurrency")
    p.add_argument("--queries", type=int, default=50, help="queries per request")
    p.add_argument("--big", type=int, default=100_000, help="queries of the maximum-size requests (memory, health)")
    p.add_argument("--parts", default="load,memory", help="what to run, of load, memory and grpc-big (comma-separated)")
    p.add_argument("--big-calls", type=int, default=3, help="gRPC calls of --big queries of --parts grpc-big")
    p.add_argument("--big-rounds", type=int, default=2, help="before / after rounds of --parts grpc-big")
    p.add_argument("--big-threads", type=int, default=common.SERVER_THREADS,
                   help="onnxruntime threads of the --parts grpc-big servers")  # fmt: skip
    args = p.parse_args(argv)
    parts = set(args.parts.split(","))
    if not parts or parts - {"load", "memory", "grpc-big"}:
        p.error(f"--parts: unknown {sorted(parts - {'load', 'memory', 'grpc-big'})}")
    seconds, max_requests = (0.3, 200) if args.quick else (args.cell_s, args.max_requests)
    q = common.queries(args.queries, args.seed)
    big = 10_000 if args.quick else args.big
    rows: list[list[object]] = []
    memory: list[str] = []
    if parts & {"load", "memory"}:
        with common.start_server() as server:
            rows = asyncio.run(_measure(server, q, seconds, max_requests)) if "load" in parts else []
            memory = _memory(server, big, args.seed) if "memory" in parts else []
    if "grpc-big" in parts:  # its own two servers (before / after the answer cap)
        memory += _big_grpc(big, args.seed, args.big_calls, 1 if args.quick else args.big_rounds, args.big_threads)
    lines = common.header(argv, args.quick, ["httpx", "grpc", "onnxruntime", "uvicorn"])
    if "load" not in parts:
        return common.finish(args, "bench_load", [*lines, *memory])
    lines += [
        f"Server: `mp-rbfn serve --threads {common.SERVER_THREADS}` (defaults). {args.queries}-query requests, "
        f"C always outstanding, each cell up to {seconds:g} s or {max_requests:,} requests; the client runs on the "
        "same 2 cores. "
        "*errors*: answers other than 200 / OK (the concurrency limit answers 503 / RESOURCE_EXHAUSTED).",
        "",
    ]
    lines += common.table(["transport", "concurrency", "requests", "errors", "req/s", "p50 ms", "p99 ms",
                           "trajectories/s"], rows)  # fmt: skip
    scale = []
    for name in ("rest-binary", "grpc-unary"):
        by_c = {int(str(r[1])): float(str(r[4])) for r in rows if r[0] == name}
        scale.append(f"{name} {by_c[max(CONCURRENCY)] / by_c[1]:.2f}x" if by_c.get(1) else f"{name} n/a")
    lines += ["", f"req/s at concurrency {max(CONCURRENCY)} / at 1: " + ", ".join(scale) + "."]
    lines += memory
    return common.finish(args, "bench_load", lines)


if __name__ == "__main__":
    sys.exit(main())
