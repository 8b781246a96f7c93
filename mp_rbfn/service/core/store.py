"""The loaded models: every version in the registry, reloaded in the background as versions appear.

The served set is an immutable snapshot ``{name: {version: LoadedModel}}`` replaced in one assignment,
so a request that picked a version keeps it to the end (its ``LoadedModel`` stays alive) while new
requests see the new snapshot. A version that fails to load is logged, counted in the metrics and
skipped until its files change; whatever was serving keeps serving.

The unpinned default of each model follows the registry's version policy (``Registry.default``: the
promoted version, else the newest), re-read on every refresh, so ``mp-rbfn promote`` takes effect within
one poll interval without a restart; the switch is logged.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import logging
import threading
from collections.abc import Callable
from pathlib import Path

from mp_rbfn.kernel.errors import CorruptModelError, ModelNotFoundError, ModelNotReadyError
from mp_rbfn.service.core.metrics import Metrics
from mp_rbfn.service.core.sessions import (
    DEFAULT_CHUNK_QUERIES,
    FEASIBILITY,
    TRAJECTORIES,
    DynamicBatcher,
    LoadedModel,
)
from mp_rbfn.service.registry import MANIFEST_FILE, MODEL_FILE, DefaultVersion, Registry

log = logging.getLogger(__name__)

Snapshot = dict[str, dict[int, LoadedModel]]
BatcherFactory = Callable[[LoadedModel], DynamicBatcher | None]


class ModelStore:
    def __init__(
        self, models_dir: Path, intra_op_threads: int, metrics: Metrics, chunk_queries: int = DEFAULT_CHUNK_QUERIES
    ) -> None:
        self.registry = Registry(models_dir)
        self.intra_op_threads = intra_op_threads
        self.chunk_queries = chunk_queries
        self.metrics = metrics
        self._snapshot: Snapshot = {}
        self._defaults: dict[str, DefaultVersion] = {}  # replaced in one assignment with the snapshot
        self._failed: dict[tuple[str, int], tuple[float, ...]] = {}  # -> file stamps at the failed attempt
        self._lock = threading.Lock()  # one refresh at a time
        self.batcher_factory: BatcherFactory = lambda model: None

    # -- reading ----------------------------------------------------------------------------------
    @property
    def snapshot(self) -> Snapshot:
        return self._snapshot

    def default(self, name: str) -> DefaultVersion | None:
        """Which version unpinned requests for ``name`` get, and why (None: no loaded version)."""
        return self._defaults.get(name)

    def kind(self, name: str) -> str | None:
        versions = self._snapshot.get(name)
        return next(iter(versions.values())).kind if versions else None

    def get(self, name: str, version: int | None = None, kind: str | None = TRAJECTORIES) -> LoadedModel:
        """The version to serve: ``version`` if given, else the model's default (promoted, else newest).

        ``kind``: the kind of model the caller needs (None: any); another kind is NOT_FOUND.
        """
        snapshot = self._snapshot
        versions = snapshot.get(name)
        if not versions:
            if name in self.registry.model_names() and self.registry.versions(name):
                raise ModelNotReadyError(f"model {name!r} has no loaded version (see the server log)")
            known = ", ".join(sorted(snapshot)) or "none"
            raise ModelNotFoundError(f"unknown model {name!r} (models: {known})")
        if kind is not None and (actual := next(iter(versions.values())).kind) != kind:
            raise ModelNotFoundError(f"model {name!r} is a {actual} model, not a {kind} model")
        if version is None:
            default = self._defaults.get(name)
            chosen = default.version if default is not None else max(versions)
            if chosen not in versions:
                raise ModelNotReadyError(
                    f"the default of {name!r}, version {chosen} ({default.why if default else 'newest'}), is not "
                    f"loaded (see the server log); pin one of versions {sorted(versions)} or promote another"
                )
            return versions[chosen]
        if version not in versions:
            raise ModelNotFoundError(f"model {name!r} has no version {version} (versions: {sorted(versions)})")
        return versions[version]

    # -- loading ----------------------------------------------------------------------------------
    def refresh(self) -> bool:
        """Load new versions and drop vanished ones; True when the served set changed. Blocking."""
        with self._lock:
            current = self._snapshot
            changed = False
            new: Snapshot = {}
            for name in self.registry.model_names():
                on_disk = self.registry.versions(name)
                loaded = dict(current.get(name, {}))
                for version in list(loaded):
                    if version not in on_disk:
                        log.info("model %s version %d removed from the registry; unloaded", name, version)
                        del loaded[version]
                        changed = True
                for version in on_disk:
                    if version not in loaded and self._try_load(name, version, loaded):
                        changed = True
                if loaded:
                    new[name] = loaded
            gone = sorted(set(current) - set(new))
            for name in gone:
                log.warning(
                    "model %s is gone from the registry: versions %s unloaded; requests for it now get 404",
                    name, sorted(current[name]),
                )  # fmt: skip
            changed |= set(new) != set(current)
            defaults = self._read_defaults(new)
            if changed or defaults != self._defaults:
                for name, default in defaults.items():
                    before = self._defaults.get(name)
                    if before is None or (before.version, before.why) != (default.version, default.why):
                        log.info("default of %s: version %d (%s)", name, default.version, default.why)
                self._snapshot, self._defaults = new, defaults  # the atomic switch (one bytecode each)
                for name in gone:  # no stale gauges: nothing loaded, no newest or default version
                    self.metrics.loaded_versions.labels(name).set(0)
                    self.metrics.forget(name)
                for name, versions in new.items():
                    self.metrics.loaded_versions.labels(name).set(len(versions))
                    self.metrics.newest_version.labels(name).set(max(versions))
                    self.metrics.default_version.labels(name).set(defaults[name].version)
                    if changed:
                        log.info("serving %s versions %s (newest %d)", name, sorted(versions), max(versions))
            return changed

    def _read_defaults(self, snapshot: Snapshot) -> dict[str, DefaultVersion]:
        out: dict[str, DefaultVersion] = {}
        for name, versions in snapshot.items():
            try:
                default = self.registry.default(name)
                # Never promoted: the newest version that loaded (a newer one that failed does not take over).
                out[name] = default if default.why == "promoted" else DefaultVersion(max(versions), "newest")
            except CorruptModelError as exc:  # an unreadable default.json: keep the last one we had
                log.error("model %s: %s", name, exc)
                previous = self._defaults.get(name)
                out[name] = previous or DefaultVersion(max(versions), "newest")
            except ModelNotFoundError:
                out[name] = DefaultVersion(max(versions), "newest")
        return out

    def _try_load(self, name: str, version: int, into: dict[int, LoadedModel]) -> bool:
        stamps = self._stamps(name, version)
        if self._failed.get((name, version)) == stamps:
            return False  # failed before and unchanged since: don't retry every poll
        try:
            published = self.registry.load(name, version)
            model = LoadedModel.load(published, self.intra_op_threads, self.chunk_queries)
        except CorruptModelError as exc:
            return self._load_failed(name, version, stamps, str(exc))
        except Exception as exc:  # onnxruntime rejects the graph, warm-up fails, ...: never take the server down
            return self._load_failed(name, version, stamps, f"{type(exc).__name__}: {exc}")
        if model.kind != FEASIBILITY:  # classifiers run beside a trajectory model, inside its request
            model.batcher = self.batcher_factory(model)
        into[version] = model
        self._failed.pop((name, version), None)
        self.metrics.model_loads.labels(name, str(version), "loaded").inc()
        log.info("loaded model %s version %d (%s)", name, version, model.kind)
        return True

    def _load_failed(self, name: str, version: int, stamps: tuple[float, ...], reason: str) -> bool:
        self._failed[(name, version)] = stamps
        self.metrics.model_loads.labels(name, str(version), "failed").inc()
        log.error("model %s version %d failed to load, not served: %s", name, version, reason)
        return False

    def _stamps(self, name: str, version: int) -> tuple[float, ...]:
        path = self.registry.root / name / str(version)
        out = []
        for file in (MODEL_FILE, MANIFEST_FILE):
            try:
                st = (path / file).stat()
                out += [st.st_mtime_ns, st.st_size]
            except OSError:
                out += [-1, -1]
        return tuple(out)

    async def watch(self, interval_s: float, executor: cf.Executor) -> None:
        """Poll the registry every ``interval_s`` until cancelled; loads run off the event loop."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(interval_s)
            try:
                await loop.run_in_executor(executor, self.refresh)
            except Exception:  # a transient filesystem error must not end the watcher
                log.exception("registry refresh failed; retrying in %.1f s", interval_s)
