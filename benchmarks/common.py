"""Helpers shared by the benchmark scripts: CLI, timing, the report header, docs sections, servers, metrics.

Every script follows the same shape::

    args = parser("what it measures").parse_args(argv)
    ... measure, building ``lines`` (markdown) ...
    finish(args, "bench_x", lines)     # print; with --write-docs replace its section of docs/benchmarks.md
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import re
import shlex
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from importlib import import_module
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parent.parent
DOCS = REPO / "docs" / "benchmarks.md"
MODELS_DIR = REPO / "models"  # the registry the servers serve
MODEL_NAME = "mp-rbfn"


def _served_version() -> int:
    """The promoted default of MODEL_NAME (what the servers answer with when a request pins no version)."""
    from mp_rbfn.service.registry import Registry

    return Registry(MODELS_DIR).default(MODEL_NAME).version


MODEL_VERSION = _served_version()
SERVER_THREADS = 2  # --threads of the servers, and the threads of the in-process baselines


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ----------------------------------------------------------------------------------------------
# CLI and report
# ----------------------------------------------------------------------------------------------
def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """The options every script has: --quick, --seed, --write-docs, --docs."""
    p = argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument(
        "--quick", action="store_true", help="smoke run (well under 30 s): tiny sizes, figures not meaningful"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the queries")
    p.add_argument(
        "--write-docs",
        action="store_true",
        help="replace this script's marked section of --docs (appended if the markers are missing)",
    )
    p.add_argument("--docs", type=Path, default=DOCS, help="markdown file for --write-docs")
    return p


def utc_date() -> str:
    return dt.datetime.now(dt.UTC).strftime("%a %b %d %H:%M:%S UTC %Y")


def command_line(argv: Sequence[str]) -> str:
    """How this script was run, relative to the repository root where possible."""

    def rel(path: str) -> str:
        r = os.path.relpath(path, REPO)
        return path if r.startswith("..") else r

    return shlex.join([rel(sys.executable), rel(sys.argv[0]) if sys.argv and sys.argv[0] else "?", *argv])


def machine_info(modules: Iterable[str] = ()) -> str:
    """'N CPUs (model), OS; Python x, NumPy y, <module> z, ...' for the modules given (import names)."""
    cpu = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = [f"Python {platform.python_version()}", f"NumPy {np.__version__}"]
    for name in modules:
        try:
            versions.append(f"{name} {getattr(import_module(name), '__version__', '?')}")
        except ImportError:
            versions.append(f"no {name}")
    return (
        f"{os.cpu_count()} CPUs ({cpu}), {platform.system()} {platform.release()} {platform.machine()}; "
        + ", ".join(versions)
    )


def header(argv: Sequence[str], quick: bool, modules: Iterable[str] = ()) -> list[str]:
    """Command, date, machine and load lines that open every generated section."""
    return [
        f"- Command: `{command_line(argv)}`" + (" (quick mode: figures not meaningful)" if quick else ""),
        f"- Date: {utc_date()}",
        f"- Machine: {machine_info(modules)}",
        f"- 1-min load average at the start: {os.getloadavg()[0]:.2f}",
        "",
    ]


def write_section(path: Path, name: str, text: str) -> None:
    """Replace the text between ``<!-- begin NAME -->`` and ``<!-- end NAME -->`` in ``path`` (appended, with its
    markers, if they are missing). The prose around the markers is never touched."""
    begin, end = f"<!-- begin {name} -->", f"<!-- end {name} -->"
    block = f"{begin}\n{text.strip()}\n{end}"
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.DOTALL)
    new = pattern.sub(lambda _: block, old, count=1) if pattern.search(old) else old.rstrip("\n") + "\n\n" + block
    path.write_text(new.rstrip("\n") + "\n")


def finish(args: argparse.Namespace, name: str, lines: Sequence[str]) -> int:
    """Print the report; with --write-docs also put it in the section ``name`` of --docs."""
    text = "\n".join(lines).strip() + "\n"
    print(text)
    if args.write_docs:
        write_section(args.docs, name, text)
        log(f"wrote section {name} of {args.docs}")
    return 0


def table(head: Sequence[str], rows: Iterable[Sequence[object]]) -> list[str]:
    """A markdown table."""
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return out


def fmt(value: float, digits: int = 2) -> str:
    """A number for a table; three decimals below 1 (sub-millisecond figures), 'n/a' if not finite."""
    if not np.isfinite(value):
        return "n/a"
    return f"{value:.3f}" if abs(value) < 1 and digits < 3 else f"{value:.{digits}f}"


def count(value: float) -> str:
    return "n/a" if not np.isfinite(value) else f"{value:,.0f}"


# ----------------------------------------------------------------------------------------------
# Timing
# ----------------------------------------------------------------------------------------------
def repeat(fn: Callable[[], object], budget_s: float, min_reps: int, max_reps: int, warmup: int = 3) -> np.ndarray:
    """Seconds of each of as many ``fn()`` calls as fit in ``budget_s`` (clipped to [min_reps, max_reps])."""
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    reps = int(np.clip(budget_s / max(first, 1e-7), min_reps, max_reps))
    out = np.empty(reps)
    out[0] = first
    for i in range(1, reps):
        start = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - start
    return out


def pct(seconds: np.ndarray | Sequence[float], q: float) -> float:
    """Percentile ``q`` of durations in seconds, in ms (NaN when empty)."""
    return float(np.percentile(seconds, q)) * 1e3 if len(seconds) else float("nan")


def median_ms(seconds: np.ndarray | Sequence[float]) -> float:
    return pct(seconds, 50)


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (all its threads; Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# ----------------------------------------------------------------------------------------------
# The served model and servers
# ----------------------------------------------------------------------------------------------
def model_dir() -> Path:
    return MODELS_DIR / MODEL_NAME / str(MODEL_VERSION)


def onnx_bytes() -> bytes:
    return (model_dir() / "model.onnx").read_bytes()


def manifest() -> dict[str, Any]:
    import json

    data: dict[str, Any] = json.loads((model_dir() / "manifest.json").read_text())
    return data


def queries(n: int, seed: int) -> np.ndarray:
    """n seeded in-domain queries, float32 [n, 5] (the same arrays in every script)."""
    from mp_rbfn.training.learning.export import random_domain_queries

    return random_domain_queries(n, seed)


def torch_model(weights: Path | None = None, latent: int | None = None) -> tuple[Any, str]:
    """A PyTorch model and where its weights come from: the trained ``weights`` (a run directory or model.pt),
    else random weights of the served model's architecture (``latent`` units if given)."""
    import torch

    from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
    from mp_rbfn.training.learning.train import load_model as load_trained

    if weights is not None:
        path = weights / "model.pt" if weights.is_dir() else weights
        return load_trained(path), str(path)
    arch = {k: v for k, v in manifest()["architecture"].items() if k in ModelConfig.__dataclass_fields__}
    arch.setdefault("accelerations", False)  # manifests from before the accelerations output
    if latent is not None:
        arch["latent"] = latent
    torch.manual_seed(0)
    model = TrajectoryModel(ModelConfig(**arch))
    # Widths and centres from in-domain queries, as training sets them: unfitted unit widths put most of
    # exp(-r2) in float32's denormal range, whose arithmetic is many times slower than the trained model's.
    q = torch.from_numpy(queries(20_000, 1))
    model.fit_statistics(q, model.guess(q), seed=0)
    return model.eval(), f"random head, widths and centres fitted to random queries, {arch['latent']} latent units"


def bare_session(threads: int = SERVER_THREADS) -> Callable[[np.ndarray], np.ndarray]:
    """The served model in this process, run as the server runs it (a one-thread session, its slices shared by
    ``threads`` threads: ``run_in_slices``): queries -> trajectories."""
    from mp_rbfn.kernel.contract import N_NODES, OUTPUT_NAME, STATE_ORDER
    from mp_rbfn.service.core.sessions import make_session, run_in_slices

    session = make_session(onnx_bytes(), 1)

    def run(q: np.ndarray) -> np.ndarray:
        return run_in_slices(session, OUTPUT_NAME, q, (N_NODES, len(STATE_ORDER)), threads)

    return run


def start_server(*flags: str, code: Path | None = None) -> Any:
    """``mp-rbfn serve`` of models/ on free loopback ports with SERVER_THREADS onnxruntime threads and ``flags``
    (``mp_rbfn.service.launch.start_server``); a ``ServerProcess``, usable as a context manager. ``code``: a source
    tree (``checkout``) whose ``mp_rbfn`` the server runs instead of this checkout's (same interpreter)."""
    from mp_rbfn.service.launch import MP_RBFN
    from mp_rbfn.service.launch import start_server as launch

    launcher: Sequence[str] = MP_RBFN
    if code is not None:
        entry = "import sys; sys.path.insert(0, sys.argv.pop(1)); from mp_rbfn.cli import main; sys.exit(main())"
        launcher = ("-c", entry, str(code))
    return launch(MODELS_DIR, "--threads", str(SERVER_THREADS), "--poll-interval-s", "2.0", *flags, launcher=launcher)


def checkout(rev: str, into: Path) -> Path:
    """The package, protos/ and pyproject.toml (its gRPC modules are generated from them) of git revision ``rev``,
    extracted under ``into`` (``git archive``: the repository, its index and worktrees are not touched); the
    directory to pass as ``start_server(code=...)``."""
    import io
    import subprocess
    import tarfile

    data = subprocess.run(["git", "-C", str(REPO), "archive", rev, "mp_rbfn", "protos", "pyproject.toml"], check=True,
                          capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(into, filter="data")
    return into


def revision(rev: str) -> str:
    """The short commit id of ``rev``."""
    import subprocess

    out = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", rev], check=True, capture_output=True)
    return out.stdout.decode().strip()


# ----------------------------------------------------------------------------------------------
# The server's /metrics
# ----------------------------------------------------------------------------------------------
Scrape = dict[tuple[str, frozenset[tuple[str, str]]], float]
LABELS = {"model": MODEL_NAME, "version": str(MODEL_VERSION)}


def scrape(http_url: str) -> Scrape:
    """The server's /metrics samples: (name, labels) -> value."""
    import httpx
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(http_url + "/metrics", timeout=30).text
    return {
        (s.name, frozenset(s.labels.items())): float(s.value)
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def metric_delta(before: Scrape, after: Scrape, name: str, **labels: str) -> float:
    """Sum over the samples of ``name`` whose labels include ``labels``: after minus before."""
    want = set(labels.items())
    return sum(v - before.get((n, lab), 0.0) for (n, lab), v in after.items() if n == name and want <= lab)


def histogram_mean_ms(before: Scrape, after: Scrape, name: str, **labels: str) -> float:
    """Mean in ms of a histogram (seconds) over the interval between two scrapes."""
    n = metric_delta(before, after, name + "_count", **labels)
    return 1e3 * metric_delta(before, after, name + "_sum", **labels) / n if n else float("nan")


class ServerWindow:
    """Server time and CPU over a block of requests: ``with ServerWindow(srv, "rest") as w: ...`` then
    ``w.core_ms`` (mean of the server's request latency), ``w.inference_ms`` (its onnxruntime call),
    ``w.server_cpu_s`` and ``w.client_cpu_s`` (this process)."""

    def __init__(self, server: Any, transport: str) -> None:
        self.server, self.transport = server, transport
        self.core_ms = self.inference_ms = self.server_cpu_s = self.client_cpu_s = float("nan")
        self.rows = self.ort_calls = 0.0

    def __enter__(self) -> ServerWindow:
        self._before = scrape(self.server.http_url)
        self._cpu, self._ccpu = process_cpu_s(self.server.proc.pid), time.process_time()
        return self

    def __exit__(self, *exc: object) -> None:
        self.client_cpu_s = time.process_time() - self._ccpu
        self.server_cpu_s = process_cpu_s(self.server.proc.pid) - self._cpu
        after = scrape(self.server.http_url)
        b = self._before
        self.core_ms = histogram_mean_ms(b, after, "mprbfn_request_latency_seconds", **LABELS, transport=self.transport)
        self.inference_ms = histogram_mean_ms(b, after, "mprbfn_inference_seconds", **LABELS)
        self.rows = metric_delta(b, after, "mprbfn_inference_batch_queries_sum", **LABELS)
        self.ort_calls = metric_delta(b, after, "mprbfn_inference_batch_queries_count", **LABELS)


# ----------------------------------------------------------------------------------------------
# Sequential requests against a server
# ----------------------------------------------------------------------------------------------
E2E_HEAD = ["transport", "trajectories", "p50 ms", "p99 ms", "mean ms", "server core", "of which inference",
            "outside the core", "server CPU", "client CPU", "bare ort", "p50 / bare", "requests"]  # fmt: skip
E2E_NOTE = (
    "Round trip of one client call returning numpy arrays, requests one at a time after warm-up. *server core*: the "
    "server's `mprbfn_request_latency_seconds` mean (validation, in-domain check, onnxruntime, framing), *inference* "
    "its `mprbfn_inference_seconds` mean, *outside the core* = mean - server core (HTTP/gRPC stacks, (de)coding on "
    f"both sides, loopback, scheduling); CPU: ms per request of the server process and of this client; *bare ort*: "
    f"median of the same queries in this process ({SERVER_THREADS} threads), measured in the same run."
)


def e2e_row(
    server: Any, transport: str, name: str, call: Callable[[], np.ndarray], bare_s: np.ndarray, budget_s: float
) -> tuple[list[object], float]:
    """Time ``call`` back to back against ``server`` (its metrics labelled ``transport``): an E2E_HEAD row, p50 ms."""
    n = len(call())
    call()
    time.sleep(0.05)
    with ServerWindow(server, transport) as w:
        rtt = repeat(call, budget_s, 3, 5000, warmup=0)
    mean, reps, bare = 1e3 * float(np.mean(rtt)), len(rtt), median_ms(bare_s)
    log(f"  {name:12s} n={n:6d}: p50 {pct(rtt, 50):9.3f} ms (server core {w.core_ms:.3f} ms, {reps} requests)")
    row = [
        name, f"{n:,}", fmt(pct(rtt, 50)), fmt(pct(rtt, 99)), fmt(mean), fmt(w.core_ms), fmt(w.inference_ms),
        fmt(mean - w.core_ms), fmt(1e3 * w.server_cpu_s / reps), fmt(1e3 * w.client_cpu_s / reps), fmt(bare, 3),
        f"{pct(rtt, 50) / bare:.2f}x", reps,
    ]  # fmt: skip
    return row, pct(rtt, 50)


def floor_ms(fn: Callable[[], object], budget_s: float) -> float:
    """p50 ms of a cheap round trip."""
    return median_ms(repeat(fn, budget_s, 3, 5000))
