"""Benchmark of the serving stack (README "Serving"): bare inference, end-to-end latency, throughput.

One run measures, on the same seeded in-domain queries (``mp_rbfn.training.learning.export.random_domain_queries``):

1. bare inference of the default model (models/mp-rbfn/1) at 50 / 3 500 / 13 000 trajectories (the
   paper's Table IV sizes): onnxruntime (intra-op threads 1 and 2) against PyTorch eager
   (``torch.set_num_threads`` 1 and 2, ``torch.inference_mode``), median and p90, ratio ort/torch, and
   onnxruntime's per-operator profile at the largest size;
2. end-to-end latency p50/p99 of sequential requests against a real server subprocess on loopback
   (``mp-rbfn serve --threads 2``): REST JSON both ways, REST via ``RestClient`` as configured by
   default (JSON request below 256 queries, raw float32 answer), REST raw float32 both ways, gRPC unary
   (``GrpcClient.predict``) and gRPC streaming (one ``GrpcClient.stream()`` session); each split into
   the server's own time (its ``/metrics`` histograms), server and client CPU time per request, plus the
   in-process cost of each (de)serialisation step and the round-trip floor of each protocol;
3. throughput (trajectories/s, requests/s) of 50-query requests at concurrency 1 / 8 / 32, REST raw
   (``httpx.AsyncClient``) and gRPC unary (``grpc.aio``), against a server with dynamic batching
   (``--batching``) and one started with ``--no-batching`` (the default), interleaved A-B-B-A;
4. sustained throughput of 13 000-query requests back to back over one gRPC stream;
5. a markdown report with pass/fail against the targets, printed and optionally written into
   ``docs/benchmarks.md`` (its own section only).

Run from the repository root::

    .venv/bin/python benchmarks/bench_service.py --out-md docs/benchmarks.md
    .venv/bin/python benchmarks/bench_service.py --quick        # a short smoke run (~1 min)
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import functools
import gc
import json
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER, validate_queries
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.core.sessions import make_session

REPO = Path(__file__).resolve().parent.parent
SECTION_HEADING = "## Service"
MODEL_DIR = Path("models")  # the registry served (relative to the repository root)
MODEL_NAME = "mp-rbfn"
MODEL_VERSION = 1
TORCH_WEIGHTS = Path("runs/default/model.pt")

SIZES = (50, 3500, 13000)
PAPER_CPU_MS = {50: 0.10, 3500: 5.1, 13000: 31.4}  # paper Table IV, CPU, 16 cores
THREADS = (1, 2)
SERVER_THREADS = 2
CONCURRENCY = (1, 8, 32)
SMALL = 50  # queries per request in the throughput runs
STREAM_N = 13000  # queries per request in the sustained-stream run
TRAJ_FLOATS = N_NODES * len(STATE_ORDER)

# Targets (2 cores)
TARGET_BARE_LARGE_MS = 30.0  # bare inference of 13 000
TARGET_BARE_SMALL_MS = 0.15  # bare inference of 50
TARGET_REST_SMALL_MS = 2.0  # REST p50 for 50 trajectories
TARGET_GRPC_RATIO = 2.0  # gRPC round trip of 13 000 <= 2x bare inference
TARGET_STREAM_TPS = 100_000.0  # trajectories/s sustained over one gRPC stream

# Background jobs that load the CPUs (pgrep -f, extended regex): training, and its siblings evaluate / generate.
_BUSY_PATTERN = "mp-rbfn (train|evaluate|generate)"


@dataclass(frozen=True)
class Budget:
    """Time per measured cell (seconds) and repeat bounds."""

    bare_s: float  # per engine, thread count and size (split in two blocks)
    e2e_s: float  # per transport and size
    min_reps: int
    max_reps: int
    load_s: float  # per throughput cell (and round)
    load_warmup_s: float
    rounds: int  # throughput rounds (A-B, then B-A, ...)
    stream_s: float
    micro_s: float  # per in-process serialisation step


FULL = Budget(
    bare_s=2.0,
    e2e_s=3.0,
    min_reps=30,
    max_reps=5000,
    load_s=2.5,
    load_warmup_s=0.5,
    rounds=2,
    stream_s=5.0,
    micro_s=0.5,
)
QUICK = Budget(
    bare_s=0.2, e2e_s=0.2, min_reps=3, max_reps=200, load_s=0.4, load_warmup_s=0.1, rounds=1, stream_s=0.5, micro_s=0.05
)


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# Timing helpers
# ----------------------------------------------------------------------------------------------
def repeat(fn: Callable[[], object], budget_s: float, min_reps: int, max_reps: int, warmup: int = 3) -> np.ndarray:
    """Seconds of ``fn()`` over as many calls as fit in ``budget_s`` (within [min_reps, max_reps])."""
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    fn()
    estimate = time.perf_counter() - start
    reps = int(np.clip(budget_s / max(estimate, 1e-7), min_reps, max_reps))
    out = np.empty(reps)
    out[0] = estimate  # a timed call like the others (so every call made here is a sample)
    for i in range(1, reps):
        start = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - start
    return out


def pct(seconds: np.ndarray, q: float) -> float:
    """Percentile in ms."""
    return float(np.percentile(seconds, q)) * 1e3 if len(seconds) else float("nan")


def _ms(value: float, digits: int = 2) -> str:
    if not np.isfinite(value):
        return "n/a"
    if abs(value) < 1 and digits < 3:
        return f"{value:.3f}"
    return f"{value:.{digits}f}"


def _k(value: float) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:,.0f}"


def _pass(ok: bool) -> str:
    return "pass" if ok else "**FAIL**"


def training_jobs() -> list[str]:
    """Command lines of running background jobs (``pgrep -af _BUSY_PATTERN``)."""
    try:
        out = subprocess.run(["pgrep", "-af", _BUSY_PATTERN], capture_output=True, text=True).stdout
    except OSError:
        return []
    mine = str(os.getpid())
    return [line for line in out.splitlines() if line.strip() and line.split()[0] != mine]


def wait_for_idle(max_minutes: float, poll_s: float = 30.0) -> tuple[bool, float]:
    """Poll until no training job runs, up to ``max_minutes``; returns (idle, minutes waited)."""
    start = time.monotonic()
    while training_jobs():
        waited = (time.monotonic() - start) / 60
        if waited >= max_minutes:
            return False, waited
        log(
            f"  background job(s) running ({len(training_jobs())}); waited {waited:.1f} min, polling every {poll_s:g} s"
        )
        time.sleep(poll_s)
    return True, (time.monotonic() - start) / 60


# ----------------------------------------------------------------------------------------------
# The server subprocess
# ----------------------------------------------------------------------------------------------
@dataclass
class Server:
    proc: subprocess.Popen[str]
    http_url: str
    grpc_target: str
    log_lines: list[str] = field(default_factory=list)

    def cpu_s(self) -> float:
        """User + system CPU seconds of the server process so far (all its threads)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def stop(self, timeout: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


# The experiment server: ``mp-rbfn serve`` with TCP_NODELAY set on its REST listening socket (Linux copies it
# to the accepted connections), whatever mp_rbfn.service.server._listen does. asyncio only sets TCP_NODELAY itself on
# sockets whose proto is IPPROTO_TCP, and a socket made as socket.socket(family, SOCK_STREAM) has proto 0 (the
# server shipped so until commit 52e9a56); the patch lives in this launcher, so the server as shipped is measured
# beside it.
_NODELAY_LAUNCHER = """
import socket, sys
import mp_rbfn.service.server as server
_listen = server._listen
def listen_nodelay(host, port):
    sock = _listen(host, port)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock
server._listen = listen_nodelay
from mp_rbfn.cli import main
sys.exit(main(sys.argv[1:]))
"""


def start_server(*extra: str, nodelay: bool = False) -> Server:
    """``mp-rbfn serve`` on loopback, ports picked by the OS (``mp_rbfn.service.launch``, as the tests do);
    ``nodelay``: through the launcher above. The registry poll stays at the server's default 2 s."""
    from mp_rbfn.service.launch import MP_RBFN
    from mp_rbfn.service.launch import start_server as launch

    launcher = ("-c", _NODELAY_LAUNCHER) if nodelay else MP_RBFN
    flags = ("--threads", str(SERVER_THREADS), "--poll-interval-s", "2.0", *extra)
    started = launch(REPO / MODEL_DIR, *flags, launcher=launcher)
    return Server(started.proc, started.http_url, started.grpc_target, started.log)


Scrape = dict[tuple[str, frozenset[tuple[str, str]]], float]
ServerKey = tuple[bool, bool]  # (batching, nodelay launcher)
NODELAY_SUFFIX = "+nodelay"
GRPC_STEPS = (
    "gRPC: client encode (request + serialise)",
    "gRPC: server decode (parse + `frombuffer`)",
    "gRPC: server encode (`tobytes` + message + serialise)",
    "gRPC: client decode (parse + `frombuffer`)",
)


def scrape(http: Any) -> Scrape:
    """The server's /metrics samples: (name, labels) -> value."""
    from prometheus_client.parser import text_string_to_metric_families

    text = http.get("/metrics").text
    out: Scrape = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, frozenset(sample.labels.items()))] = float(sample.value)
    return out


def metric_delta(before: Scrape, after: Scrape, name: str, **labels: str) -> float:
    """Sum over samples of ``name`` whose labels include ``labels``, after minus before."""
    want = set(labels.items())
    total = 0.0
    for (sample, lab), value in after.items():
        if sample == name and want <= lab:
            total += value - before.get((sample, lab), 0.0)
    return total


def histogram_mean_ms(before: Scrape, after: Scrape, name: str, **labels: str) -> tuple[float, int]:
    """(mean in ms, count) of a histogram over the interval between two scrapes."""
    count = metric_delta(before, after, name + "_count", **labels)
    total = metric_delta(before, after, name + "_sum", **labels)
    return (1e3 * total / count if count else float("nan")), int(count)


# ----------------------------------------------------------------------------------------------
# 1. Bare inference
# ----------------------------------------------------------------------------------------------
@dataclass
class Bare:
    times: dict[tuple[str, int, int], np.ndarray]  # (engine "ort" | "torch", threads, n) -> seconds
    parity: float  # max abs difference ort vs torch at the largest size (trained weights only)
    weights: str
    op_profile: list[tuple[str, float]]  # (op type, mean ms per run) at the largest size, SERVER_THREADS
    profile_total_ms: float
    latent: int  # hidden units of the served model
    one_query_ms: dict[int, float]  # threads -> ort median for 1 query: the fixed cost of a call
    spinning: dict[bool, tuple[float, float]]  # allow_spinning -> (run p50 ms, CPU ms per call), calls 5 ms apart
    server_spins: bool  # what make_session sets

    @property
    def gflop(self) -> float:
        """Arithmetic of one call at the largest size: latent layer 5 x K matmul + 5 K elementwise (exp counted
        as one), head K x 155 matmul + ~6 x 155 elementwise."""
        k = self.latent
        return max(SIZES) * (2 * 5 * k + 5 * k + 2 * k * TRAJ_FLOATS + 6 * TRAJ_FLOATS) / 1e9

    def median(self, engine: str, threads: int, n: int) -> float:
        return pct(self.times[(engine, threads, n)], 50)


def load_torch_model(manifest: dict[str, Any]) -> tuple[Any, str]:
    """The trained PyTorch weights of the served model, or a same-shape model with random weights."""
    import torch

    from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
    from mp_rbfn.training.learning.train import load_model

    path = REPO / TORCH_WEIGHTS
    if path.exists():
        return load_model(path), str(TORCH_WEIGHTS)
    arch = {k: v for k, v in manifest["architecture"].items() if k in ModelConfig.__dataclass_fields__}
    torch.manual_seed(0)
    model = TrajectoryModel(ModelConfig(**arch))
    model.eval()
    return model, f"random weights, same config as the manifest ({TORCH_WEIGHTS} missing)"


def _ort_run(session: Any, q: np.ndarray) -> np.ndarray:
    out: np.ndarray = session.run([OUTPUT_NAME], {INPUT_NAME: q})[0]
    return out


def _torch_run(model: Any, q: np.ndarray) -> np.ndarray:
    import torch

    with torch.inference_mode():
        out: np.ndarray = model(torch.from_numpy(q)).numpy()
    return out


def ort_op_profile(onnx_bytes: bytes, q: np.ndarray, threads: int, runs: int) -> tuple[list[tuple[str, float]], float]:
    """Mean ms per run by operator type (onnxruntime's profiler), and the mean total per run."""
    import onnxruntime as ort

    with tempfile.TemporaryDirectory() as tmp:
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(onnx_bytes, sess_options=options, providers=["CPUExecutionProvider"])
        for _ in range(3 + runs):
            session.run([OUTPUT_NAME], {INPUT_NAME: q})
        events = json.loads(Path(session.end_profiling()).read_text())
    runs_seen = [e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"]
    keep = runs_seen[-runs:]
    if not keep:
        return [], float("nan")
    t0 = keep[0]["ts"]
    per_op: dict[str, float] = {}
    for e in events:
        if e.get("cat") == "Node" and str(e.get("name", "")).endswith("_kernel_time") and e["ts"] >= t0:
            op = e.get("args", {}).get("op_name", "?")
            per_op[op] = per_op.get(op, 0.0) + e["dur"] / 1e3 / len(keep)
    total = float(np.mean([e["dur"] for e in keep])) / 1e3
    return sorted(per_op.items(), key=lambda kv: -kv[1]), total


def measure_bare(onnx_bytes: bytes, manifest: dict[str, Any], queries: dict[int, np.ndarray], budget: Budget) -> Bare:
    import torch

    model, weights = load_torch_model(manifest)
    sessions = {t: make_session(onnx_bytes, t) for t in THREADS}
    times: dict[tuple[str, int, int], np.ndarray] = {}
    for n, q in queries.items():
        for t in THREADS:
            torch.set_num_threads(t)
            calls = {
                "ort": functools.partial(_ort_run, sessions[t], q),
                "torch": functools.partial(_torch_run, model, q),
            }
            parts: dict[str, list[np.ndarray]] = {"ort": [], "torch": []}
            # Blocks ort, torch, ort, torch: drift is shared; a pause lets spinning worker threads go idle.
            for _ in range(2):
                for engine, call in calls.items():
                    time.sleep(0.2)
                    parts[engine].append(repeat(call, budget.bare_s / 2, budget.min_reps // 2 + 1, budget.max_reps))
            for engine in calls:
                times[(engine, t, n)] = np.concatenate(parts[engine])
            log(
                f"  n={n} threads={t}: ort {pct(times[('ort', t, n)], 50):.3f} ms, "
                f"torch {pct(times[('torch', t, n)], 50):.3f} ms"
            )
    big = queries[max(queries)]
    parity = float(np.abs(_ort_run(sessions[1], big).astype(np.float64) - _torch_run(model, big)).max())
    if not weights.startswith(str(TORCH_WEIGHTS)):
        parity = float("nan")
    torch.set_num_threads(SERVER_THREADS)
    runs = 20 if budget is FULL else 3
    profile, total = ort_op_profile(onnx_bytes, big, SERVER_THREADS, runs)
    one = queries[min(queries)][:1]
    one_query = {
        t: pct(repeat(functools.partial(_ort_run, sessions[t], one), budget.bare_s / 2, 50, budget.max_reps), 50)
        for t in THREADS
    }
    spinning = {spin: measure_spinning(onnx_bytes, queries[min(queries)], spin, 100 if budget is FULL else 20)
                for spin in (True, False)}  # fmt: skip
    latent = int(manifest["architecture"]["latent"])
    return Bare(times, parity, weights, profile, total, latent, one_query, spinning, server_spins(onnx_bytes))


SPIN_GAP_S = 0.005
SPIN_KEY = "session.intra_op.allow_spinning"


def server_spins(onnx_bytes: bytes) -> bool:
    """Whether sessions from the service's ``make_session`` let idle intra-op threads busy-wait."""
    options = make_session(onnx_bytes, SERVER_THREADS).get_session_options()
    try:
        return bool(options.get_session_config_entry(SPIN_KEY) != "0")
    except RuntimeError:  # not set: onnxruntime's default, spinning allowed
        return True


def measure_spinning(onnx_bytes: bytes, q: np.ndarray, allow: bool, calls: int) -> tuple[float, float]:
    """(run p50 ms, process CPU ms per call) of SERVER_THREADS-thread calls made SPIN_GAP_S apart, with
    onnxruntime's ``session.intra_op.allow_spinning`` on (onnxruntime's default) or off; otherwise the options of
    ``make_session``."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = SERVER_THREADS
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry(SPIN_KEY, "1" if allow else "0")
    session = ort.InferenceSession(onnx_bytes, sess_options=options, providers=["CPUExecutionProvider"])
    for _ in range(5):
        _ort_run(session, q)
    runs = np.empty(calls)
    cpu0 = time.process_time()
    for i in range(calls):
        start = time.perf_counter()
        _ort_run(session, q)
        runs[i] = time.perf_counter() - start
        time.sleep(SPIN_GAP_S)
    cpu = time.process_time() - cpu0
    time.sleep(0.2)
    return pct(runs, 50), 1e3 * cpu / calls


# ----------------------------------------------------------------------------------------------
# 2. End-to-end latency (sequential requests)
# ----------------------------------------------------------------------------------------------
TRANSPORTS: dict[str, tuple[str, str]] = {  # key -> (label, metrics transport label)
    "rest-json": ("REST JSON (JSON both ways, httpx + orjson)", "rest"),
    "rest-client": ("REST `RestClient()` default (JSON request < 256 queries, raw answer)", "rest"),
    "rest-binary": ("REST raw float32 both ways (`RestClient(binary_threshold=0)`)", "rest"),
    "grpc-unary": ("gRPC unary (`GrpcClient.predict`)", "grpc"),
    "grpc-stream": ("gRPC stream (`GrpcClient.stream()`, sequential)", "grpc"),
}


@dataclass
class E2E:
    rtt: np.ndarray  # seconds per request
    core_mean_ms: float  # the server's request latency histogram (validation + inference + framing in the core)
    inference_mean_ms: float  # the server's onnxruntime call histogram
    server_cpu_ms: float  # server CPU per request
    client_cpu_ms: float  # this process' CPU per request
    max_abs_diff: float  # against bare onnxruntime


def _rest_json_call(http: Any, q: np.ndarray) -> np.ndarray:
    import orjson

    response = http.post(
        "/v1/trajectories",
        content=orjson.dumps({"queries": q.tolist()}),
        headers={"Content-Type": "application/json", "Accept": "application/json"},
    )
    response.raise_for_status()
    data = orjson.loads(response.content)
    np.asarray(data["in_domain"], dtype=bool)
    return np.asarray(data["trajectories"], dtype=np.float32)


def _clients(server: Server) -> tuple[dict[str, Callable[[np.ndarray], np.ndarray]], Callable[[], None]]:
    import httpx

    from mp_rbfn.service.clients.grpc_client import GrpcClient
    from mp_rbfn.service.clients.rest_client import RestClient

    http = httpx.Client(base_url=server.http_url, timeout=60)
    rest_default = RestClient(server.http_url, timeout_s=60)
    rest_binary = RestClient(server.http_url, timeout_s=60, binary_threshold=0)
    grpc_client = GrpcClient(server.grpc_target, timeout_s=60)
    stream = grpc_client.stream()
    calls: dict[str, Callable[[np.ndarray], np.ndarray]] = {
        "rest-json": functools.partial(_rest_json_call, http),
        "rest-client": lambda q: rest_default.predict(q).trajectories,
        "rest-binary": lambda q: rest_binary.predict(q).trajectories,
        "grpc-unary": lambda q: grpc_client.predict(q).trajectories,
        "grpc-stream": lambda q: stream.predict(q).trajectories,
    }

    def close() -> None:
        stream.close()
        grpc_client.close()
        rest_binary.close()
        rest_default.close()
        http.close()

    return calls, close


def measure_e2e(
    server: Server,
    keys: Sequence[str],
    queries: dict[int, np.ndarray],
    reference: dict[int, np.ndarray],
    budget: Budget,
    suffix: str = "",
) -> tuple[dict[tuple[str, int], E2E], dict[str, np.ndarray]]:
    """Per (transport + suffix, n): round trips and their split; plus the protocols' round-trip floors."""
    import grpc
    import httpx
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    calls, close = _clients(server)
    metrics_http = httpx.Client(base_url=server.http_url, timeout=60)
    results: dict[tuple[str, int], E2E] = {}
    try:
        for n, q in queries.items():
            for key in keys:
                call, transport = calls[key], TRANSPORTS[key][1]
                diff = float(np.abs(call(q).astype(np.float64) - reference[n]).max())
                for _ in range(2):
                    call(q)
                time.sleep(0.1)
                before, cpu0, ccpu0 = scrape(metrics_http), server.cpu_s(), time.process_time()
                rtt = repeat(functools.partial(call, q), budget.e2e_s, budget.min_reps, budget.max_reps, warmup=0)
                ccpu1, cpu1 = time.process_time(), server.cpu_s()
                after = scrape(metrics_http)
                labels = {"model": MODEL_NAME, "version": str(MODEL_VERSION)}
                core, count = histogram_mean_ms(
                    before, after, "mprbfn_request_latency_seconds", **labels, transport=transport
                )
                inference, _ = histogram_mean_ms(before, after, "mprbfn_inference_seconds", **labels)
                reps = max(len(rtt), 1)
                if count != len(rtt):
                    log(f"  warning: {key} n={n}: server counted {count} requests, client sent {len(rtt)}")
                results[(key + suffix, n)] = E2E(
                    rtt, core, inference, 1e3 * (cpu1 - cpu0) / reps, 1e3 * (ccpu1 - ccpu0) / reps, diff
                )
                log(
                    f"  {key + suffix:12s} n={n:5d}: p50 {pct(rtt, 50):8.3f} ms, p99 {pct(rtt, 99):8.3f} ms "
                    f"(server core {core:.3f} ms, inference {inference:.3f} ms; {len(rtt)} requests)"
                )
        # Floors: the cheapest round trip of each protocol on this machine.
        floors: dict[str, np.ndarray] = {}
        floors["REST GET /v1/models" + suffix] = repeat(
            lambda: metrics_http.get("/v1/models").raise_for_status(), budget.e2e_s, budget.min_reps, budget.max_reps
        )
        if any(TRANSPORTS[key][1] == "grpc" for key in keys):
            with grpc.insecure_channel(server.grpc_target) as channel:
                stub = health_pb2_grpc.HealthStub(channel)
                check = health_pb2.HealthCheckRequest(service="")
                floors["gRPC unary health Check" + suffix] = repeat(
                    lambda: stub.Check(check, timeout=10), budget.e2e_s, budget.min_reps, budget.max_reps
                )
        one = queries[min(queries)][:1]
        for key in keys:
            if key in ("rest-binary", "grpc-unary", "grpc-stream"):
                floors[f"{key}{suffix}, 1 query"] = repeat(
                    functools.partial(calls[key], one), budget.e2e_s, budget.min_reps, budget.max_reps
                )
    finally:
        close()
        metrics_http.close()
    return results, floors


def _serialisation_steps(q: np.ndarray, traj: np.ndarray, domain: InputDomain) -> dict[str, Callable[[], object]]:
    """Each (de)serialisation step of the transports for queries q and their trajectories, as a call."""
    import orjson

    from mp_rbfn.service.clients.grpc_client import predict_request, trajectories_of
    from mp_rbfn.service.core.dataplane import Prediction
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2 as mppb
    from mp_rbfn.service.transports.grpc_server import _prediction, _queries
    from mp_rbfn.service.transports.rest import (
        JSON,
        RAW,
        TrajectoriesBody,
        decode_queries,
        encode_prediction,
        parse_body,
    )

    n = len(q)
    pred = Prediction(MODEL_NAME, MODEL_VERSION, q, traj, domain.contains(q))
    json_body = orjson.dumps({"queries": q.tolist()})
    raw_body = q.tobytes()
    json_answer = bytes(encode_prediction(pred, JSON, False).body)
    raw_answer = bytes(encode_prediction(pred, RAW, False).body)
    grpc_request = predict_request(q).SerializeToString()
    grpc_answer = _prediction(pred, "", False).SerializeToString()

    def core_checks() -> object:
        return domain.contains(validate_queries(q).astype(np.float32))

    def json_client_encode() -> object:
        return orjson.dumps({"queries": q.tolist()})

    def json_server_decode() -> object:
        return validate_queries(parse_body(TrajectoriesBody, json_body).queries)

    def json_server_encode() -> object:
        return encode_prediction(pred, JSON, False)

    def json_client_decode() -> object:
        data = orjson.loads(json_answer)
        return np.asarray(data["trajectories"], dtype=np.float32)

    def raw_server_decode() -> object:
        return validate_queries(decode_queries(raw_body, RAW))

    def raw_server_encode() -> object:
        return encode_prediction(pred, RAW, False)

    def raw_client_decode() -> object:
        return np.frombuffer(raw_answer, dtype="<f4", count=n * TRAJ_FLOATS).reshape(n, N_NODES, 5)

    def grpc_client_encode() -> object:
        return predict_request(q).SerializeToString()

    def grpc_server_decode() -> object:
        return _queries(mppb.PredictRequest.FromString(grpc_request))

    def grpc_server_encode() -> object:
        return _prediction(pred, "", False).SerializeToString()

    def grpc_client_decode() -> object:
        message = mppb.PredictResponse()
        message.ParseFromString(grpc_answer)
        return trajectories_of(message, with_queries=False)

    return {
        "core: validate + float32 + in-domain (server)": core_checks,
        "JSON: client encode (`tolist` + orjson)": json_client_encode,
        "JSON: server decode (orjson + pydantic + validate)": json_server_decode,
        "JSON: server encode (orjson numpy)": json_server_encode,
        "JSON: client decode (orjson + `np.asarray`)": json_client_decode,
        "raw: server decode (`frombuffer` + validate)": raw_server_decode,
        "raw: server encode (`tobytes` + join)": raw_server_encode,
        "raw: client decode (`frombuffer`)": raw_client_decode,
        GRPC_STEPS[0]: grpc_client_encode,
        GRPC_STEPS[1]: grpc_server_decode,
        GRPC_STEPS[2]: grpc_server_encode,
        GRPC_STEPS[3]: grpc_client_decode,
    }


def measure_serialisation(
    queries: dict[int, np.ndarray], reference: dict[int, np.ndarray], manifest: dict[str, Any], budget: Budget
) -> dict[tuple[str, int], float]:
    """Median ms of each (de)serialisation step of the transports, in this process (one core)."""
    domain = InputDomain.from_manifest(manifest.get("input_domain", {}))
    out: dict[tuple[str, int], float] = {}
    for n, q in queries.items():
        steps = _serialisation_steps(q, reference[n].astype(np.float32), domain)
        for step, fn in steps.items():
            out[(step, n)] = pct(repeat(fn, budget.micro_s, 5, budget.max_reps), 50)
    return out


# ----------------------------------------------------------------------------------------------
# 3. Throughput under concurrency, with and without dynamic batching
# ----------------------------------------------------------------------------------------------
@dataclass
class Load:
    requests: int
    seconds: float
    latencies: np.ndarray  # seconds, requests completed in the window
    server_cpu_s: float
    client_cpu_s: float
    total_requests: int  # including the warm-up
    batch_mean: float  # queries per onnxruntime call (server metrics)
    ort_calls: int

    @property
    def rps(self) -> float:
        return self.requests / self.seconds

    @property
    def tps(self) -> float:
        return self.rps * SMALL


async def _drive(
    call: Callable[[], Awaitable[None]], concurrency: int, warmup_s: float, duration_s: float
) -> tuple[int, float, np.ndarray, int]:
    """``concurrency`` workers call back to back; counts completions inside the window after the warm-up."""
    loop = asyncio.get_running_loop()
    start = loop.time()
    t0, t1 = start + warmup_s, start + warmup_s + duration_s
    done: list[tuple[float, float]] = []  # (completion time, latency)

    async def worker() -> None:
        while loop.time() < t1:
            a = loop.time()
            await call()
            b = loop.time()
            done.append((b, b - a))

    await asyncio.gather(*(worker() for _ in range(concurrency)))
    inside = [lat for end, lat in done if t0 <= end <= t1]
    return len(inside), duration_s, np.array(inside), len(done)


async def _rest_load(
    url: str, q: np.ndarray, concurrency: int, warmup_s: float, duration_s: float
) -> tuple[int, float, np.ndarray, int]:
    import httpx

    body = q.tobytes()
    headers = {"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"}
    limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
    async with httpx.AsyncClient(base_url=url, limits=limits, timeout=60) as client:

        async def call() -> None:
            response = await client.post("/v1/trajectories", content=body, headers=headers)
            if response.status_code != 200:
                raise RuntimeError(f"REST answered {response.status_code}: {response.text[:200]}")
            np.frombuffer(response.content, dtype="<f4", count=len(q) * TRAJ_FLOATS)

        return await _drive(call, concurrency, warmup_s, duration_s)


async def _grpc_load(
    target: str, q: np.ndarray, concurrency: int, warmup_s: float, duration_s: float
) -> tuple[int, float, np.ndarray, int]:
    import grpc

    from mp_rbfn.service.clients.grpc_client import channel_options, predict_request, trajectories_of
    from mp_rbfn.service.grpc_gen.mprbfn.v1 import motion_primitives_pb2_grpc as mpgrpc

    request = predict_request(q)
    async with grpc.aio.insecure_channel(target, options=channel_options()) as channel:
        stub = mpgrpc.MotionPrimitivesStub(channel)

        async def call() -> None:
            trajectories_of(await stub.Predict(request, timeout=60), with_queries=False)

        return await _drive(call, concurrency, warmup_s, duration_s)


def measure_load(
    servers: dict[ServerKey, Server], cells: Sequence[tuple[str, bool]], q: np.ndarray, budget: Budget
) -> dict[tuple[str, int, bool], Load]:
    """Per (transport [+ NODELAY_SUFFIX], concurrency, batching): pooled over the rounds (A-B, B-A, ...).
    ``cells``: (transport, nodelay server) pairs."""
    import httpx

    metrics_http = {k: httpx.Client(base_url=s.http_url, timeout=60) for k, s in servers.items()}
    runs: dict[tuple[str, int, bool], list[Load]] = {}
    try:
        for transport, nodelay in cells:
            name = transport + (NODELAY_SUFFIX if nodelay else "")
            for concurrency in CONCURRENCY:
                for r in range(budget.rounds):
                    for batching in (True, False) if r % 2 == 0 else (False, True):
                        server, http = servers[(batching, nodelay)], metrics_http[(batching, nodelay)]
                        before, cpu0, ccpu0 = scrape(http), server.cpu_s(), time.process_time()
                        if transport == "rest-binary":
                            coro = _rest_load(server.http_url, q, concurrency, budget.load_warmup_s, budget.load_s)
                        else:
                            coro = _grpc_load(server.grpc_target, q, concurrency, budget.load_warmup_s, budget.load_s)
                        requests, seconds, latencies, total = asyncio.run(coro)
                        ccpu1, cpu1 = time.process_time(), server.cpu_s()
                        after = scrape(http)
                        labels = {"model": MODEL_NAME, "version": str(MODEL_VERSION)}
                        rows = metric_delta(before, after, "mprbfn_inference_batch_queries_sum", **labels)
                        ort_calls = int(metric_delta(before, after, "mprbfn_inference_batch_queries_count", **labels))
                        load = Load(
                            requests,
                            seconds,
                            latencies,
                            cpu1 - cpu0,
                            ccpu1 - ccpu0,
                            total,
                            rows / ort_calls if ort_calls else float("nan"),
                            ort_calls,
                        )
                        runs.setdefault((name, concurrency, batching), []).append(load)
                        log(
                            f"  {name} c={concurrency:2d} batching={'on ' if batching else 'off'} round {r + 1}: "
                            f"{load.tps:10,.0f} traj/s, {load.rps:7,.0f} req/s, p50 {pct(latencies, 50):.2f} ms, "
                            f"{load.batch_mean:.0f} queries per ort call"
                        )
                        time.sleep(0.2)
    finally:
        for client in metrics_http.values():
            client.close()
    merged: dict[tuple[str, int, bool], Load] = {}
    for key, loads in runs.items():
        calls = sum(x.ort_calls for x in loads)
        merged[key] = Load(
            sum(x.requests for x in loads),
            sum(x.seconds for x in loads),
            np.concatenate([x.latencies for x in loads]),
            sum(x.server_cpu_s for x in loads),
            sum(x.client_cpu_s for x in loads),
            sum(x.total_requests for x in loads),
            sum(x.batch_mean * x.ort_calls for x in loads) / calls if calls else float("nan"),
            calls,
        )
        if len(loads) > 1:
            spread = [x.tps for x in loads]
            log(f"  {key}: rounds {', '.join(f'{s:,.0f}' for s in spread)} traj/s")
    return merged


# ----------------------------------------------------------------------------------------------
# 4. Sustained throughput over one gRPC stream
# ----------------------------------------------------------------------------------------------
@dataclass
class Sustained:
    requests: int
    seconds: float
    rtt: np.ndarray
    core_mean_ms: float
    inference_mean_ms: float
    server_cpu_s: float
    client_cpu_s: float

    @property
    def tps(self) -> float:
        return self.requests * STREAM_N / self.seconds


def measure_stream(server: Server, q: np.ndarray, duration_s: float) -> Sustained:
    import httpx

    from mp_rbfn.service.clients.grpc_client import GrpcClient

    with httpx.Client(base_url=server.http_url, timeout=60) as http, GrpcClient(server.grpc_target, 60) as client:
        with client.stream() as stream:
            for _ in range(3):
                stream.predict(q)
            before, cpu0, ccpu0 = scrape(http), server.cpu_s(), time.process_time()
            rtt: list[float] = []
            start = time.perf_counter()
            while time.perf_counter() - start < duration_s:
                a = time.perf_counter()
                stream.predict(q)
                rtt.append(time.perf_counter() - a)
            seconds = time.perf_counter() - start
            ccpu1, cpu1 = time.process_time(), server.cpu_s()
        after = scrape(http)
    labels = {"model": MODEL_NAME, "version": str(MODEL_VERSION)}
    core, _ = histogram_mean_ms(before, after, "mprbfn_request_latency_seconds", **labels, transport="grpc")
    inference, _ = histogram_mean_ms(before, after, "mprbfn_inference_seconds", **labels)
    return Sustained(len(rtt), seconds, np.array(rtt), core, inference, cpu1 - cpu0, ccpu1 - ccpu0)


# ----------------------------------------------------------------------------------------------
# 5. Report
# ----------------------------------------------------------------------------------------------
def machine_info() -> dict[str, str]:
    import fastapi
    import grpc
    import httpx
    import onnxruntime
    import torch
    import uvicorn

    cpu = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    extras = []
    for name in ("uvloop", "httptools"):
        try:
            __import__(name)
            extras.append(f"{name} installed")
        except ImportError:
            extras.append(f"no {name}")
    return {
        "nproc": str(os.cpu_count()),
        "cpu": cpu,
        "os": f"{platform.system()} {platform.release()} {platform.machine()}",
        "versions": (
            f"Python {platform.python_version()}, onnxruntime {onnxruntime.__version__}, torch {torch.__version__}, "
            f"grpcio {grpc.__version__}, fastapi {fastapi.__version__}, uvicorn {uvicorn.__version__} "
            f"({', '.join(extras)}: asyncio loop, h11 HTTP parser), httpx {httpx.__version__}, NumPy {np.__version__}"
        ),
    }


def utc_date() -> str:
    try:
        return subprocess.run(["date", "-u"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return dt.datetime.now(dt.UTC).strftime("%a %b %d %H:%M:%S UTC %Y")


def command_line(argv: Sequence[str]) -> str:
    rel = os.path.relpath(sys.executable)
    script = os.path.relpath(sys.argv[0]) if sys.argv and sys.argv[0] else "benchmarks/bench_service.py"
    return shlex.join([rel if not rel.startswith("..") else sys.executable, script, *argv])


@dataclass
class Context:
    date: str
    machine: dict[str, str]
    load_start: str
    load_end: str
    jobs_start: list[str]
    jobs_end: list[str]
    waited_min: float
    wall_s: float


@dataclass
class Results:
    bare: Bare
    e2e: dict[tuple[str, int], E2E]
    floors: dict[str, np.ndarray]
    serial: dict[tuple[str, int], float]
    load: dict[tuple[str, int, bool], Load]
    stream: Sustained


@dataclass(frozen=True)
class Target:
    kind: str
    name: str
    measured: str
    ok: bool


def targets(res: Results) -> list[Target]:
    big, small = max(SIZES), min(SIZES)
    b = res.bare
    bare_big, bare_small = b.median("ort", SERVER_THREADS, big), b.median("ort", SERVER_THREADS, small)
    other = next(t for t in THREADS if t != SERVER_THREADS)
    out = [
        Target(
            "bare-large",
            f"bare inference of {big:,} <= {TARGET_BARE_LARGE_MS:g} ms (ort median, {SERVER_THREADS} threads)",
            f"{bare_big:.2f} ms ({other} thread: {b.median('ort', other, big):.2f} ms)",
            bare_big <= TARGET_BARE_LARGE_MS,
        ),
        Target(
            "bare-small",
            f"bare inference of {small} <= {TARGET_BARE_SMALL_MS:g} ms (ort median, {SERVER_THREADS} threads)",
            f"{bare_small:.3f} ms ({other} thread: {b.median('ort', other, small):.3f} ms)",
            bare_small <= TARGET_BARE_SMALL_MS,
        ),
    ]
    for key in ("rest-binary", "rest-client", "rest-json"):
        p50 = pct(res.e2e[(key, small)].rtt, 50)
        measured = f"{p50:.2f} ms"
        if (key + NODELAY_SUFFIX, small) in res.e2e:
            measured += f" (server with TCP_NODELAY: {pct(res.e2e[(key + NODELAY_SUFFIX, small)].rtt, 50):.2f} ms)"
        out.append(
            Target(
                "rest",
                f"REST p50 for {small} trajectories <= {TARGET_REST_SMALL_MS:g} ms: {key}",
                measured,
                p50 <= TARGET_REST_SMALL_MS,
            )
        )
    for key in ("grpc-unary", "grpc-stream"):
        p50 = pct(res.e2e[(key, big)].rtt, 50)
        ratio = p50 / bare_big
        out.append(
            Target(
                "grpc",
                f"gRPC round trip of {big:,} <= {TARGET_GRPC_RATIO:g}x bare inference: {key}",
                f"p50 {p50:.2f} ms = {ratio:.2f}x bare ({bare_big:.2f} ms; the server's own onnxruntime call in these "
                f"requests: {res.e2e[(key, big)].inference_mean_ms:.2f} ms mean)",
                ratio <= TARGET_GRPC_RATIO,
            )
        )
    s = res.stream
    out.append(
        Target(
            "stream",
            f">= {TARGET_STREAM_TPS:,.0f} trajectories/s sustained over one gRPC stream",
            f"{s.tps:,.0f} /s ({STREAM_N:,} a request, {s.requests} requests in {s.seconds:.1f} s)",
            s.tps >= TARGET_STREAM_TPS,
        )
    )
    return out


def _label(key: str) -> str:
    if key.endswith(NODELAY_SUFFIX):
        return TRANSPORTS[key.removesuffix(NODELAY_SUFFIX)][0] + ", **server with TCP_NODELAY** (experiment)"
    return TRANSPORTS[key][0]


def batching_verdict(res: Results) -> list[str]:
    """Ratios with/without batching per transport and concurrency, and what they say."""
    lines: list[str] = []
    names = list(dict.fromkeys(name for name, _, _ in res.load))
    for name in names:
        ratios = {c: res.load[(name, c, True)].tps / res.load[(name, c, False)].tps for c in CONCURRENCY}
        calls = {c: res.load[(name, c, True)].batch_mean for c in CONCURRENCY}
        parts = [f"concurrency {c}: {ratios[c]:.2f}x ({calls[c]:.0f} queries per ort call)" for c in CONCURRENCY]
        top = max(CONCURRENCY)
        if ratios[top] >= 1.1:
            verdict = f"batching helps under load ({ratios[top]:.2f}x at concurrency {top})"
        elif ratios[top] <= 0.9:
            verdict = f"batching costs throughput ({ratios[top]:.2f}x at concurrency {top})"
        else:
            verdict = f"no measurable difference (within ±10 % at concurrency {top})"
        lines.append(f"- {name}: with/without batching {'; '.join(parts)}: {verdict}.")
    return lines


def load_notes(res: Results) -> list[str]:
    """A measured remark where throughput falls as concurrency rises (what the CPU columns show)."""
    out: list[str] = []
    lo, hi = CONCURRENCY[-2], CONCURRENCY[-1]
    for name in dict.fromkeys(name for name, _, _ in res.load):
        a, b = res.load[(name, lo, False)], res.load[(name, hi, False)]
        if b.tps < 0.8 * a.tps:

            def per(x: Load, cpu: float) -> float:
                return 1e3 * cpu / max(x.total_requests, 1)

            cpu = {
                "server": (per(a, a.server_cpu_s), per(b, b.server_cpu_s)),
                "client": (per(a, a.client_cpu_s), per(b, b.client_cpu_s)),
            }
            rising = [side for side, (x, y) in cpu.items() if y > 1.25 * x]
            why = (
                f"more connections cost more CPU per request in the {' and the '.join(rising)}"
                if rising
                else "CPU per request does not explain it"
            )
            out.append(
                f"- {name}: throughput at concurrency {hi} is {b.tps / a.tps:.2f}x that at {lo} (batching off; p99 "
                f"{pct(b.latencies, 99):.0f} ms); CPU per request "
                + ", ".join(f"{side} {x:.2f} -> {y:.2f} ms" for side, (x, y) in cpu.items())
                + f": {why} (not a target here; not investigated further)."
            )
    return out


def render_report(args: argparse.Namespace, argv: Sequence[str], res: Results, ctx: Context) -> str:
    b = res.bare
    big = max(SIZES)
    m = ctx.machine
    busy = bool(ctx.jobs_start or ctx.jobs_end)
    lines: list[str] = [
        SECTION_HEADING,
        "",
        f"- Command: `{command_line(argv)}`"
        + (" (quick mode: few repeats, figures not meaningful)" if args.quick else ""),
        f"- Date: {ctx.date}; the run took {ctx.wall_s / 60:.1f} min",
        f"- Machine: {m['nproc']} CPUs ({m['cpu']}), {m['os']}",
        f"- Libraries: {m['versions']}",
        f"- Load: 1-min load average {ctx.load_start} at the start, {ctx.load_end} at the end; background "
        f'jobs (`pgrep -f "{_BUSY_PATTERN}"`) '
        + (
            f"**were running** ({len(ctx.jobs_start)} at the start, {len(ctx.jobs_end)} at the end, after waiting "
            f"{ctx.waited_min:.0f} min): the figures are taken on a busy machine"
            if busy
            else f"none at the start or the end (waited {ctx.waited_min:.1f} min for them to finish)"
        ),
        f"- Model: `{MODEL_DIR}/{MODEL_NAME}/{MODEL_VERSION}/model.onnx`; PyTorch: {b.weights}. Queries: "
        f"`mp_rbfn.training.learning.export.random_domain_queries(n, seed={args.seed})`, the same arrays "
        "everywhere. Servers: "
        f"`mp-rbfn serve --threads {SERVER_THREADS} --batching` and the same with `--no-batching` (the default), "
        "subprocesses on loopback; clients in this process on the same 2 cores (client CPU competes with the server).",
        "",
        "### Bare inference",
        "",
        "onnxruntime `InferenceSession.run` (the server's `make_session`, intra-op threads 1 / 2) against PyTorch "
        "eager (`torch.set_num_threads` 1 / 2, `torch.inference_mode`, `from_numpy` in and `.numpy()` out), in blocks "
        "ort, torch, ort, torch per cell. ms per call. Paper Table IV (CPU, 16 cores): "
        + " / ".join(f"{PAPER_CPU_MS[n]:g}" for n in SIZES)
        + " ms.",
        "",
        "| trajectories | threads | ort median | ort p90 | torch median | torch p90 | ort/torch (medians) "
        "| ort trajectories/s | repeats (ort / torch) | paper (16 cores) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for n in SIZES:
        for t in THREADS:
            o, tt = b.times[("ort", t, n)], b.times[("torch", t, n)]
            lines.append(
                f"| {n:,} | {t} | {_ms(pct(o, 50), 3)} | {_ms(pct(o, 90), 3)} | {_ms(pct(tt, 50), 3)} "
                f"| {_ms(pct(tt, 90), 3)} | {pct(o, 50) / pct(tt, 50):.2f} | {_k(n / (pct(o, 50) / 1e3))} "
                f"| {len(o)} / {len(tt)} | {PAPER_CPU_MS[n]:g} |"
            )
    lines.append("")
    if np.isfinite(b.parity):
        lines.append(f"ort vs torch on the {big:,} queries: max abs difference {b.parity:.1e}.")
    if b.op_profile:
        prof_total = sum(ms for _, ms in b.op_profile)
        top = ", ".join(f"{op} {ms:.2f} ms ({ms / prof_total:.0%})" for op, ms in b.op_profile[:4])
        lines.append(
            f"onnxruntime's profiler at {big:,} queries, {SERVER_THREADS} threads (mean kernel time per run): {top}; "
            f"all kernels {prof_total:.2f} ms of {b.profile_total_ms:.2f} ms per run (profiling on). The graph does "
            f"about {b.gflop:.1f} GFLOP at {big:,} queries, i.e. "
            f"{b.gflop / (b.median('ort', SERVER_THREADS, big) / 1e3):.0f} GFLOP/s achieved on {SERVER_THREADS} "
            "threads."
        )
    lines.append(
        "Fixed cost of a call (ort, 1 query): "
        + ", ".join(f"{b.one_query_ms[t]:.3f} ms on {t} thread{'s' if t > 1 else ''}" for t in THREADS)
        + "."
    )
    (run_on, cpu_on), (run_off, cpu_off) = b.spinning[True], b.spinning[False]
    lines.append(
        f"Thread spinning: {SERVER_THREADS}-thread sessions, {min(SIZES)}-query calls {SPIN_GAP_S * 1e3:g} ms apart "
        f"(a server answering a request every few ms): with `{SPIN_KEY}=1` (onnxruntime's default) a call takes "
        f"{run_on:.3f} ms (p50) and costs {cpu_on:.2f} ms of process CPU; with `{SPIN_KEY}=0` {run_off:.3f} ms and "
        f"{cpu_off:.2f} ms CPU. The difference is the second intra-op thread busy-waiting for work between calls. "
        f"The service's `make_session` (as imported by this run) {'allows' if b.server_spins else 'disables'} "
        "spinning."
    )
    lines += [
        "",
        "### End-to-end latency (sequential requests, one at a time)",
        "",
        "Round trip in ms of one client call returning numpy arrays (encode, send, server, receive, decode); "
        "each cell is a block of back-to-back requests after warm-up, against the batching server. Max abs "
        f"difference of every answer to bare onnxruntime: {max(e.max_abs_diff for e in res.e2e.values()):.1e}.",
        "",
        "| transport | " + " | ".join(f"{n:,}: p50 | p99" for n in SIZES) + " | requests per size |",
        "|---|" + "---|---|" * len(SIZES) + "---|",
    ]
    keys = list(dict.fromkeys(key for key, _ in res.e2e))
    for key in keys:
        cells = " | ".join(
            f"{_ms(pct(res.e2e[(key, n)].rtt, 50))} | {_ms(pct(res.e2e[(key, n)].rtt, 99))}" for n in SIZES
        )
        counts = " / ".join(str(len(res.e2e[(key, n)].rtt)) for n in SIZES)
        lines.append(f"| {_label(key)} | {cells} | {counts} |")
    lines += [
        "",
        "Where the time goes (means per request, ms): *server core* is the server's own "
        "`mprbfn_request_latency_seconds` (validation, in-domain check, onnxruntime, framing inside "
        "`InferenceCore.predict`), *inference* its `mprbfn_inference_seconds` (the onnxruntime call), *outside the "
        "core* = round-trip mean - server core (HTTP/gRPC stacks, body parsing and encoding on both sides, loopback, "
        "scheduling, waiting); CPU columns are CPU time per request of the server process and of this client process.",
        "",
        "| transport | trajectories | round trip mean | server core | of which inference | outside the core "
        "| server CPU | client CPU |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for n in SIZES:
        for key in keys:
            e = res.e2e[(key, n)]
            mean = float(np.mean(e.rtt)) * 1e3
            lines.append(
                f"| {key} | {n:,} | {_ms(mean)} | {_ms(e.core_mean_ms)} | {_ms(e.inference_mean_ms)} "
                f"| {_ms(mean - e.core_mean_ms)} | {_ms(e.server_cpu_ms)} | {_ms(e.client_cpu_ms)} |"
            )
    lines += [
        "",
        "Round-trip floors (p50 ms, nothing or one query to compute): "
        + "; ".join(f"{name} {_ms(pct(t, 50))}" for name, t in res.floors.items())
        + ".",
        "",
        "(De)serialisation steps timed in this process with the service's own functions (median ms, one core):",
        "",
        "| step | " + " | ".join(f"{n:,}" for n in SIZES) + " |",
        "|---|" + "---|" * len(SIZES),
    ]
    for step in dict.fromkeys(step for step, _ in res.serial):
        lines.append(f"| {step} | " + " | ".join(_ms(res.serial[(step, n)], 3) for n in SIZES) + " |")
    first = next(iter(res.load.values()))
    lines += [
        "",
        f"### Throughput, {SMALL}-query requests, with and without dynamic batching",
        "",
        "Closed loop: *concurrency* workers each send their next request when the previous one is answered "
        "(REST raw float32 both ways over `httpx.AsyncClient`, one connection per worker; gRPC unary over one "
        f"`grpc.aio` channel); {args.rounds_label}, {first.seconds:.1f} s measured per cell in all, after warm-up. "
        "*Per ort call*: mean queries per onnxruntime call (server `mprbfn_inference_batch_queries`). CPU: ms per "
        "request. Batching server: defaults (`--max-batch-queries 4096`, `--max-queue-delay-ms 0`, one runner).",
        "",
        "| transport | concurrency | batching | trajectories/s | requests/s | p50 ms | p99 ms | per ort call "
        "| server CPU | client CPU | with/without batching |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in dict.fromkeys(name for name, _, _ in res.load):
        for c in CONCURRENCY:
            on, off = res.load[(name, c, True)], res.load[(name, c, False)]
            for batching, x in ((True, on), (False, off)):
                ratio = f"{on.tps / off.tps:.2f}x" if batching else ""
                lines.append(
                    f"| {name} | {c} | {'on' if batching else 'off'} | {_k(x.tps)} | {_k(x.rps)} "
                    f"| {_ms(pct(x.latencies, 50))} | {_ms(pct(x.latencies, 99))} | {x.batch_mean:.0f} "
                    f"| {_ms(1e3 * x.server_cpu_s / max(x.total_requests, 1))} "
                    f"| {_ms(1e3 * x.client_cpu_s / max(x.total_requests, 1))} | {ratio} |"
                )
    lines += ["", "Dynamic batching (trajectories/s with / without):", "", *batching_verdict(res), *load_notes(res)]
    s = res.stream
    bare_tps = STREAM_N / (b.median("ort", SERVER_THREADS, STREAM_N) / 1e3) if STREAM_N in SIZES else float("nan")
    lines += [
        "",
        "### Sustained throughput over one gRPC stream",
        "",
        f"{STREAM_N:,}-query requests back to back over one `GrpcClient.stream()` session (batching server; "
        f"requests of {STREAM_N:,} >= `--max-batch-queries` bypass the batcher) for {s.seconds:.1f} s:",
        "",
        "| figure | value |",
        "|---|---|",
        f"| requests | {s.requests} |",
        f"| trajectories/s | {_k(s.tps)} |",
        f"| round trip p50 / p99 | {_ms(pct(s.rtt, 50))} / {_ms(pct(s.rtt, 99))} ms |",
        f"| server core mean / of which inference | {_ms(s.core_mean_ms)} / {_ms(s.inference_mean_ms)} ms |",
        f"| server CPU / client CPU per request | {_ms(1e3 * s.server_cpu_s / max(s.requests, 1))} "
        f"/ {_ms(1e3 * s.client_cpu_s / max(s.requests, 1))} ms |",
        f"| bare ort ({SERVER_THREADS} threads) at {STREAM_N:,}, for comparison | {_k(bare_tps)} trajectories/s |",
        "",
        "### Targets (2 cores)",
        "",
        "| target | measured | status |",
        "|---|---|---|",
    ]
    lines += [f"| {t.name} | {t.measured} | {_pass(t.ok)} |" for t in targets(res)]
    lines += ["", *limits_notes(res), ""]
    return "\n".join(lines)


def limits_notes(res: Results) -> list[str]:
    """One paragraph per missed target, from the measured split (what limits it)."""
    b = res.bare
    big, small = max(SIZES), min(SIZES)
    ts = targets(res)
    missed = {t.kind for t in ts if not t.ok}
    if not missed:
        return ["All targets met."]
    notes = ["### What limits the missed targets", ""]
    if "bare-large" in missed:
        o1, o2 = b.median("ort", 1, big), b.median("ort", 2, big)
        prof_total = sum(ms for _, ms in b.op_profile) or float("nan")
        matmul = sum(ms for op, ms in b.op_profile if op in ("Gemm", "MatMul"))
        elementwise = [(op, ms) for op, ms in b.op_profile if op not in ("Gemm", "MatMul")]
        notes.append(
            f"- **Bare inference of {big:,}**: {o2:.1f} ms on 2 threads, {o1:.1f} ms on 1 ({o1 / o2:.2f}x from the "
            f"second thread). In onnxruntime's profile the two matrix products (MatMul 5 -> {b.latent}, Gemm "
            f"{b.latent} -> {TRAJ_FLOATS}) take {matmul / prof_total:.0%} of the kernel time and the element-wise "
            f"kernels {1 - matmul / prof_total:.0%} ("
            + ", ".join(f"{op} {ms:.1f} ms" for op, ms in elementwise[:4])
            + f"): the exported graph runs the RBF layer as separate passes over the [{big:,}, {b.latent}] float32 "
            f"latent tensor ({big * b.latent * 4 / 1e6:.0f} MB each, far beyond the caches: z - c, x exp(log_eps), "
            f"squared, negated, exp, - phi_mean). Overall {b.gflop:.1f} GFLOP per call at {b.gflop / (o2 / 1e3):.0f} "
            f"GFLOP/s. PyTorch eager is {b.median('torch', 2, big) / o2:.1f}x slower on the same 2 threads, so the "
            "engine is not the limit, and the paper's 31.4 ms used 16 cores. On 2 cores the target needs less work "
            "per query in the model graph (fewer passes over the latent tensor, e.g. widths folded into the latent "
            "weights at export, or fewer latent units), not serving changes."
        )
    if "bare-small" in missed:
        o1, o2 = b.median("ort", 1, small), b.median("ort", 2, small)
        c1, c2 = b.one_query_ms[1], b.one_query_ms[2]
        notes.append(
            f"- **Bare inference of {small}**: {o2:.3f} ms on 2 threads, {o1:.3f} ms on 1. A call with one query "
            f"already takes {c2:.3f} ms on 2 threads ({c1:.3f} ms on 1): that fixed cost of `InferenceSession.run` "
            f"over the ~60-node graph is {c2 / o2:.0%} of the {small}-query call; the {small} queries' own work "
            f"({b.gflop * small / big * 1e3:.0f} MFLOP) is the remaining {o2 - c2:.3f} ms. Meeting 0.15 ms needs a "
            "cheaper graph (fewer kernels per call), not more threads."
        )
    if "rest" in missed:
        e = res.e2e
        floor = pct(res.floors["REST GET /v1/models"], 50)
        parts = []
        for key in ("rest-binary", "rest-client", "rest-json"):
            x = e[(key, small)]
            mean = float(np.mean(x.rtt)) * 1e3
            parts.append(
                f"{key}: mean {mean:.2f} ms = server core {x.core_mean_ms:.2f} (inference {x.inference_mean_ms:.2f}) "
                f"+ {mean - x.core_mean_ms:.2f} outside the core, CPU server {x.server_cpu_ms:.2f} + client "
                f"{x.client_cpu_ms:.2f} ms"
            )
        text = (
            f"- **REST p50 for {small} trajectories**. Split per request: " + "; ".join(parts) + ". A trivial "
            f"`GET /v1/models` takes {floor:.2f} ms p50 on the same server."
        )
        nd = (f"rest-binary{NODELAY_SUFFIX}", small)
        if nd in e:
            nd_floor = pct(res.floors[f"REST GET /v1/models{NODELAY_SUFFIX}"], 50)
            x = e[nd]
            nd_mean = float(np.mean(x.rtt)) * 1e3
            nd_p50 = ", ".join(
                f"{pct(e[(k + NODELAY_SUFFIX, small)].rtt, 50):.2f} ms ({k})"
                for k in ("rest-binary", "rest-client", "rest-json")
            )
            if floor > 10 and floor > 5 * nd_floor:
                text += (
                    " The cause is Nagle's algorithm on the server's accepted sockets: the shipped "
                    "`mp_rbfn.service.server._listen` creates the listening socket as "
                    "`socket.socket(family, SOCK_STREAM)` "
                    "(proto 0), and asyncio only sets TCP_NODELAY on sockets whose proto is IPPROTO_TCP, so "
                    "uvicorn's two writes per response (headers, then body) leave the body waiting for the client's "
                    "delayed ACK (~40 ms) whenever it is smaller than one loopback segment (~64 KB). The same server "
                    f"with TCP_NODELAY set on that socket (this script's launcher) answers `GET /v1/models` in "
                    f"{nd_floor:.2f} ms and the {small}-query requests in {nd_p50} p50. Larger answers (JSON of 50 "
                    "trajectories is ~83 KB) are not delayed, which is why REST JSON looks faster than raw at this "
                    "size on the shipped server."
                )
            else:
                text = (
                    f"- **REST p50 for {small} trajectories**. The shipped server's REST floor (`GET /v1/models` "
                    f"{floor:.2f} ms p50) matches that of the TCP_NODELAY launcher ({nd_floor:.2f} ms), so no "
                    f"delayed-ACK stall is left; {small}-query p50 with the launcher: {nd_p50}. Split per request: "
                    + "; ".join(parts)
                    + "."
                )
            text += (
                f" With TCP_NODELAY, rest-binary's mean {nd_mean:.2f} ms is server core {x.core_mean_ms:.2f} ms "
                f"(inference {x.inference_mean_ms:.2f}) + {nd_mean - x.core_mean_ms:.2f} ms in the HTTP stacks "
                "(uvicorn on the asyncio loop with the pure-Python h11 parser, Starlette/FastAPI routing, httpx), "
                f"against {pct(res.floors['grpc-unary, 1 query'], 50):.2f} ms for a 1-query gRPC unary call; JSON adds "
                "the (de)serialisation in the table above."
            )
        notes.append(text)
    if "grpc" in missed:
        x = res.e2e[("grpc-unary", big)]
        mean = float(np.mean(x.rtt)) * 1e3
        ser = sum(res.serial[(k, big)] for k in GRPC_STEPS)
        notes.append(
            f"- **gRPC round trip of {big:,}**: unary mean {mean:.2f} ms = server core {x.core_mean_ms:.2f} (inference "
            f"{x.inference_mean_ms:.2f}, bare {b.median('ort', SERVER_THREADS, big):.2f}) + "
            f"{mean - x.core_mean_ms:.2f} "
            f"outside the core, of which {ser:.2f} ms are the four protobuf (de)serialisation steps timed alone "
            f"({big * TRAJ_FLOATS * 4 / 1e6:.1f} MB answer); CPU server {x.server_cpu_ms:.2f} + client "
            f"{x.client_cpu_ms:.2f} ms per request."
        )
    if "stream" in missed:
        s = res.stream
        per = s.seconds / max(s.requests, 1) * 1e3
        ceiling = STREAM_N / (b.median("ort", SERVER_THREADS, STREAM_N) / 1e3)
        notes.append(
            f"- **Sustained stream** ({s.tps:,.0f} trajectories/s): one request is outstanding at a time, so the rate "
            f"is {STREAM_N:,} / round trip ({per:.1f} ms per request: server core {s.core_mean_ms:.1f} ms, of which "
            f"inference {s.inference_mean_ms:.1f} ms). Even with a free transport the ceiling is bare inference, "
            f"{ceiling:,.0f} trajectories/s on {SERVER_THREADS} threads"
            + (
                ", below the target: inference speed limits this target first."
                if ceiling < TARGET_STREAM_TPS
                else f"; the remaining {per - s.inference_mean_ms:.1f} ms per request are transport and framing."
            )
        )
    return notes


def write_section(path: Path, section: str) -> None:
    """Replace the section under SECTION_HEADING (up to the next '## ' heading) or append it."""
    section = section.rstrip("\n") + "\n"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("# Benchmarks\n\n" + section)
        return
    text = path.read_text()
    pattern = re.compile(rf"^{re.escape(SECTION_HEADING)}[ \t]*$.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
    if pattern.search(text):
        new = pattern.sub(lambda _: section + "\n", text, count=1).rstrip("\n") + "\n"
    else:
        new = text.rstrip("\n") + "\n\n" + section
    path.write_text(new)


# ----------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------
def parse_args(argv: Sequence[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="bench_service.py",
        description=(
            "Benchmark the serving stack on the default model: bare onnxruntime vs PyTorch inference at "
            f"{' / '.join(f'{n:,}' for n in SIZES)} trajectories, end-to-end latency over REST (JSON, raw) and "
            "gRPC (unary, stream) against a real server subprocess, throughput at concurrency "
            f"{' / '.join(map(str, CONCURRENCY))} with and without dynamic batching, and sustained throughput over "
            "one gRPC stream. Prints a markdown report with pass/fail against the targets; --out-md writes it into "
            f"a markdown file under '{SECTION_HEADING}'."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        epilog="Example: .venv/bin/python benchmarks/bench_service.py --wait-idle-min 25 --out-md docs/benchmarks.md",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of random_domain_queries")
    parser.add_argument("--quick", action="store_true", help="short smoke run: few repeats, short load cells")
    parser.add_argument(
        "--wait-idle-min",
        type=float,
        default=0.0,
        metavar="MIN",
        help=f"first wait up to MIN minutes (polling every 30 s) for background jobs matching "
        f"'{_BUSY_PATTERN}' to finish; the report says whether any ran",
    )
    parser.add_argument(
        "--no-nodelay-experiment",
        dest="nodelay_experiment",
        action="store_false",
        help="skip the REST runs against servers whose listening socket gets TCP_NODELAY from this script's "
        "launcher (an experiment on mp_rbfn.service.server._listen; the shipped server is always measured)",
    )
    parser.add_argument(
        "--out-md",
        type=Path,
        default=None,
        metavar="PATH",
        help="markdown file to write the report into (its section replaced if present, appended otherwise; "
        "file created if missing)",
    )
    return parser.parse_args(argv)


@contextlib.contextmanager
def servers(nodelay_experiment: bool) -> Iterator[dict[ServerKey, Server]]:
    """(batching, nodelay) -> a running server: the shipped server with and without batching, and the same two
    through the TCP_NODELAY launcher when the experiment is on."""
    started: dict[ServerKey, Server] = {}
    try:
        for nodelay in (False, True) if nodelay_experiment else (False,):
            started[(True, nodelay)] = start_server("--batching", nodelay=nodelay)
            started[(False, nodelay)] = start_server("--no-batching", nodelay=nodelay)
        yield started
    finally:
        for server in started.values():
            code = server.stop()
            if code != 0:
                log(f"warning: a server exited {code}:\n" + "".join(server.log_lines[-20:]))


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    budget = QUICK if args.quick else FULL
    args.rounds_label = f"{budget.rounds} round{'s' if budget.rounds > 1 else ''} per cell" + (
        " (A-B then B-A), figures are the pooled mean" if budget.rounds > 1 else ""
    )
    if args.out_md is not None:
        args.out_md = args.out_md.resolve()
    os.chdir(REPO)
    waited = 0.0
    if args.wait_idle_min > 0:
        log(f"[0/5] waiting up to {args.wait_idle_min:g} min for background jobs ({_BUSY_PATTERN}) ...")
        idle, waited = wait_for_idle(args.wait_idle_min)
        log("  idle" if idle else "  still busy: measuring anyway (the report says so)")
    jobs_start, load_start = training_jobs(), f"{os.getloadavg()[0]:.2f}"
    date, machine = utc_date(), machine_info()
    wall0 = time.monotonic()
    gc.collect()

    onnx_bytes = (MODEL_DIR / MODEL_NAME / str(MODEL_VERSION) / "model.onnx").read_bytes()
    manifest = json.loads((MODEL_DIR / MODEL_NAME / str(MODEL_VERSION) / "manifest.json").read_text())
    from mp_rbfn.training.learning.export import random_domain_queries

    queries = {n: random_domain_queries(n, args.seed) for n in SIZES}
    reference_session = make_session(onnx_bytes, SERVER_THREADS)
    reference = {n: _ort_run(reference_session, q).astype(np.float64) for n, q in queries.items()}

    log("[1/5] bare inference: onnxruntime vs PyTorch ...")
    bare = measure_bare(onnx_bytes, manifest, queries, budget)
    log("[2/5] (de)serialisation steps in-process ...")
    serial = measure_serialisation(queries, reference, manifest, budget)
    with servers(args.nodelay_experiment) as running:
        for (batching, nodelay), srv in running.items():
            log(f"  server batching={batching} nodelay={nodelay}: {srv.http_url} {srv.grpc_target}")
        log("[3/5] end-to-end latency, sequential requests ...")
        e2e, floors = measure_e2e(running[(True, False)], list(TRANSPORTS), queries, reference, budget)
        cells = [("rest-binary", False), ("grpc-unary", False)]
        if args.nodelay_experiment:
            rest_keys = [k for k in TRANSPORTS if TRANSPORTS[k][1] == "rest"]
            more, more_floors = measure_e2e(
                running[(True, True)], rest_keys, queries, reference, budget, suffix=NODELAY_SUFFIX
            )
            e2e.update(more)
            floors.update(more_floors)
            cells.insert(1, ("rest-binary", True))
        log(f"[4/5] throughput of {SMALL}-query requests at concurrency {CONCURRENCY}, batching on / off ...")
        load = measure_load(running, cells, queries[SMALL], budget)
        log(f"[5/5] sustained throughput over one gRPC stream ({STREAM_N:,} queries a request) ...")
        stream = measure_stream(running[(True, False)], random_domain_queries(STREAM_N, args.seed), budget.stream_s)
        log(f"  {stream.tps:,.0f} trajectories/s ({stream.requests} requests in {stream.seconds:.1f} s)")

    ctx = Context(
        date,
        machine,
        load_start,
        f"{os.getloadavg()[0]:.2f}",
        jobs_start,
        training_jobs(),
        waited,
        time.monotonic() - wall0,
    )
    res = Results(bare, e2e, floors, serial, load, stream)
    report = render_report(args, argv, res, ctx)
    print(report)
    print("\nTargets:", file=sys.stderr)
    for t in targets(res):
        print(f"  {'PASS' if t.ok else 'FAIL'}  {t.name}: {t.measured}", file=sys.stderr)
    if args.out_md is not None:
        write_section(args.out_md, report)
        log(f"wrote section '{SECTION_HEADING}' to {args.out_md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
