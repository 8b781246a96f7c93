"""The dataset format: one owner for the names, the shard files, the counts, the manifest and loading.

A dataset directory (``mp-rbfn generate --out DIR``)::

    DIR/settings.json          what produced it (settings, format version, solver build): a resume must match
    DIR/manifest.json          counts, completeness, content hash, library versions (rewritten after each run)
    DIR/shards/<task>.json     one task's counts (written first)
    DIR/shards/<task>.npz      one task's arrays (written second, atomically): queries [F, 5] float32,
                               trajectories [F, 31, 5] float32 (SPEC order [x, y, v, delta, theta]),
                               accelerations [F, 31] float32 (a(t) [m/s^2]), costs [F] float64,
                               infeasible_queries [I, 5] float32

A shard is listed only when both files exist and its archive opens: a truncated ``.npz`` (a full disk, a
copy cut short) is detected, reported and removed, and its task runs again.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import platform
import time
import zipfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.atomic import atomic_write_bytes, atomic_write_json
from mp_rbfn.kernel.contract import STATE_ORDER
from mp_rbfn.kernel.errors import MpRbfnError
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile, from_dict

log = logging.getLogger(__name__)

SHARD_DIR = "shards"
SETTINGS_FILE = "settings.json"
MANIFEST_FILE = "manifest.json"
FORMAT_VERSION = 1
SHARD_ARRAYS = ("queries", "trajectories", "accelerations", "costs", "infeasible_queries")


class GenerationError(MpRbfnError, ValueError):
    """Bad generator settings, an output directory that belongs to another run, or an unreadable dataset."""


@dataclass
class TaskCounts:
    candidates: int = 0  # grid points of the task inside the annulus (restricted to thetaf_range)
    skipped: int = 0  # rejected by a necessary condition or never reached by the flood
    attempted: int = 0
    infeasible: int = 0
    feasible: int = 0
    solve_time_s: float = 0.0
    wall_time_s: float = 0.0

    def add(self, other: TaskCounts) -> None:
        for key, value in asdict(other).items():
            setattr(self, key, getattr(self, key) + value)


def shard_paths(out_dir: Path) -> list[Path]:
    """The shard archives of a dataset, in name order."""
    return sorted((Path(out_dir) / SHARD_DIR).glob("shard-*.npz"))


def write_shard(out_dir: Path, name: str, payload: bytes, counts: TaskCounts) -> None:
    # Counts go first: a shard without its counts file is never listed, so the two can't disagree.
    atomic_write_json(out_dir / SHARD_DIR / f"{name}.json", asdict(counts))
    atomic_write_bytes(out_dir / SHARD_DIR / f"{name}.npz", payload)


def read_counts(out_dir: Path, name: str) -> TaskCounts:
    return TaskCounts(**json.loads((out_dir / SHARD_DIR / f"{name}.json").read_text()))


def finished_shards(out_dir: Path) -> set[str]:
    """Names of the complete shards; incomplete ones (truncated archive, missing counts) are removed."""
    done: set[str] = set()
    for path in shard_paths(out_dir):
        counts = path.with_suffix(".json")
        try:
            with zipfile.ZipFile(path) as archive:  # reads the central directory at the end: fails if cut short
                names = {n.removesuffix(".npy") for n in archive.namelist()}
            ok = counts.is_file() and set(SHARD_ARRAYS) <= names
        except (zipfile.BadZipFile, OSError):
            ok = False
        if ok:
            done.add(path.stem)
            continue
        log.warning("shard %s is incomplete (truncated or without counts): removed, its task runs again", path)
        path.unlink(missing_ok=True)
        counts.unlink(missing_ok=True)
    return done


def dataset_hash(out_dir: Path) -> str:
    """sha256 over every shard's arrays in name order: equal for equal content, whatever the run."""
    digest = hashlib.sha256()
    for path in shard_paths(out_dir):
        digest.update(path.stem.encode())
        with np.load(path) as data:
            for key in sorted(data.files):
                digest.update(key.encode())
                digest.update(np.ascontiguousarray(data[key]).tobytes())
    return digest.hexdigest()


def write_manifest(
    out_dir: Path,
    settings: dict[str, Any],
    counts: TaskCounts,
    vehicle: VehicleProfile,
    run_wall_s: float,
    complete: bool = True,
    max_count: int | None = None,
) -> str:
    """Write ``manifest.json`` for the shards on disk; returns the content hash."""
    import casadi

    content_hash = dataset_hash(out_dir)
    manifest = {
        "format_version": FORMAT_VERSION,
        "created_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "settings": settings,
        "vehicle": vehicle.as_dict(),
        "state_order": list(STATE_ORDER),
        "counts": asdict(counts),
        # False while tasks are missing (interrupted, or stopped by --max-count): resume to complete.
        "complete": complete,
        "max_count": max_count,
        "last_run_wall_time_s": run_wall_s,
        "shards": [p.stem for p in shard_paths(out_dir)],
        "content_hash": content_hash,
        "versions": {
            "casadi": getattr(casadi, "__version__", "?"),
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "host": {"cpus": os.cpu_count(), "machine": platform.machine()},
    }
    atomic_write_json(out_dir / MANIFEST_FILE, manifest)
    return content_hash


def dataset_vehicle(out_dir: Path) -> VehicleProfile:
    """The vehicle profile a dataset was generated for (its settings file; datasets from before profiles, and
    directories without one, are ``paper``)."""
    try:
        settings = json.loads((Path(out_dir) / SETTINGS_FILE).read_text()).get("settings", {})
    except (OSError, json.JSONDecodeError):
        return PAPER
    vehicle = settings.get("vehicle")
    return PAPER if vehicle is None else from_dict(vehicle, f"{out_dir}/{SETTINGS_FILE}")


def read_manifest(out_dir: Path) -> dict[str, Any] | None:
    """The dataset's manifest, or None when the directory has none yet (a run still going)."""
    path = Path(out_dir) / MANIFEST_FILE
    return json.loads(path.read_text()) if path.is_file() else None


def load_dataset(out_dir: Path) -> dict[str, np.ndarray]:
    """Concatenate all shards: queries [N, 5], trajectories [N, 31, 5], accelerations [N, 31], ..."""
    parts: dict[str, list[np.ndarray]] = {}
    for path in shard_paths(out_dir):
        try:
            with np.load(path) as data:
                for key in data.files:
                    parts.setdefault(key, []).append(data[key])
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            raise GenerationError(
                f"{path} is unreadable ({exc}); run mp-rbfn generate on {out_dir} to redo it"
            ) from None
    if not parts:
        raise GenerationError(f"{out_dir} holds no shards")
    return {key: np.concatenate(chunks) for key, chunks in parts.items()}
