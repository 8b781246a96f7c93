"""onnxruntime sessions of loaded model versions, and the dynamic batcher that coalesces small requests.

A version is one of two kinds (manifest ``kind``): ``trajectories`` (the default: ``queries`` [N, 5] ->
``trajectories`` [N, 31, 5]) or ``feasibility`` (``queries`` [N, 5] -> ``p_feasible`` [N], with the served
``threshold`` in its manifest; see ``mp_rbfn.training.learning.feasibility``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import itertools
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER
from mp_rbfn.kernel.vehicle import VehicleProfile, of_manifest
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.registry import ModelVersion

log = logging.getLogger(__name__)

_WARMUP_QUERY = np.array([[10.0, 0.0, 30.0, 0.0, 0.0]], dtype=np.float32)
TRAJECTORIES = "trajectories"
FEASIBILITY = "feasibility"
FEASIBILITY_OUTPUT = "p_feasible"
# Most queries per onnxruntime call (--chunk-queries; CACHE_SLICE_ROWS caps it further). onnxruntime's memory scales
# with the rows of one call (the hidden layer of a 2048-unit model is 8 kB a query, and the arena keeps its
# high-water mark): 100 000 queries in one call grew it by ~2 GB and kept it (docs/benchmarks.md, "Memory").
DEFAULT_CHUNK_QUERIES = 8192
# Most rows of one onnxruntime call of a large batch: the [256, K] latent tensor (2 MB at K = 2048) stays in the
# core's cache between the graph's element-wise passes (v3, 13 000 queries on one thread: slices of 256 took
# 104 ms against 183 ms in one call; benchmarks/bench_graph.py).
CACHE_SLICE_ROWS = 256
# Batches are split across up to ``workers`` threads, each running its slices on the same one-thread session, with at
# least this many rows a thread (``split_threads``).
# One call with two intra-op threads scales ~1.5x from the second thread (its element-wise passes synchronise the
# threads after every kernel, and the partner spins while it waits for a core); two one-thread calls side by side
# scale ~2x: v3 on 2 cores, 13 000 queries 46-51 ms against 66 ms, 1 000 queries 4.6-4.9 against 6.5 ms. The
# hand-over to a second thread costs ~0.15 ms: 64 rows split took 0.43 ms against 0.41 on one thread, 128 rows
# split 0.61-0.63 against 0.88 (docs/benchmarks.md, "Served in parallel slices").
SPLIT_ROWS = 64


def make_session(onnx_bytes: bytes, intra_op_threads: int) -> Any:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Intra-op threads keep onnxruntime's default busy-wait inside a call: turning it off made 13 000-query calls
    # ~20-60 % slower here (docs/benchmarks.md, "Service"). They stop spinning when a call ends: spinning on between
    # calls burnt ~2.5 ms of CPU per 50-query call (a core taken from the event loop and the other session).
    options.add_session_config_entry("session.force_spinning_stop", "1")
    return ort.InferenceSession(onnx_bytes, sess_options=options, providers=["CPUExecutionProvider"])


def slice_bounds(n: int, workers: int, most_rows: int) -> list[tuple[int, int]]:
    """[start, stop) of equal slices of n rows, at most ``most_rows`` each, their count a multiple of ``workers``
    (so that each worker gets the same rows: 600 rows on 2 workers in slices of at most 256 are 4 x 150, not
    256, 256 and 88)."""
    count = max(1, workers * -(-n // (workers * most_rows)))
    edges = [round(n * i / count) for i in range(count + 1)]
    return [(a, b) for a, b in itertools.pairwise(edges) if b > a]


# Worker threads (onnxruntime calls, slices, codecs) run this much nicer than the event loop, so that a health check
# or a small request that wakes the loop gets a core at once while large batches keep both cores busy (Linux: a
# thread's nice value is its own). Idle, the loop needs no CPU and the workers lose nothing.
BACKGROUND_NICE = 5


def background_priority() -> None:
    """ThreadPoolExecutor initializer: this thread yields the CPU to the event loop (``BACKGROUND_NICE``)."""
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + BACKGROUND_NICE))
    except (AttributeError, OSError):  # not Linux, or not allowed: the thread keeps the process's priority
        log.debug("worker thread keeps the process's priority", exc_info=True)


_HELPERS: dict[int, cf.ThreadPoolExecutor] = {}
_HELPERS_LOCK = threading.Lock()


def _helper_threads(count: int) -> cf.ThreadPoolExecutor:
    """The process's threads that run other threads' slices (one pool per helper count, made once)."""
    with _HELPERS_LOCK:
        if count not in _HELPERS:
            _HELPERS[count] = cf.ThreadPoolExecutor(count, "ort-slice", initializer=background_priority)
        return _HELPERS[count]


def split_threads(n: int, workers: int) -> int:
    """How many threads share a batch of n rows: each gets at least ``SPLIT_ROWS`` rows, so that a hand-over costs
    less than it saves (65 rows on 64 cores are one thread's work, not 64 slices of one row)."""
    return max(1, min(workers, n // SPLIT_ROWS))


def run_in_slices(session: Any, output: str, queries: np.ndarray, answer_shape: tuple[int, ...], workers: int = 1,
                  most_rows: int = CACHE_SLICE_ROWS) -> np.ndarray:  # fmt: skip
    """``session`` (one intra-op thread) over ``queries`` [N, 5] -> float32 [N, *answer_shape], in slices of at most
    ``most_rows`` and ``CACHE_SLICE_ROWS`` rows written into one output array, by ``split_threads(N, workers)``
    threads (the calling thread and helpers), each taking the next slice when it is free. A failing slice stops
    every thread's work and its error is raised once the helpers are done (none writes into the answer after)."""
    n = len(queries)
    threads = split_threads(n, workers)
    bounds = slice_bounds(n, threads, min(most_rows, CACHE_SLICE_ROWS))
    if len(bounds) <= 1:
        whole: np.ndarray = session.run([output], {INPUT_NAME: queries})[0]
        return whole
    result = np.empty((n, *answer_shape), dtype=np.float32)
    todo = iter(bounds)  # shared by the threads; next() on a list iterator holds the GIL
    failed: list[BaseException] = []

    def work() -> None:
        for start, stop in todo:
            if failed:
                return
            try:
                result[start:stop] = session.run([output], {INPUT_NAME: queries[start:stop]})[0]
            except BaseException as exc:  # the others stop at their next slice
                failed.append(exc)
                return

    helpers = []
    if threads > 1:
        pool = _helper_threads(workers - 1)
        helpers = [pool.submit(work) for _ in range(min(threads, len(bounds)) - 1)]
    work()
    for helper in helpers:  # one still queued behind another request's slices is cancelled: nothing left for it
        helper.cancel()
    cf.wait(helpers)
    if failed:
        raise failed[0]
    return result


def _shrink_options() -> Any:
    """Run options that hand the CPU arena's free chunks back at the end of the call (the last chunk of a large
    request): small requests keep the arena warm, a large one does not leave its high-water mark behind."""
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


@dataclass
class LoadedModel:
    """One verified, warmed-up version; immutable once built (swapping versions swaps these objects)."""

    name: str
    version: int
    manifest: dict[str, Any]
    session: Any  # one intra-op thread: every batch runs on it, large ones from several threads at once
    domain: InputDomain
    batcher: DynamicBatcher | None = field(default=None, repr=False)
    kind: str = TRAJECTORIES
    threshold: float | None = None  # feasibility classifiers: p_feasible >= threshold is "feasible"
    chunk_queries: int = DEFAULT_CHUNK_QUERIES  # most rows of one onnxruntime call (larger batches are split)
    workers: int = 1  # most threads one batch is split across (at least SPLIT_ROWS rows each: split_threads)

    @staticmethod
    def load(published: ModelVersion, threads: int, chunk_queries: int = DEFAULT_CHUNK_QUERIES) -> LoadedModel:
        """Build the session and run one query through it: a graph that cannot answer is not served."""
        kind = str(published.manifest.get("kind", TRAJECTORIES))
        if kind not in (TRAJECTORIES, FEASIBILITY):
            raise ValueError(f"manifest kind {kind!r} is neither {TRAJECTORIES!r} nor {FEASIBILITY!r}")
        output = OUTPUT_NAME if kind == TRAJECTORIES else FEASIBILITY_OUTPUT
        session = make_session(published.onnx_bytes, 1)
        names = ([i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()])
        if names != ([INPUT_NAME], [output]):
            raise ValueError(f"graph I/O is {names}, expected ([{INPUT_NAME!r}], [{output!r}])")
        out = session.run([output], {INPUT_NAME: _WARMUP_QUERY})[0]
        shape = (1, N_NODES, len(STATE_ORDER)) if kind == TRAJECTORIES else (1,)
        if out.shape != shape or out.dtype != np.float32 or not np.isfinite(out).all():
            raise ValueError(f"warm-up query gave shape {list(out.shape)}, {out.dtype} / non-finite values "
                             "(expected float32)")  # fmt: skip
        threshold = None
        if kind == FEASIBILITY:
            threshold = published.manifest.get("threshold")
            if not isinstance(threshold, int | float) or not 0.0 <= threshold <= 1.0:
                raise ValueError(f"a feasibility classifier's manifest needs a threshold in [0, 1], got {threshold!r}")
            threshold = float(threshold)
        domain = InputDomain.from_manifest(published.manifest.get("input_domain", {}), of_manifest(published.manifest))
        return LoadedModel(published.name, published.version, published.manifest, session, domain, None, kind,
                           threshold, chunk_queries, threads)  # fmt: skip

    @property
    def vehicle(self) -> VehicleProfile:
        """The vehicle profile this version was trained for (manifest ``vehicle``; none recorded: ``paper``)."""
        return self.domain.vehicle

    def run(self, queries: np.ndarray) -> np.ndarray:
        """float32 [N, 5] -> float32 [N, 31, 5] (or [N] p_feasible for a classifier); blocking, releases the GIL.

        Batches of more than ``CACHE_SLICE_ROWS`` (or ``chunk_queries``) rows run in slices written into one output
        array: onnxruntime's working memory is that of the slices in flight (``shrink_arena`` hands it back once
        large requests stop) and each latent tensor stays in cache. Batches of at least 2 x ``SPLIT_ROWS`` rows have
        their slices shared by up to ``workers`` threads (this one and helpers; ``split_threads``). Every row's
        answer is the same whichever slice and thread it ran in: one session, one intra-op thread."""
        output = OUTPUT_NAME if self.kind == TRAJECTORIES else FEASIBILITY_OUTPUT
        answer_shape = (N_NODES, len(STATE_ORDER)) if self.kind == TRAJECTORIES else ()
        return run_in_slices(self.session, output, queries, answer_shape, self.workers, self.chunk_queries)

    def shrink_arena(self) -> None:
        """Hand the free chunks of onnxruntime's CPU arena back (one warm-up query run with arena shrinkage).

        The core calls it a few seconds after the last large request, not at the end of each: shrinking after every
        large call made the next one grow the arena again, ~15 % of a 13 000-query call (docs/benchmarks.md)."""
        output = OUTPUT_NAME if self.kind == TRAJECTORIES else FEASIBILITY_OUTPUT
        self.session.run([output], {INPUT_NAME: _WARMUP_QUERY}, _shrink_options())


class DynamicBatcher:
    """Coalesces concurrent requests for one model version into fewer onnxruntime calls.

    Opportunistic: a request that finds a free runner starts at once (no added latency when idle);
    requests that arrive while all runners are busy wait, and the next free runner takes all of them
    (up to ``max_batch`` queries) in one call. ``max_delay_s`` > 0 additionally holds an idle runner
    that long for company. Requests of ``max_batch`` queries or more bypass the queue.
    """

    def __init__(
        self,
        run: Callable[[np.ndarray], np.ndarray],
        executor: cf.Executor,
        runners: int,
        max_batch: int,
        max_delay_s: float,
        on_batch: Callable[[int, float], None] | None = None,
    ) -> None:
        self._run = run
        self._executor = executor
        self._free = runners
        self._max_batch = max_batch
        self._max_delay_s = max_delay_s
        self._on_batch = on_batch
        self._pending: list[tuple[np.ndarray, asyncio.Future[np.ndarray]]] = []
        self._pending_rows = 0
        self._timer: asyncio.TimerHandle | None = None

    async def submit(self, queries: np.ndarray) -> np.ndarray:
        loop = asyncio.get_running_loop()
        if len(queries) >= self._max_batch:
            return await loop.run_in_executor(self._executor, self._timed_run, queries)
        future: asyncio.Future[np.ndarray] = loop.create_future()
        self._pending.append((queries, future))
        self._pending_rows += len(queries)
        if self._free > 0 and (self._max_delay_s <= 0 or self._pending_rows >= self._max_batch):
            self._dispatch(loop)
        elif self._free > 0 and self._timer is None:
            self._timer = loop.call_later(self._max_delay_s, self._dispatch, loop)
        return await future

    def _take(self) -> list[tuple[np.ndarray, asyncio.Future[np.ndarray]]]:
        taken: list[tuple[np.ndarray, asyncio.Future[np.ndarray]]] = []
        rows = 0
        while self._pending and (not taken or rows + len(self._pending[0][0]) <= self._max_batch):
            item = self._pending.pop(0)
            rows += len(item[0])
            taken.append(item)
        self._pending_rows -= rows
        return taken

    def _dispatch(self, loop: asyncio.AbstractEventLoop) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        if self._free <= 0 or not self._pending:
            return
        taken = [item for item in self._take() if not item[1].cancelled()]
        if not taken:
            self._dispatch(loop)
            return
        self._free -= 1
        batch = taken[0][0] if len(taken) == 1 else np.concatenate([q for q, _ in taken])
        job = loop.run_in_executor(self._executor, self._timed_run, batch)
        job.add_done_callback(lambda done: self._finish(loop, taken, done))

    def _finish(
        self,
        loop: asyncio.AbstractEventLoop,
        taken: list[tuple[np.ndarray, asyncio.Future[np.ndarray]]],
        done: asyncio.Future[np.ndarray],
    ) -> None:
        self._free += 1
        error = done.exception()
        start = 0
        for queries, future in taken:
            end = start + len(queries)
            if not future.done():  # a caller that went away (cancelled) gets nothing
                if error is not None:
                    future.set_exception(error)
                else:
                    future.set_result(done.result()[start:end])
            start = end
        if self._pending:
            self._dispatch(loop)

    def _timed_run(self, batch: np.ndarray) -> np.ndarray:
        start = time.perf_counter()
        out = self._run(batch)
        if self._on_batch is not None:
            self._on_batch(len(batch), time.perf_counter() - start)
        return out
