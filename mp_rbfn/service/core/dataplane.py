"""The inference core: everything the transports share. REST routes and gRPC servicers only convert their
wire format to these calls and back.

``predict`` validates a batch, picks the model version, marks in-domain queries, runs the (batched)
onnxruntime session and frames the result; ``predict_grid`` builds the planner's candidate grid first.
Every answer carries, per query, ``in_domain``, ``p_feasible`` (the feasibility classifier serving that
version: the one its manifest pins, else the default of ``settings.feasibility_model``; NaN when none; never
above its threshold outside the domain: ``trusted_p_feasible``) and ``kinematic_violation`` (``core.kinematics``).
``feasible_only`` grid requests classify first and run the trajectory model only on the accepted queries, then
drop trajectories over ``KINEMATIC_TOLERANCE``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import contextlib
import dataclasses
import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from mp_rbfn.kernel.contract import (
    ACCELERATIONS_NAME,
    N_NODES,
    QUERY_FIELDS,
    STATE_ORDER,
    TIME_GRID,
    initial_acceleration_range,
    initial_gg_use,
    initial_state_admissible,
    initial_steering_limit,
    lateral_acceleration,
    r_max,
    r_min,
    validate_queries,
)
from mp_rbfn.kernel.errors import (
    BatchTooLargeError,
    InvalidQueryError,
    MpRbfnError,
    OutputNotAvailableError,
    QueryWidthError,
    ServerShuttingDownError,
)
from mp_rbfn.kernel.vehicle import VehicleProfile, of_manifest
from mp_rbfn.service.core.geometry import GridSpec, InputDomain, Pose, to_global
from mp_rbfn.service.core.kinematics import KINEMATIC_TOLERANCE, kinematic_violation
from mp_rbfn.service.core.memory import heap_trimmer
from mp_rbfn.service.core.metrics import Metrics
from mp_rbfn.service.core.sessions import (
    FEASIBILITY,
    TRAJECTORIES,
    DynamicBatcher,
    LoadedModel,
    Outputs,
    background_priority,
    manifest_fields,
    manifest_outputs,
    manifest_variant,
)
from mp_rbfn.service.core.store import ModelStore, VersionNotLoadedError
from mp_rbfn.service.settings import ServeSettings

log = logging.getLogger(__name__)

T = TypeVar("T")
# Batches from this size on are checked, framed and (by the transports) decoded and encoded on a worker thread:
# below it the thread hop (~0.1 ms) costs more than the work, above it the work would hold the event loop (a
# 100 000-query batch held it for seconds, every other client and the health checks waited; issue 13).
OFF_LOOP_ROWS = 2048
# Batches up to this size run onnxruntime on the event loop itself: a 50-query call takes ~0.2 ms, less than the hop
# to a worker thread and back, which on a busy machine cost 1-3 ms a request (the woken thread and the loop take
# turns for the GIL and the cores); 256 queries are ~1 ms of the loop's time.
INLINE_ROWS = 256
_TRIM_ROUNDS = 3  # seconds after a large request in which the heap is trimmed, once a second (encoding ends later)
_TIME_S = tuple(round(float(t), 6) for t in TIME_GRID)  # the answers' sample times, rounded once (not per answer)


@dataclass(frozen=True)
class Prediction:
    model: str
    version: int
    queries: np.ndarray  # float32 [N, F], as served (the grid's points for grid requests); F = len(fields)
    trajectories: np.ndarray  # float32 [N, 31, 5], SPEC state order, vehicle frame unless an origin was given
    in_domain: np.ndarray  # bool [N]
    p_feasible: np.ndarray  # float32 [N] in 0..1; NaN where no feasibility classifier serves the model
    kinematic_violation: np.ndarray  # float32 [N] >= 0 (core.kinematics)
    feasibility: Feasibility | None = None  # the classifier that answered p_feasible
    dropped: dict[str, int] = field(default_factory=dict)  # feasible_only: queries dropped, by reason
    empty_reason: str | None = None  # grid answers with no point: why (none in the domain, or all dropped)
    accelerations: np.ndarray | None = None  # float32 [N, 31] m/s^2, only when the request asked for them
    fields: tuple[str, ...] = QUERY_FIELDS  # the answering model's query fields (the columns of queries)


@dataclass(frozen=True)
class Feasibility:
    """Which classifier gave ``p_feasible`` and the threshold it is served with (its manifest's)."""

    model: str
    version: int
    threshold: float


class InferenceCore:
    def __init__(self, settings: ServeSettings, metrics: Metrics | None = None) -> None:
        self.settings = settings
        self.metrics = metrics or Metrics()
        self.executor = cf.ThreadPoolExecutor(settings.runners + 1, "ort", initializer=background_priority)
        # Decoding, validation, grids and encoding of large requests: their own threads, so they never queue
        # behind onnxruntime calls (nor those behind them).
        self.codec = cf.ThreadPoolExecutor(max_workers=2, thread_name_prefix="codec", initializer=background_priority)
        self.store = ModelStore(
            settings.models_dir, settings.threads, self.metrics, settings.chunk_queries, settings.max_loaded_versions
        )
        self.store.batcher_factory = self._make_batcher
        # Set when the transports stop accepting: the server reports not ready and idle streams end.
        self.closing = asyncio.Event()
        self.draining = False  # the core refuses new work
        self.in_flight = 0
        self._watcher: asyncio.Task[None] | None = None
        self._trimmer: asyncio.Task[None] | None = None
        self._trim_rounds = 0  # > 0: a large request ended recently, trim the heap

    # -- lifecycle --------------------------------------------------------------------------------
    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self.executor, self.store.refresh)
        self._watcher = asyncio.create_task(self.store.watch(self.settings.poll_interval_s, self.executor))
        self._trimmer = asyncio.create_task(self._trim_heap())

    async def drain(self, grace_s: float) -> None:
        """Refuse new work, wait up to ``grace_s`` for in-flight requests, stop the watcher."""
        self.draining = True
        deadline = time.monotonic() + grace_s
        while self.in_flight and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        for task in (self._watcher, self._trimmer):
            if task:
                task.cancel()
        self.executor.shutdown(wait=False)
        self.codec.shutdown(wait=False)

    async def off_loop(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on a codec thread: for work on large requests that would otherwise hold the event loop."""
        return await asyncio.get_running_loop().run_in_executor(self.codec, functools.partial(fn, *args))

    async def _maybe_off_loop(self, rows: int, fn: Callable[..., T], *args: Any) -> T:
        return await self.off_loop(fn, *args) if rows >= OFF_LOOP_ROWS else fn(*args)

    def large_request_done(self) -> None:
        """A request of at least ``chunk_queries`` ended: trim the heap over the next seconds."""
        self._trim_rounds = _TRIM_ROUNDS

    async def _trim_heap(self) -> None:
        # Large buffers are unmapped when freed (core.memory.bound_heap); the many small ones of a large request
        # (the rows of a JSON body, answer pieces) leave free heap pages, which malloc_trim hands back (a few ms, on
        # a codec thread); only after large requests, so small ones never pay for it. In the last round (~2 s after
        # the last large request) the sessions' arenas give back their free chunks first.
        trim = heap_trimmer()
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(1.0)
            if self._trim_rounds > 0:
                self._trim_rounds -= 1
                if self._trim_rounds == 0:
                    await loop.run_in_executor(self.executor, self._shrink_arenas)
                if trim is not None:
                    await self.off_loop(trim, 0)

    def _shrink_arenas(self) -> None:
        for versions in list(self.store.snapshot.values()):
            for loaded in list(versions.values()):
                try:
                    loaded.shrink_arena()
                except Exception:  # a session that cannot run a warm-up query now keeps its arena; never fatal
                    log.warning("could not shrink the arena of %s/%d", loaded.name, loaded.version, exc_info=True)

    @property
    def stopping(self) -> bool:
        return self.closing.is_set()

    @stopping.setter
    def stopping(self, value: bool) -> None:
        if value:
            self.closing.set()
        else:
            self.closing.clear()

    @property
    def ready(self) -> bool:
        return not (self.stopping or self.draining) and bool(self.store.snapshot)

    def _make_batcher(self, model: LoadedModel) -> DynamicBatcher | None:
        if not self.settings.batching:
            return None
        labels = (model.name, str(model.version))

        def on_batch(rows: int, seconds: float) -> None:
            self.metrics.batch_size.labels(*labels).observe(rows)
            self.metrics.inference_latency.labels(*labels).observe(seconds)

        return DynamicBatcher(
            model.run, self.executor, self.settings.runners, self.settings.max_batch_queries,
            self.settings.max_queue_delay_ms / 1e3, on_batch, model.run_outputs,
        )  # fmt: skip

    # -- requests ---------------------------------------------------------------------------------
    async def predict(
        self,
        queries: Any,
        *,
        model: str | None = None,
        version: int | None = None,
        origin: Pose | None = None,
        strict: bool | None = None,
        accelerations: bool = False,
        transport: str = "core",
    ) -> Prediction:
        """Trajectories for a batch of queries [N, F] (F: the model's query fields); raises a domain error naming
        what is wrong. ``accelerations``: also the model's accelerations [N, 31] (OutputNotAvailableError for a
        model without them)."""
        with self._request(transport) as scope:
            loaded = await self._get(model or self.settings.default_model, version)
            check_output(loaded, accelerations)
            batch = await self._maybe_off_loop(_rows(queries), self._check, queries, loaded)
            strict = self.settings.strict if strict is None else strict
            result = await self._run(loaded, batch, origin, strict, accelerations=accelerations)
            return scope.answered(result)

    async def predict_grid(
        self,
        spec: GridSpec,
        *,
        model: str | None = None,
        version: int | None = None,
        origin: Pose | None = None,
        feasible_only: bool = False,
        transport: str = "core",
        check_size: Callable[[int], None] | None = None,
        accelerations: bool = False,
    ) -> Prediction:
        """The candidate grid of ``spec`` and its trajectories. ``feasible_only``: only the queries whose
        p_feasible reaches the threshold and whose trajectory's kinematic_violation is within
        KINEMATIC_TOLERANCE (``Prediction.dropped`` counts the others). A grid left with no point (none in the
        model's domain, or all dropped) is an answer with N = 0 and ``empty_reason`` saying which. ``check_size``:
        a transport's own limit, called with the grid's query count before inference (it raises to refuse it).
        A model of the a0 variant needs ``spec.a0`` (there is no default initial acceleration: the planner's own is
        the one that matters); a model of the paper's refuses it."""
        with self._request(transport) as scope:
            loaded = await self._get(model or self.settings.default_model, version)
            check_output(loaded, accelerations)
            check_grid_start(loaded, spec)
            validate_queries([[*spec.start, 0.0, 0.0, 0.0]], loaded.vehicle, loaded.fields)  # a valid start state
            batch = await self.off_loop(spec.queries, loaded.domain, self.settings.max_queries)
            self._check_size(len(batch))
            if check_size is not None:
                check_size(len(batch))
            result = await self._run(
                loaded, batch, origin, strict=False, feasible_only=feasible_only, accelerations=accelerations
            )
            if len(result.queries) == 0:  # an empty grid is an answer (N = 0), with the reason (SPEC)
                why = _dropped_reason(result) if len(batch) else _outside_reason(spec, loaded.domain)
                result = dataclasses.replace(result, empty_reason=why)
            return scope.answered(result)

    def _check(self, queries: Any, loaded: LoadedModel) -> np.ndarray:
        if isinstance(queries, np.ndarray) and queries.ndim == 2:
            self._check_size(len(queries))  # before any copy of a huge batch
        queries = _as_rows_array(queries)  # (after: rows keep their errors' order, the width before the size)
        check_width(queries, loaded.name, loaded.fields)
        checked = validate_queries(queries, loaded.vehicle, loaded.fields)
        self._check_size(len(checked))
        batch = checked.astype(np.float32)
        overflow = ~np.isfinite(batch)
        if overflow.any():  # finite in float64, inf in float32 (|value| > 3.4e38)
            row, col = map(int, np.argwhere(overflow)[0])
            raise InvalidQueryError(
                f"query {row}: {loaded.fields[col]} = {checked[row, col]} exceeds the float32 range of a query"
            )
        return batch

    def _check_size(self, n: int) -> None:
        if n > self.settings.max_queries:
            raise BatchTooLargeError(f"{n} queries in one request; the limit is {self.settings.max_queries}")

    async def _run(
        self,
        loaded: LoadedModel,
        batch: np.ndarray,
        origin: Pose | None,
        strict: bool,
        feasible_only: bool = False,
        accelerations: bool = False,
    ) -> Prediction:
        in_domain = await self._maybe_off_loop(len(batch), loaded.domain.contains, batch)
        if strict and not in_domain.all():
            bad = np.nonzero(~in_domain)[0]
            raise InvalidQueryError(
                f"{bad.size} of {len(batch)} queries lie outside the input domain of {loaded.name} "
                f"version {loaded.version} (first: query {int(bad[0])} = {batch[bad[0]].tolist()}); "
                "send strict=false to get them anyway"
            )
        loop = asyncio.get_running_loop()
        classifier = self.classifier_for(loaded)
        if classifier is None and (pin := _pinned_classifier(loaded)) is not None:  # not loaded now: load it
            with contextlib.suppress(MpRbfnError):  # not served: p_feasible is NaN, as without a classifier
                await self._get(pin[0], pin[1], FEASIBILITY)
            classifier = self.classifier_for(loaded)
        info = None
        if classifier is not None:
            info = Feasibility(classifier.name, classifier.version, classifier.threshold or 0.0)
        p_feasible: np.ndarray | None = None
        dropped: dict[str, int] = {}
        if feasible_only and classifier is not None and len(batch):
            p_feasible = await loop.run_in_executor(self.executor, _classify, classifier, batch, loaded.fields)
            p_feasible = trusted_p_feasible(p_feasible, batch, in_domain, classifier, loaded.fields)
            keep = p_feasible >= classifier.threshold
            dropped["p_feasible"] = int(len(batch) - keep.sum())
            batch, in_domain, p_feasible = batch[keep], in_domain[keep], p_feasible[keep]
        if len(batch):
            out, acc = await self._trajectories(loaded, batch, accelerations)
        else:
            out, acc = np.zeros((0, N_NODES, len(STATE_ORDER)), np.float32), None
        if accelerations and acc is None:
            acc = np.zeros((len(out), N_NODES), np.float32)
        checked = self._maybe_off_loop(
            len(out), _checked_violation, batch, out, self.settings.chunk_queries, loaded.vehicle
        )
        if p_feasible is None and len(batch) > INLINE_ROWS:
            # the classifier's onnxruntime call and the kinematic check side by side, on their own threads
            classified = loop.run_in_executor(self.executor, self._p_feasible, classifier, batch, loaded.fields)
            probabilities, violation = await asyncio.gather(classified, checked)
        else:
            probabilities = self._p_feasible(classifier, batch, loaded.fields) if p_feasible is None else p_feasible
            violation = await checked
        if acc is not None:
            _check_finite_accelerations(batch, acc)
        if p_feasible is None and classifier is not None:
            probabilities = trusted_p_feasible(probabilities, batch, in_domain, classifier, loaded.fields)
        p_feasible = probabilities
        if feasible_only:
            keep = violation <= KINEMATIC_TOLERANCE
            dropped["kinematic_violation"] = int(len(batch) - keep.sum())
            if not keep.all():
                batch, in_domain, p_feasible, violation, out = (
                    batch[keep],
                    in_domain[keep],
                    p_feasible[keep],
                    violation[keep],
                    out[keep],
                )
                acc = acc[keep] if acc is not None else None
        if origin is not None:
            out = await self._maybe_off_loop(len(out), to_global, out if out.flags.writeable else out.copy(), origin)
        labels = (loaded.name, str(loaded.version))
        self.metrics.child(self.metrics.trajectories, *labels).inc(len(batch))
        self.metrics.child(self.metrics.request_size, *labels).observe(len(batch))
        for reason, count in dropped.items():
            self.metrics.dropped.labels(*labels, reason).inc(count)
        return Prediction(loaded.name, loaded.version, batch, out, in_domain, p_feasible, violation, info, dropped,
                          accelerations=acc, fields=loaded.fields)  # fmt: skip

    async def _trajectories(self, loaded: LoadedModel, batch: np.ndarray, accelerations: bool) -> Outputs:
        """The trajectories of ``batch`` and, with ``accelerations``, its accelerations (else None)."""
        if loaded.batcher is not None:
            return await loaded.batcher.submit_outputs(batch, accelerations)
        start = time.perf_counter()
        out: Outputs
        if len(batch) <= INLINE_ROWS:
            out = loaded.run_outputs(batch, accelerations)
        else:
            loop = asyncio.get_running_loop()
            out = await loop.run_in_executor(self.executor, loaded.run_outputs, batch, accelerations)
        labels = (loaded.name, str(loaded.version))
        self.metrics.child(self.metrics.batch_size, *labels).observe(len(batch))
        self.metrics.child(self.metrics.inference_latency, *labels).observe(time.perf_counter() - start)
        return out

    @staticmethod
    def _p_feasible(classifier: LoadedModel | None, batch: np.ndarray, fields: tuple[str, ...]) -> np.ndarray:
        if classifier is None or not len(batch):
            return np.full(len(batch), np.nan, dtype=np.float32)
        return _classify(classifier, batch, fields)

    async def _get(self, name: str, version: int | None, kind: str = TRAJECTORIES) -> LoadedModel:
        """``store.get``; a published version that is not loaded now is loaded off the event loop."""
        try:
            return self.store.get(name, version, kind)
        except VersionNotLoadedError:
            assert version is not None  # defaults are always loaded
            loop = asyncio.get_running_loop()
            return await loop.run_in_executor(self.executor, self.store.load_pinned, name, version, kind)

    def classifier_for(self, loaded: LoadedModel) -> LoadedModel | None:
        """The feasibility classifier of a trajectory version: the one its manifest pins (``feasibility``:
        ``{"model": name, "version"?: int}``), else the default of ``settings.feasibility_model``; None when
        that is not loaded, was trained for other vehicle parameters or takes a field the model's queries lack (a
        paper-variant classifier serves an a0 model of its vehicle on the queries without a0: ``_classify``)."""
        pin = loaded.manifest.get("feasibility")
        name = pin.get("model") if isinstance(pin, dict) else self.settings.feasibility_model
        version = pin.get("version") if isinstance(pin, dict) else None
        if not name or name not in self.store.snapshot:
            return None
        try:
            classifier = self.store.get(str(name), version, kind=FEASIBILITY)
        except MpRbfnError:
            return None
        if not loaded.vehicle.same_vehicle(classifier.vehicle):
            return None  # trained for another vehicle: its probabilities do not apply
        if not set(classifier.fields) <= set(loaded.fields):
            return None  # it needs a field (a0) that the model's queries do not have
        return classifier

    def _request(self, transport: str) -> _RequestScope:
        if self.draining:
            self.metrics.failures.labels(transport, "ServerShuttingDownError").inc()
            raise ServerShuttingDownError("the server is shutting down; retry on another replica")
        return _RequestScope(self, transport)

    # -- descriptions -----------------------------------------------------------------------------
    def describe_models(self) -> list[dict[str, Any]]:
        snapshot = self.store.snapshot
        out = []
        for name in sorted(snapshot):
            versions = self.versions(name)
            default = self.store.default(name)
            out.append({
                "name": name, "kind": self.store.kind(name), "versions": sorted(versions), "newest": max(versions),
                "default": default.version if default else max(versions),
                "vehicle": self.vehicle_of(name).as_dict(), **self.interface(name),
            })  # fmt: skip
        return out

    def interface(self, name: str, version: int | None = None) -> dict[str, Any]:
        """A version's ``query_fields``, ``ocp_variant`` and ``outputs`` (default: the version an unpinned request
        gets): the loaded version's own, else its registry manifest's."""
        try:
            loaded = self.store.get(name, version, kind=None)
            fields, variant, outputs = loaded.fields, loaded.variant, loaded.outputs
        except VersionNotLoadedError:  # published, not loaded now
            assert version is not None
            manifest = self.store.manifest(name, version)
            fields = manifest_fields(manifest)
            variant, outputs = manifest_variant(manifest, fields), manifest_outputs(manifest)
        return {"query_fields": list(fields), "ocp_variant": variant, "outputs": list(outputs)}

    def query_fields(self, name: str | None, version: int | None = None) -> tuple[str, ...]:
        """The query fields of the version a request for ``name`` (None: the default model) and ``version`` gets."""
        return tuple(self.interface(name or self.settings.default_model, version)["query_fields"])

    def vehicle_of(self, name: str, version: int | None = None) -> VehicleProfile:
        """The vehicle profile of a model's version (default: the version an unpinned request gets): the loaded
        version's own, else its registry manifest's."""
        try:
            return self.store.get(name, version, kind=None).vehicle
        except VersionNotLoadedError:  # published, not loaded now
            assert version is not None
            return of_manifest(self.store.manifest(name, version))

    def manifest(self, name: str, version: int | None = None) -> dict[str, Any]:
        try:
            return self.store.get(name, version, kind=None).manifest
        except VersionNotLoadedError:  # published, not loaded now: read from the registry
            assert version is not None
            return self.store.manifest(name, version)

    def resolve(self, name: str, version: int | None = None) -> tuple[str, int]:
        """(name, version) that a request for ``name`` (and ``version``, or the default) is served by.

        Raises ModelNotFoundError / ModelNotReadyError: transports check readiness and names with this.
        """
        try:
            loaded = self.store.get(name, version)
        except VersionNotLoadedError:  # served: a request pinning it loads it
            assert version is not None
            return name, version
        return loaded.name, loaded.version

    def versions(self, name: str) -> list[int]:
        """The served versions of ``name`` (loaded now or when pinned), ascending ([] for an unknown model)."""
        return self.store.available(name) if name in self.store.snapshot else []

    def describe_model(self, name: str) -> dict[str, Any]:
        """A model's versions, its default (the version an unpinned request gets, and why: ``promoted`` or
        ``newest``), that version's manifest and, for trajectory models, the classifier serving p_feasible."""
        loaded = self.store.get(name, kind=None)
        default = self.store.default(name)
        versions = self.versions(name)
        out: dict[str, Any] = {
            "name": name, "kind": loaded.kind, "versions": versions, "newest": max(versions),
            "default": default.as_dict() if default else {"version": loaded.version, "why": "newest"},
            "vehicle": loaded.vehicle.as_dict(),
            "query_fields": list(loaded.fields), "ocp_variant": loaded.variant, "outputs": list(loaded.outputs),
            "manifest": loaded.manifest,
        }  # fmt: skip
        if loaded.kind != FEASIBILITY:
            classifier = self.classifier_for(loaded)
            out["feasibility"] = None if classifier is None else {
                "model": classifier.name, "version": classifier.version, "threshold": classifier.threshold,
                "metrics": classifier.manifest.get("metrics", {}), "kinematic_tolerance": KINEMATIC_TOLERANCE,
            }  # fmt: skip
        return out

    @staticmethod
    def contract() -> dict[str, Any]:
        return {"time": list(_TIME_S), "states": list(STATE_ORDER), "query_fields": list(QUERY_FIELDS)}


def _pinned_classifier(loaded: LoadedModel) -> tuple[str, int] | None:
    """The (model, version) of the feasibility classifier a trajectory version's manifest pins, if it pins one."""
    pin = loaded.manifest.get("feasibility")
    if isinstance(pin, dict) and isinstance(pin.get("model"), str) and isinstance(pin.get("version"), int):
        return pin["model"], pin["version"]
    return None


def check_output(loaded: LoadedModel, accelerations: bool) -> None:
    """OutputNotAvailableError when ``accelerations`` are asked of a model without them, naming the ones it has."""
    if accelerations and not loaded.has_accelerations:
        raise OutputNotAvailableError(
            f"model {loaded.name} version {loaded.version} has no {ACCELERATIONS_NAME} output; its outputs are "
            f"{', '.join(loaded.outputs)} (models published with the accelerations output have them)"
        )


def check_grid_start(loaded: LoadedModel, spec: GridSpec) -> None:
    """A grid's start state has the model's fields: a0 for (and only for) an a0-variant model."""
    if "a0" in loaded.fields and spec.a0 is None:
        raise InvalidQueryError(
            f"model {loaded.name} takes {len(loaded.fields)} fields ({', '.join(loaded.fields)}): a grid request to it "
            "needs a0, the initial acceleration [m/s^2] (there is no default: send the vehicle's own)"
        )
    if "a0" not in loaded.fields and spec.a0 is not None:
        raise InvalidQueryError(
            f"model {loaded.name} takes {len(loaded.fields)} fields ({', '.join(loaded.fields)}), no a0: leave a0 out "
            "of the grid request, or ask a model of the a0 variant (e.g. mp-rbfn-a0)"
        )


def check_width(queries: Any, model: str, fields: tuple[str, ...]) -> None:
    """QueryWidthError naming the model's fields when ``queries`` (an array [N, W], one flat query [W], or rows)
    hold queries of another width W (a row of another width: that row named)."""
    width = len(fields)
    if isinstance(queries, np.ndarray) and queries.dtype != object:
        got = queries.shape[-1] if queries.ndim in (1, 2) and queries.size else width
        if got != width:
            raise QueryWidthError(model, fields, got)
        return
    if not isinstance(queries, list | tuple) or not queries:
        return  # validate_queries names what is wrong
    if all(isinstance(row, list | tuple | np.ndarray) for row in queries):
        widths = {len(values) for values in queries}
        if len(widths) == 1 and width not in widths:  # the whole batch of another width: said once
            raise QueryWidthError(model, fields, widths.pop())
        for row, values in enumerate(queries):
            if len(values) != width:
                raise QueryWidthError(model, fields, len(values), row)
    elif not any(isinstance(row, list | tuple | np.ndarray) for row in queries) and len(queries) != width:
        raise QueryWidthError(model, fields, len(queries))


def _as_rows_array(queries: Any) -> Any:
    """A JSON body's rows (lists of numbers) as one float64 array [N, W] when they make one, else as they came:
    ``check_width`` then reads W off the array instead of looking at every row (~1 us a row), and
    ``validate_queries`` converts nothing again. Ragged or empty rows stay lists (``check_width`` names the row)."""
    if not (isinstance(queries, list) and queries and isinstance(queries[0], list)):
        return queries
    try:
        rows = np.asarray(queries, dtype=np.float64)  # the conversion validate_queries would make
    except (TypeError, ValueError):
        return queries
    return rows if rows.ndim == 2 and rows.size else queries


def _columns(queries: np.ndarray, fields: tuple[str, ...], wanted: tuple[str, ...]) -> np.ndarray:
    """The ``wanted`` columns of queries [N, len(fields)] (the queries themselves when they are all)."""
    if wanted == fields:
        return queries
    return np.ascontiguousarray(queries[:, [fields.index(f) for f in wanted]])


def _classify(classifier: LoadedModel, batch: np.ndarray, fields: tuple[str, ...]) -> np.ndarray:
    """The classifier's p_feasible of queries of ``fields``, on the fields it takes (a paper-variant classifier
    answers an a0 model's queries without a0: the probability that the OCP with a(0) free is solvable, which the
    a0 variant needs; ``trusted_p_feasible`` then sets 0 where a0 breaks the g-g ellipse at t = 0)."""
    return classifier.run(_columns(batch, fields, classifier.fields))


def trusted_p_feasible(
    p_feasible: np.ndarray,
    queries: np.ndarray,
    in_domain: np.ndarray,
    classifier: LoadedModel,
    fields: tuple[str, ...] = QUERY_FIELDS,
) -> np.ndarray:
    """The classifier's p_feasible [N] as served: a probability the data can back (SPEC "Answers a planner can trust").

    - 0 where the query provably has no solution: its start breaks the g-g ellipse at t = 0 (exact: v0 and delta0
      are fixed, and in the a0 variant a0 too) or its end lies beyond r_max(v0), the farthest the vehicle can drive
      in 3 s; and where the classifier's answer is not a number (its float32 arithmetic overflows far away,
      xf = 1e20: NaN, once served as null);
    - at most the largest float32 below the threshold (so it never counts as feasible) where ``in_domain`` is
      false, unless the query lies inside the classifier's own recorded data support (its manifest's
      ``input_domain`` with a ``steering_support``): outside the trajectory model's training data and the
      classifier's, nothing showed the OCP solvable there (issue 26: (8, -0.2, 20, -6, -0.8) got 1.000, infeasible).

    ``fields``: the queries' fields (the trajectory model's).
    """
    finite = np.isfinite(p_feasible)
    if in_domain.all() and finite.all():  # the common case: nothing to change, no copy
        return p_feasible
    p = np.where(finite, p_feasible, np.float32(0.0)).astype(np.float32, copy=False)
    outside = np.nonzero(~in_domain)[0]
    q = queries[outside].astype(np.float64)
    col = {name: q[:, i] for i, name in enumerate(fields)}
    vehicle = classifier.vehicle  # the trajectory model's too (classifier_for)
    start = initial_state_admissible(col["v0"], col["delta0"], vehicle)
    if "a0" in col:
        start &= initial_gg_use(col["v0"], np.clip(col["delta0"], -1.5, 1.5), col["a0"], vehicle) <= 1 + 1e-9
    reachable = start & (np.hypot(col["xf"], col["yf"]) <= r_max(col["v0"], vehicle) * (1 + 1e-6) + 1e-6)
    cap = np.nextafter(np.float32(classifier.threshold or 0.0), np.float32(0.0))
    capped = np.where(reachable, np.minimum(p[outside], cap), np.float32(0.0))
    if classifier.manifest.get("input_domain", {}).get("steering_support") is not None:
        own = _columns(queries[outside], fields, classifier.fields)
        seen = classifier.domain.contains(own) & reachable  # the classifier's data covers these
        capped = np.where(seen, p[outside], capped)
    p[outside] = capped
    return p


def _outside_reason(spec: GridSpec, domain: InputDomain) -> str:
    """Why no point of a grid lies in the model's domain (``GridSpec.queries`` with ``in_domain_only``)."""
    start = f"the start state v0 = {spec.v0:g} m/s, delta0 = {spec.delta0:g} rad"
    vehicle = domain.vehicle
    lateral = float(lateral_acceleration(spec.v0, min(abs(spec.delta0), 1.5), vehicle))
    if lateral > domain.a_max_lat_m_s2 * (1 + 1e-6):
        return (
            f"no grid point lies in the model's domain: {start} breaks the lateral-acceleration limit at t = 0 "
            f"(v0^2 tan|delta0| / wheelbase = {lateral:.3g} m/s^2 > {domain.a_max_lat_m_s2:g} m/s^2; at this speed "
            f"|delta0| <= {float(initial_steering_limit(spec.v0, vehicle)):.4f} rad), so no trajectory starts there"
        )
    if spec.a0 is not None and float(initial_gg_use(spec.v0, min(abs(spec.delta0), 1.5), spec.a0, vehicle)) > 1 + 1e-6:
        lo_a, hi_a = (float(x) for x in initial_acceleration_range(spec.v0, spec.delta0, vehicle))
        room = f"at this v0 and delta0, {lo_a:.3g} <= a0 <= {hi_a:.3g} m/s^2" if lo_a == lo_a else "no a0 at all"
        return (
            f"no grid point lies in the model's domain: {start}, a0 = {spec.a0:g} m/s^2 breaks the g-g ellipse at "
            f"t = 0 ({room}), so no trajectory starts there"
        )
    lo, hi = domain.v0_m_s
    if not lo <= spec.v0 <= hi:
        return f"no grid point lies in the model's domain: {start} is outside its speed range {lo:g} .. {hi:g} m/s"
    return (
        f"no grid point lies in the model's domain: for {start} the end poses must lie between r_min = "
        f"{float(r_min(spec.v0, vehicle)):.3g} m and r_max = {float(r_max(spec.v0, vehicle)):.3g} m from the start, "
        "with final heading "
        f"{domain.thetaf_rad[0]:g} .. {domain.thetaf_rad[1]:g} rad; the grid's ranges hold none"
    )


def _dropped_reason(result: Prediction) -> str:
    """Why ``feasible_only`` left no point of a grid (``Prediction.dropped``)."""
    infeasible, violating = result.dropped.get("p_feasible", 0), result.dropped.get("kinematic_violation", 0)
    threshold = f" {result.feasibility.threshold:.4g}" if result.feasibility else ""
    return (
        f"feasible_only dropped every one of the grid's {infeasible + violating} points: {infeasible} with p_feasible "
        f"below the threshold{threshold}, {violating} whose trajectory breaks the constraints by more than "
        f"{KINEMATIC_TOLERANCE} (kinematic_violation)"
    )


def _rows(queries: Any) -> int:
    """The number of queries of a batch before it is validated (0 when that is not cheap to tell)."""
    return len(queries) if isinstance(queries, np.ndarray | list | tuple) else 0


_VIOLATION_ROWS = 2048


def _checked_violation(batch: np.ndarray, trajectories: np.ndarray, chunk: int, vehicle: VehicleProfile) -> np.ndarray:
    """kinematic_violation in chunks of at most ``chunk`` trajectories (its float32 temporaries are ~10x the input:
    ~1 GB for 100 000 at once), then the finiteness check. Chunks of ``_VIOLATION_ROWS`` keep the temporaries in
    the cache: 13 000 trajectories in slabs of 2 048 took ~0.55x the time of one pass."""
    violation = np.empty(len(trajectories), dtype=np.float32)
    chunk = min(chunk, _VIOLATION_ROWS)
    for start in range(0, len(trajectories), chunk):
        violation[start : start + chunk] = kinematic_violation(trajectories[start : start + chunk], vehicle)
    _check_finite(batch, trajectories, violation)
    return violation


# Up to this many values (~400 trajectories) _check_finite tests each value: cheaper than np.errstate (~10 us a
# request) around the sum that checks large batches in one pass without a boolean temporary of their size.
_FINITE_BY_VALUE = 65_536


def _check_finite(batch: np.ndarray, trajectories: np.ndarray, violation: np.ndarray) -> None:
    """An answer is finite or not given: a query far outside the domain (xf = 1e30) can overflow the network's
    float32 arithmetic, and NaN would go out as JSON null."""
    if trajectories.size <= _FINITE_BY_VALUE:  # small: look at every value (no overflow to silence)
        finite = bool(np.isfinite(trajectories).all())
    else:
        with np.errstate(over="ignore", invalid="ignore"):  # a sum that overflows: look at each value below
            finite = bool(np.isfinite(trajectories.sum()))  # one pass: a finite sum has only finite terms
    if finite and np.isfinite(violation).all():
        return
    bad = ~(np.isfinite(trajectories).all(axis=(1, 2)) & np.isfinite(violation))
    if bad.any():
        row = int(np.argmax(bad))
        raise InvalidQueryError(
            f"query {row} = {batch[row].tolist()}: the model's answer overflows (the query lies far outside the "
            "model's domain); the batch is refused"
        )


def _check_finite_accelerations(batch: np.ndarray, accelerations: np.ndarray) -> None:
    """As ``_check_finite``, for the accelerations asked for."""
    if np.isfinite(accelerations).all():
        return
    row = int(np.argmax(~np.isfinite(accelerations).all(axis=1)))
    raise InvalidQueryError(
        f"query {row} = {batch[row].tolist()}: the model's accelerations overflow (the query lies far outside the "
        "model's domain); the batch is refused"
    )


class _RequestScope:
    """Counts a request in flight, times it, and counts its failure by error type."""

    def __init__(self, core: InferenceCore, transport: str) -> None:
        self.core, self.transport = core, transport

    def __enter__(self) -> _RequestScope:
        self.core.in_flight += 1
        self.start = time.perf_counter()
        self.rows = 0
        return self

    def answered(self, result: Prediction) -> Prediction:
        self.rows = len(result.queries)
        labels = (result.model, str(result.version), self.transport)
        metrics = self.core.metrics
        metrics.child(metrics.requests, *labels).inc()
        metrics.child(metrics.latency, *labels).observe(time.perf_counter() - self.start)
        return result

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None, tb: object) -> None:
        self.core.in_flight -= 1
        if self.rows >= self.core.settings.chunk_queries:
            self.core.large_request_done()
        metrics = self.core.metrics
        if exc is None:
            return
        if isinstance(exc, asyncio.CancelledError):  # the client went away (deadline, cancel): not a bug
            metrics.failures.labels(self.transport, "cancelled").inc()
            return
        name = type(exc).__name__ if isinstance(exc, MpRbfnError) else "internal"
        metrics.failures.labels(self.transport, name).inc()
        if not isinstance(exc, MpRbfnError):
            log.exception("internal error in a %s request", self.transport, exc_info=exc)
