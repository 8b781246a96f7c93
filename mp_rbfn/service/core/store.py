"""The loaded models: every version in the registry, reloaded in the background as versions appear.

The served set is an immutable snapshot ``{name: {version: LoadedModel}}`` replaced in one assignment,
so a request that picked a version keeps it to the end (its ``LoadedModel`` stays alive) while new
requests see the new snapshot. A version that fails to load is logged, counted in the metrics and
skipped until its files change; whatever was serving keeps serving.

The unpinned default of each model follows the registry's version policy (``Registry.default``: the
promoted version, else the newest), re-read on every refresh, so ``mp-rbfn promote`` takes effect within
one poll interval without a restart; the switch is logged.

Loaded are, per model, its default and at most ``max_loaded`` other versions, the most recently used (Triton's
version policy): a request pinning another published version loads it (``load_pinned``, off the event loop)
and evicts the least recently used; with ``max_loaded`` 0 such a request is refused. A 100 000-query request
grows a session by ~200 MB while it runs, and pinning 1, 2, 3, 4, 1, 2 once kept six sessions (6.2 GB).
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.errors import CorruptModelError, ModelNotFoundError, ModelNotReadyError
from mp_rbfn.service.core.metrics import Metrics
from mp_rbfn.service.core.sessions import (
    DEFAULT_CHUNK_QUERIES,
    FEASIBILITY,
    TRAJECTORIES,
    DynamicBatcher,
    LoadedModel,
)
from mp_rbfn.service.registry import MANIFEST_FILE, MODEL_FILE, DefaultVersion, Registry, read_manifest

log = logging.getLogger(__name__)

Snapshot = dict[str, dict[int, LoadedModel]]
BatcherFactory = Callable[[LoadedModel], DynamicBatcher | None]


class VersionNotLoadedError(ModelNotReadyError):
    """A published version that is not loaded now: ``ModelStore.load_pinned`` loads it."""


class ModelStore:
    def __init__(
        self,
        models_dir: Path,
        threads: int,
        metrics: Metrics,
        chunk_queries: int = DEFAULT_CHUNK_QUERIES,
        max_loaded: int = 2,
    ) -> None:
        self.registry = Registry(models_dir)
        self.threads = threads  # a batch's workers (LoadedModel.workers)
        self.chunk_queries = chunk_queries
        self.max_loaded = max_loaded  # loaded versions per model besides its default
        self._available: dict[str, list[int]] = {}  # published versions that load (or were not tried), ascending
        self._used: dict[tuple[str, int], float] = {}  # -> monotonic time of the last request that got it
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
            available = self._available.get(name, sorted(versions))
            if version in available:
                raise VersionNotLoadedError(f"model {name!r} version {version} is not loaded")
            raise ModelNotFoundError(f"model {name!r} has no version {version} (versions: {available})")
        self._used[(name, version)] = time.monotonic()
        return versions[version]

    def available(self, name: str) -> list[int]:
        """The published versions of ``name`` that are served (loaded now or on demand), ascending."""
        return list(self._available.get(name, sorted(self._snapshot.get(name, {}))))

    def manifest(self, name: str, version: int) -> dict[str, Any]:
        """A served version's manifest, without loading it."""
        loaded = self._snapshot.get(name, {}).get(version)
        if loaded is not None:
            return loaded.manifest
        if version not in self._available.get(name, []):
            raise ModelNotFoundError(f"model {name!r} has no version {version} (versions: {self.available(name)})")
        return read_manifest(self.registry.root / name / str(version))

    def load_pinned(self, name: str, version: int, kind: str | None = TRAJECTORIES) -> LoadedModel:
        """Load a published version a request pinned, evicting the least recently used beyond ``max_loaded``.
        Blocking (run it off the event loop)."""
        if self.max_loaded == 0:
            default = self._defaults.get(name)
            raise ModelNotFoundError(
                f"model {name!r} version {version} is published but not served: this server keeps only each model's "
                f"default loaded (--max-loaded-versions 0); leave the version out or pin the default "
                f"({default.version if default else 'none'})"
            )
        with self._lock:
            try:
                return self.get(name, version, kind)  # loaded meanwhile by another request
            except VersionNotLoadedError:
                pass
            loaded = dict(self._snapshot.get(name, {}))
            if not self._try_load(name, version, loaded):
                raise ModelNotReadyError(f"model {name!r} version {version} failed to load (see the server log)")
            self._used[(name, version)] = time.monotonic()
            self._evict(name, loaded, self._defaults.get(name))
            self._snapshot = {**self._snapshot, name: loaded}
            self.metrics.loaded_versions.labels(name).set(len(loaded))
            return self.get(name, version, kind)

    def _evict(self, name: str, loaded: dict[int, LoadedModel], default: DefaultVersion | None) -> None:
        """Drop the least recently used versions beyond the default and ``max_loaded`` others (in place)."""
        others = [v for v in loaded if default is None or v != default.version]
        others.sort(key=lambda v: self._used.get((name, v), 0.0), reverse=True)
        for version in others[self.max_loaded :]:
            del loaded[version]
            log.info("model %s version %d unloaded (not used recently; loads again when pinned)", name, version)

    # -- loading ----------------------------------------------------------------------------------
    def refresh(self) -> bool:
        """Load new versions and drop vanished ones; True when the served set changed. Blocking."""
        with self._lock:
            current = self._snapshot
            changed = False
            new: Snapshot = {}
            available: dict[str, list[int]] = {}
            for name in self.registry.model_names():
                on_disk = self.registry.versions(name)
                loaded = dict(current.get(name, {}))
                for version in list(loaded):
                    if version not in on_disk:
                        log.info("model %s version %d removed from the registry; unloaded", name, version)
                        del loaded[version]
                        changed = True
                changed |= self._load_default(name, on_disk, loaded)
                available[name] = [v for v in on_disk if v in loaded or not self._failed_before(name, v)]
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
            for name, loaded in new.items():  # the default is known now: the others beyond max_loaded go
                kept = set(loaded)
                self._evict(name, loaded, defaults.get(name))
                changed |= set(loaded) != kept
            self._available = available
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
                    self.metrics.newest_version.labels(name).set(max(available[name] or versions))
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

    def _load_default(self, name: str, on_disk: list[int], loaded: dict[int, LoadedModel]) -> bool:
        """Load the version unpinned requests will get (in place); True when one was loaded. Promoted: that
        version; else the newest that loads (a newer one that fails does not take over)."""
        try:
            default = self.registry.default(name)
            promoted = default.version if default.why == "promoted" else None
        except CorruptModelError:  # an unreadable default.json: keep the last one we had (logged by refresh)
            previous = self._defaults.get(name)
            promoted = previous.version if previous is not None and previous.why == "promoted" else None
        except ModelNotFoundError:
            promoted = None
        if promoted is not None:
            return promoted in on_disk and promoted not in loaded and self._try_load(name, promoted, loaded)
        for version in sorted(on_disk, reverse=True):
            if version in loaded:
                return False
            if self._try_load(name, version, loaded):
                return True
        return False

    def _failed_before(self, name: str, version: int) -> bool:
        return self._failed.get((name, version)) == self._stamps(name, version)

    def _try_load(self, name: str, version: int, into: dict[int, LoadedModel]) -> bool:
        stamps = self._stamps(name, version)
        if self._failed.get((name, version)) == stamps:
            return False  # failed before and unchanged since: don't retry every poll
        try:
            published = self.registry.load(name, version)
            model = LoadedModel.load(published, self.threads, self.chunk_queries)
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
