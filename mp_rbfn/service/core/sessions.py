"""onnxruntime sessions of loaded model versions, and the dynamic batcher that coalesces small requests.

A version is one of two kinds (manifest ``kind``): ``trajectories`` (the default: ``queries`` [N, 5] ->
``trajectories`` [N, 31, 5]) or ``feasibility`` (``queries`` [N, 5] -> ``p_feasible`` [N], with the served
``threshold`` in its manifest; see ``mp_rbfn.training.learning.feasibility``).
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import INPUT_NAME, N_NODES, OUTPUT_NAME, STATE_ORDER
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.registry import ModelVersion

log = logging.getLogger(__name__)

_WARMUP_QUERY = np.array([[10.0, 0.0, 30.0, 0.0, 0.0]], dtype=np.float32)
TRAJECTORIES = "trajectories"
FEASIBILITY = "feasibility"
FEASIBILITY_OUTPUT = "p_feasible"
# Queries per onnxruntime call of a large request. onnxruntime's memory scales with the rows of one call (the
# hidden layer of a 1024-unit model is 4 kB a query, and the arena keeps its high-water mark): 100 000 queries in
# one call grew it by ~2 GB and kept it; 8 192 per call peak at ~+200 MB and cost no measurable time
# (docs/benchmarks.md, "Memory").
DEFAULT_CHUNK_QUERIES = 8192
# Rows of one onnxruntime call of a large batch: the [512, K] latent tensor (4 MB at K = 2048) stays in cache
# between the graph's element-wise passes; 13 000 queries of the folded 2048-unit graph took 159 ms in slices of
# 512 against 377 ms in one call on 1 thread (128: 171, 1024: 174, 2048: 269; benchmarks/bench_graph.py).
CACHE_SLICE_ROWS = 512
# Batches up to this size run on a second, single-threaded session. A 2-thread call must wait until its second
# thread gets a core: on these 2 busy cores that made 50-query calls of v2 0.57 ms p50 but 1.6 ms mean (p90 5.7
# ms), against 0.58 / 0.61 ms (p90 0.72 ms) on one thread, with 0.58 ms of CPU instead of 0.80 (the partner spins
# while it waits). Quiet, one thread is as fast up to ~50 rows (0.39 against 0.37 ms) and slower beyond (128 rows:
# 0.96 against 0.78 ms), hence 64.
SINGLE_THREAD_ROWS = 64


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
    session: Any
    domain: InputDomain
    batcher: DynamicBatcher | None = field(default=None, repr=False)
    kind: str = TRAJECTORIES
    threshold: float | None = None  # feasibility classifiers: p_feasible >= threshold is "feasible"
    chunk_queries: int = DEFAULT_CHUNK_QUERIES  # most rows of one onnxruntime call (larger batches are split)
    # One intra-op thread, for batches of at most SINGLE_THREAD_ROWS; None when ``session`` has one thread itself.
    small_session: Any = field(default=None, repr=False)

    @staticmethod
    def load(published: ModelVersion, intra_op_threads: int, chunk_queries: int = DEFAULT_CHUNK_QUERIES) -> LoadedModel:
        """Build the session and run one query through it: a graph that cannot answer is not served."""
        kind = str(published.manifest.get("kind", TRAJECTORIES))
        if kind not in (TRAJECTORIES, FEASIBILITY):
            raise ValueError(f"manifest kind {kind!r} is neither {TRAJECTORIES!r} nor {FEASIBILITY!r}")
        output = OUTPUT_NAME if kind == TRAJECTORIES else FEASIBILITY_OUTPUT
        session = make_session(published.onnx_bytes, intra_op_threads)
        names = ([i.name for i in session.get_inputs()], [o.name for o in session.get_outputs()])
        if names != ([INPUT_NAME], [output]):
            raise ValueError(f"graph I/O is {names}, expected ([{INPUT_NAME!r}], [{output!r}])")
        out = session.run([output], {INPUT_NAME: _WARMUP_QUERY})[0]
        shape = (1, N_NODES, len(STATE_ORDER)) if kind == TRAJECTORIES else (1,)
        if out.shape != shape or not np.isfinite(out).all():
            raise ValueError(f"warm-up query gave shape {list(out.shape)} / non-finite values")
        threshold = None
        if kind == FEASIBILITY:
            threshold = published.manifest.get("threshold")
            if not isinstance(threshold, int | float) or not 0.0 <= threshold <= 1.0:
                raise ValueError(f"a feasibility classifier's manifest needs a threshold in [0, 1], got {threshold!r}")
            threshold = float(threshold)
        domain = InputDomain.from_manifest(published.manifest.get("input_domain", {}))
        small = None
        if intra_op_threads > 1:
            small = make_session(published.onnx_bytes, 1)
            if not np.array_equal(small.run([output], {INPUT_NAME: _WARMUP_QUERY})[0], out):
                # an answer must not depend on the batch size: this graph's kernels split work differently per
                # thread count, so every batch goes to the multi-threaded session
                log.warning("%s/%d: one thread answers differently; no single-threaded session",
                            published.name, published.version)  # fmt: skip
                small = None
        return LoadedModel(published.name, published.version, published.manifest, session, domain, None, kind,
                           threshold, chunk_queries, small)  # fmt: skip

    def run(self, queries: np.ndarray) -> np.ndarray:
        """float32 [N, 5] -> float32 [N, 31, 5] (or [N] p_feasible for a classifier); blocking, releases the GIL.
        Small batches (``SINGLE_THREAD_ROWS``) go to the single-threaded session.

        Larger batches run in slices of at most ``chunk_queries`` and ``CACHE_SLICE_ROWS`` rows written into one
        output array: onnxruntime's working memory is that of one slice (``shrink_arena`` hands it back once large
        requests stop), and its latent tensor stays in cache."""
        output = OUTPUT_NAME if self.kind == TRAJECTORIES else FEASIBILITY_OUTPUT
        n, step = len(queries), min(self.chunk_queries, CACHE_SLICE_ROWS)
        if n <= SINGLE_THREAD_ROWS and self.small_session is not None:
            small: np.ndarray = self.small_session.run([output], {INPUT_NAME: queries})[0]
            return small
        if n <= step:
            out: np.ndarray = self.session.run([output], {INPUT_NAME: queries})[0]
            return out
        first = self.session.run([output], {INPUT_NAME: queries[:step]})[0]
        result = np.empty((n, *first.shape[1:]), dtype=first.dtype)
        result[:step] = first
        del first
        for start in range(step, n, step):
            result[start : start + step] = self.session.run([output], {INPUT_NAME: queries[start : start + step]})[0]
        return result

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
