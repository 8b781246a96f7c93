"""onnxruntime sessions of loaded model versions, and the dynamic batcher that coalesces small requests.

A version is one of two kinds (manifest ``kind``): ``trajectories`` (the default: ``queries`` [N, F] ->
``trajectories`` [N, 31, 5] and, where the model has it, ``accelerations`` [N, 31]; F = 5, or 6 in the a0 variant)
or ``feasibility`` (``queries`` [N, 5] -> ``p_feasible`` [N], with the served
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
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import (
    ACCELERATIONS_NAME,
    INPUT_NAME,
    N_NODES,
    OUTPUT_NAME,
    QUERY_FIELDS,
    QUERY_FIELDS_A0,
    STATE_ORDER,
    VARIANTS,
    query_fields,
    variant_of,
)
from mp_rbfn.kernel.vehicle import VehicleProfile, of_manifest
from mp_rbfn.service.core.geometry import InputDomain
from mp_rbfn.service.registry import ModelVersion

log = logging.getLogger(__name__)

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
    """``run_outputs_in_slices`` of one output: float32 [N, *answer_shape]."""
    return run_outputs_in_slices(session, (output,), queries, (answer_shape,), workers, most_rows)[0]


def run_outputs_in_slices(session: Any, outputs: Sequence[str], queries: np.ndarray,
                          answer_shapes: Sequence[tuple[int, ...]], workers: int = 1,
                          most_rows: int = CACHE_SLICE_ROWS) -> list[np.ndarray]:  # fmt: skip
    """``session`` (one intra-op thread) over ``queries`` [N, F] -> the ``outputs`` asked for, float32 [N, *shape]
    each (onnxruntime copies out only those), in slices of at most ``most_rows`` and ``CACHE_SLICE_ROWS`` rows
    written into one array per output, by ``split_threads(N, workers)`` threads (the calling thread and helpers),
    each taking the next slice when it is free. A failing slice stops every thread's work and its error is raised
    once the helpers are done (none writes into the answer after)."""
    n = len(queries)
    names = list(outputs)
    threads = split_threads(n, workers)
    bounds = slice_bounds(n, threads, min(most_rows, CACHE_SLICE_ROWS))
    if len(bounds) <= 1:
        whole: list[np.ndarray] = session.run(names, {INPUT_NAME: queries})
        return whole
    results = [np.empty((n, *shape), dtype=np.float32) for shape in answer_shapes]
    todo = iter(bounds)  # shared by the threads; next() on a list iterator holds the GIL
    failed: list[BaseException] = []

    def work() -> None:
        for start, stop in todo:
            if failed:
                return
            try:
                for result, part in zip(results, session.run(names, {INPUT_NAME: queries[start:stop]}), strict=True):
                    result[start:stop] = part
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
    return results


def _shrink_options() -> Any:
    """Run options that hand the CPU arena's free chunks back at the end of the call (the last chunk of a large
    request): small requests keep the arena warm, a large one does not leave its high-water mark behind."""
    import onnxruntime as ort

    options = ort.RunOptions()
    options.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
    return options


def manifest_fields(manifest: dict[str, Any], width: int | None = None) -> tuple[str, ...]:
    """A version's query fields: its manifest's ``query_fields``, else those of the graph's input width ``width``
    (6: the a0 variant's), else the paper's five (SPEC "Initial acceleration"). ValueError for fields no OCP variant
    takes or that contradict ``width``."""
    declared = manifest.get("query_fields")
    if declared is None:
        fields = QUERY_FIELDS_A0 if width == len(QUERY_FIELDS_A0) else QUERY_FIELDS  # any other width: refused below
    elif tuple(declared) in (QUERY_FIELDS, QUERY_FIELDS_A0):
        fields = tuple(declared)
    else:
        known = f"{list(QUERY_FIELDS)} nor {list(QUERY_FIELDS_A0)}"
        raise ValueError(f"manifest query_fields {declared!r} are neither {known}")
    if width is not None and width != len(fields):
        raise ValueError(f"the graph takes queries of {width} fields, its manifest's query_fields are {list(fields)}")
    return fields


def manifest_variant(manifest: dict[str, Any], fields: tuple[str, ...]) -> str:
    """The OCP variant a version answers: manifest ``ocp_variant``, else that of its fields."""
    variant = manifest.get("ocp_variant", variant_of(fields))
    if variant not in VARIANTS or tuple(query_fields(variant)) != fields:
        raise ValueError(f"manifest ocp_variant {variant!r} does not take the query fields {list(fields)}")
    return str(variant)


def manifest_outputs(manifest: dict[str, Any]) -> tuple[str, ...]:
    """The outputs a trajectory version's manifest lists (none listed: ``trajectories`` alone)."""
    return tuple(manifest.get("outputs", (OUTPUT_NAME,)))


def _warmup_query(fields: tuple[str, ...]) -> np.ndarray:
    row = {"v0": 10.0, "delta0": 0.0, "a0": 0.0, "xf": 30.0, "yf": 0.0, "thetaf": 0.0}
    return np.array([[row[f] for f in fields]], dtype=np.float32)


def _input_width(session: Any) -> int | None:
    shape = session.get_inputs()[0].shape
    return shape[1] if len(shape) == 2 and isinstance(shape[1], int) else None


# The outputs of each kind of graph: the first is always run; the others only when a request asks for them.
_GRAPH_OUTPUTS = {
    TRAJECTORIES: ((OUTPUT_NAME,), (OUTPUT_NAME, ACCELERATIONS_NAME)),
    FEASIBILITY: ((FEASIBILITY_OUTPUT,),),
}
_OUTPUT_SHAPES = {OUTPUT_NAME: (N_NODES, len(STATE_ORDER)), ACCELERATIONS_NAME: (N_NODES,), FEASIBILITY_OUTPUT: ()}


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
    outputs: tuple[str, ...] = (OUTPUT_NAME,)  # the graph's outputs (trajectories[, accelerations]; p_feasible)
    variant: str = "free-a0"  # the OCP variant it answers ("a0": a(0) = a0, the query's third field)

    @staticmethod
    def load(published: ModelVersion, threads: int, chunk_queries: int = DEFAULT_CHUNK_QUERIES) -> LoadedModel:
        """Build the session and run one query through it: a graph that cannot answer is not served. Its query
        fields (manifest ``query_fields``, else the graph's input width) and outputs must agree with the graph."""
        manifest = published.manifest
        kind = str(manifest.get("kind", TRAJECTORIES))
        if kind not in (TRAJECTORIES, FEASIBILITY):
            raise ValueError(f"manifest kind {kind!r} is neither {TRAJECTORIES!r} nor {FEASIBILITY!r}")
        session = make_session(published.onnx_bytes, 1)
        inputs, outputs = [i.name for i in session.get_inputs()], tuple(o.name for o in session.get_outputs())
        allowed = _GRAPH_OUTPUTS[kind]
        if inputs != [INPUT_NAME] or outputs not in allowed:
            expected = " or ".join(str(list(o)) for o in allowed)
            raise ValueError(f"graph I/O is {inputs} -> {list(outputs)}, expected [{INPUT_NAME!r}] -> {expected}")
        if kind == TRAJECTORIES and "outputs" in manifest and manifest_outputs(manifest) != outputs:
            raise ValueError(f"the manifest lists outputs {manifest['outputs']}, the graph has {list(outputs)}")
        fields = manifest_fields(manifest, _input_width(session))
        variant = manifest_variant(manifest, fields)
        answers = session.run(list(outputs), {INPUT_NAME: _warmup_query(fields)})
        for name, out in zip(outputs, answers, strict=True):
            shape = (1, *_OUTPUT_SHAPES[name])
            if out.shape != shape or out.dtype != np.float32 or not np.isfinite(out).all():
                raise ValueError(f"warm-up query gave {name} of shape {list(out.shape)}, {out.dtype} / non-finite "
                                 f"values (expected float32 {list(shape)})")  # fmt: skip
        threshold = None
        if kind == FEASIBILITY:
            threshold = manifest.get("threshold")
            if not isinstance(threshold, int | float) or not 0.0 <= threshold <= 1.0:
                raise ValueError(f"a feasibility classifier's manifest needs a threshold in [0, 1], got {threshold!r}")
            threshold = float(threshold)
        domain = InputDomain.from_manifest(manifest.get("input_domain", {}), of_manifest(manifest), fields)
        return LoadedModel(published.name, published.version, manifest, session, domain, None, kind, threshold,
                           chunk_queries, threads, outputs, variant)  # fmt: skip

    @property
    def vehicle(self) -> VehicleProfile:
        """The vehicle profile this version was trained for (manifest ``vehicle``; none recorded: ``paper``)."""
        return self.domain.vehicle

    @property
    def fields(self) -> tuple[str, ...]:
        """The query fields, in order (``QUERY_FIELDS``, or ``QUERY_FIELDS_A0`` in the a0 variant)."""
        return self.domain.fields

    @property
    def has_accelerations(self) -> bool:
        return ACCELERATIONS_NAME in self.outputs

    def run(self, queries: np.ndarray) -> np.ndarray:
        """float32 [N, F] -> float32 [N, 31, 5] (or [N] p_feasible for a classifier); blocking, releases the GIL.

        Batches of more than ``CACHE_SLICE_ROWS`` (or ``chunk_queries``) rows run in slices written into one output
        array: onnxruntime's working memory is that of the slices in flight (``shrink_arena`` hands it back once
        large requests stop) and each latent tensor stays in cache. Batches of at least 2 x ``SPLIT_ROWS`` rows have
        their slices shared by up to ``workers`` threads (this one and helpers; ``split_threads``). Every row's
        answer is the same whichever slice and thread it ran in: one session, one intra-op thread."""
        return self.run_outputs(queries, accelerations=False)[0]

    def run_outputs(self, queries: np.ndarray, accelerations: bool) -> Outputs:
        """``run``, and with ``accelerations`` (a model that has them) also accelerations float32 [N, 31]; without,
        onnxruntime is asked for the first output only (the second is not copied out)."""
        names = self.outputs[:2] if accelerations and self.has_accelerations else self.outputs[:1]
        shapes = [_OUTPUT_SHAPES[name] for name in names]
        answers = run_outputs_in_slices(self.session, names, queries, shapes, self.workers, self.chunk_queries)
        return answers[0], answers[1] if len(answers) > 1 else None

    def shrink_arena(self) -> None:
        """Hand the free chunks of onnxruntime's CPU arena back (one warm-up query run with arena shrinkage).

        The core calls it a few seconds after the last large request, not at the end of each: shrinking after every
        large call made the next one grow the arena again, ~15 % of a 13 000-query call (docs/benchmarks.md)."""
        self.session.run(list(self.outputs[:1]), {INPUT_NAME: _warmup_query(self.fields)}, _shrink_options())


Outputs = tuple[np.ndarray, np.ndarray | None]  # trajectories (or p_feasible), accelerations where asked


class DynamicBatcher:
    """Coalesces concurrent requests for one model version into fewer onnxruntime calls.

    Opportunistic: a request that finds a free runner starts at once (no added latency when idle);
    requests that arrive while all runners are busy wait, and the next free runner takes all of them
    (up to ``max_batch`` queries) in one call. ``max_delay_s`` > 0 additionally holds an idle runner
    that long for company. Requests of ``max_batch`` queries or more bypass the queue.

    ``run_outputs`` (``LoadedModel.run_outputs``): how to run a batch some of whose requests asked for the second
    output (``submit(..., accelerations=True)``); a coalesced batch runs it when any of its requests asked, and each
    request gets its rows of what it asked for (the others None). Without it, ``run`` alone serves every batch.
    """

    def __init__(
        self,
        run: Callable[[np.ndarray], np.ndarray],
        executor: cf.Executor,
        runners: int,
        max_batch: int,
        max_delay_s: float,
        on_batch: Callable[[int, float], None] | None = None,
        run_outputs: Callable[[np.ndarray, bool], Outputs] | None = None,
    ) -> None:
        self._run_outputs = run_outputs or (lambda batch, both: (run(batch), None))
        self._executor = executor
        self._free = runners
        self._max_batch = max_batch
        self._max_delay_s = max_delay_s
        self._on_batch = on_batch
        self._pending: list[tuple[np.ndarray, bool, asyncio.Future[Outputs]]] = []
        self._pending_rows = 0
        self._timer: asyncio.TimerHandle | None = None

    async def submit(self, queries: np.ndarray) -> np.ndarray:
        """The first output (trajectories) of ``queries``."""
        return (await self.submit_outputs(queries, False))[0]

    async def submit_outputs(self, queries: np.ndarray, accelerations: bool) -> Outputs:
        """The first output of ``queries`` and, with ``accelerations``, the second (else None)."""
        loop = asyncio.get_running_loop()
        if len(queries) >= self._max_batch:
            return await loop.run_in_executor(self._executor, self._timed_run, queries, accelerations)
        future: asyncio.Future[Outputs] = loop.create_future()
        self._pending.append((queries, accelerations, future))
        self._pending_rows += len(queries)
        if self._free > 0 and (self._max_delay_s <= 0 or self._pending_rows >= self._max_batch):
            self._dispatch(loop)
        elif self._free > 0 and self._timer is None:
            self._timer = loop.call_later(self._max_delay_s, self._dispatch, loop)
        return await future

    def _take(self) -> list[tuple[np.ndarray, bool, asyncio.Future[Outputs]]]:
        taken: list[tuple[np.ndarray, bool, asyncio.Future[Outputs]]] = []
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
        taken = [item for item in self._take() if not item[2].cancelled()]
        if not taken:
            self._dispatch(loop)
            return
        self._free -= 1
        batch = taken[0][0] if len(taken) == 1 else np.concatenate([q for q, _, _ in taken])
        both = any(asked for _, asked, _ in taken)
        job = loop.run_in_executor(self._executor, self._timed_run, batch, both)
        job.add_done_callback(lambda done: self._finish(loop, taken, done))

    def _finish(
        self,
        loop: asyncio.AbstractEventLoop,
        taken: list[tuple[np.ndarray, bool, asyncio.Future[Outputs]]],
        done: asyncio.Future[Outputs],
    ) -> None:
        self._free += 1
        error = done.exception()
        start = 0
        for queries, asked, future in taken:
            end = start + len(queries)
            if not future.done():  # a caller that went away (cancelled) gets nothing
                if error is not None:
                    future.set_exception(error)
                else:
                    first, second = done.result()
                    future.set_result((first[start:end], second[start:end] if asked and second is not None else None))
            start = end
        if self._pending:
            self._dispatch(loop)

    def _timed_run(self, batch: np.ndarray, accelerations: bool) -> Outputs:
        start = time.perf_counter()
        out = self._run_outputs(batch, accelerations)
        if self._on_batch is not None:
            self._on_batch(len(batch), time.perf_counter() - start)
        return out
