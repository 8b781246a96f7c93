"""The model registry (SPEC "Model artifacts", "Version policy"): ``<root>/<name>/<version>/{model.onnx,
manifest.json}`` and ``<root>/<name>/default.json``.

Versions are positive integers, newest = largest (Triton's model-repository convention). Publishing
builds the version in a hidden staging directory beside its final place and renames it in one step, so
a reader sees either no version or a complete one; the checksum in the manifest is verified on every
read. Publishing never changes a model's default: ``promote`` does, by rewriting ``default.json``
atomically (the version, when, whether forced, and the history of earlier promotions). A model with no
``default.json`` (nothing ever promoted) defaults to its newest version. Used by ``mp-rbfn publish`` and
``mp-rbfn promote`` and by the server, so no torch and no casadi here.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.atomic import atomic_write_bytes, atomic_write_json, fsync_dir
from mp_rbfn.kernel.errors import CorruptModelError, ModelNotFoundError, MpRbfnError

MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"
DEFAULT_FILE = "default.json"
# Held-out metrics promote compares (manifest ``metrics.test``): lower is better for trajectory models ...
TRAJECTORY_METRICS = ("position_m", "velocity_m_s", "heading_rad")
# ... and higher is better for feasibility classifiers (kind "feasibility").
FEASIBILITY_METRICS = ("feasible_accepted", "infeasible_rejected")
DEFAULT_MODEL_NAME = "mp-rbfn"
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# Fields every manifest must hold (SPEC); publish refuses a manifest without them.
REQUIRED_MANIFEST_FIELDS: tuple[str, ...] = (
    "name", "version", "created_at", "architecture", "sha256", "time_grid_s", "state_order", "vehicle",
    "ocp_weights", "input_domain", "training_data", "metrics", "training_time_s", "library_versions",
)  # fmt: skip


__all__ = [
    "CorruptModelError", "DefaultVersion", "ModelNotFoundError", "ModelVersion", "PromotionRefused", "Registry",
    "RegistryError", "promote", "publish",
]  # fmt: skip


class RegistryError(MpRbfnError):
    """Publishing failed: bad name, bad manifest, or the version already exists."""


class PromotionRefused(RegistryError):
    """``promote`` would make a version with worse held-out metrics the default (use force)."""


@dataclass(frozen=True)
class DefaultVersion:
    """The version an unpinned request gets, and why: ``promoted`` (default.json) or ``newest`` (never promoted)."""

    version: int
    why: str
    promoted_at: str | None = None
    forced: bool = False
    note: str = ""
    previous: int | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"version": self.version, "why": self.why, "promoted_at": self.promoted_at, "forced": self.forced,
                "note": self.note, "previous": self.previous}  # fmt: skip


@dataclass(frozen=True)
class ModelVersion:
    """One verified version: the ONNX bytes (checksum checked) and its manifest."""

    name: str
    version: int
    path: Path
    manifest: dict[str, Any]
    onnx_bytes: bytes


def sha256_hex(payload: bytes) -> str:
    return hashlib.sha256(payload).hexdigest()


def check_name(name: str) -> str:
    if not _NAME_RE.match(name):
        raise RegistryError(f"model name {name!r}: use letters, digits, '.', '_' or '-' (at most 64, no leading dot)")
    return name


class Registry:
    """Read access to a models directory; cheap to create, holds no state but the root."""

    def __init__(self, root: Path | str) -> None:
        self.root = Path(root)

    def model_names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir() if p.is_dir() and _NAME_RE.match(p.name))

    def versions(self, name: str) -> list[int]:
        """Published versions of ``name``, ascending; hidden staging directories are never listed."""
        model_dir = self.root / name
        if not _NAME_RE.match(name) or not model_dir.is_dir():
            return []
        return sorted(int(p.name) for p in model_dir.iterdir() if p.is_dir() and p.name.isdigit() and int(p.name) > 0)

    def latest_version(self, name: str) -> int:
        versions = self.versions(name)
        if not versions:
            known = ", ".join(self.model_names()) or "none"
            raise ModelNotFoundError(f"model {name!r} has no versions in {self.root} (models there: {known})")
        return versions[-1]

    def promoted(self, name: str) -> dict[str, Any] | None:
        """The content of ``<name>/default.json``, or None when nothing was ever promoted."""
        path = self.root / name / DEFAULT_FILE
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            return None
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise CorruptModelError(f"{path}: unreadable ({exc}); run mp-rbfn promote again") from None
        if not isinstance(data, dict) or not isinstance(data.get("version"), int):
            raise CorruptModelError(f'{path}: expected {{"version": <int>, ...}}')
        return data

    def default(self, name: str) -> DefaultVersion:
        """The unpinned default of ``name`` (SPEC "Version policy"): the promoted version, else the newest."""
        record = self.promoted(name)
        if record is not None:
            return DefaultVersion(int(record["version"]), "promoted", record.get("promoted_at"),
                                  bool(record.get("forced", False)), str(record.get("note", "")),
                                  record.get("previous"))  # fmt: skip
        return DefaultVersion(self.latest_version(name), "newest")

    def load(self, name: str, version: int | None = None) -> ModelVersion:
        """Read and verify one version (the default when ``version`` is None)."""
        if version is None:
            version = self.default(name).version
        elif version not in self.versions(name):
            have = self.versions(name)
            if not have:
                raise ModelNotFoundError(f"model {name!r} not found in {self.root}")
            raise ModelNotFoundError(f"model {name!r} has no version {version} (versions: {have})")
        path = self.root / name / str(version)
        manifest = read_manifest(path)
        try:
            onnx_bytes = (path / MODEL_FILE).read_bytes()
        except OSError as exc:
            raise CorruptModelError(f"{path / MODEL_FILE}: cannot read ({exc.strerror})") from None
        digest = sha256_hex(onnx_bytes)
        if digest != manifest.get("sha256"):
            raise CorruptModelError(
                f"{path / MODEL_FILE}: sha256 {digest[:16]}... does not match the manifest's "
                f"{str(manifest.get('sha256'))[:16]}... (corrupted or modified after publishing)"
            )
        return ModelVersion(name=name, version=version, path=path, manifest=manifest, onnx_bytes=onnx_bytes)


def read_manifest(version_dir: Path) -> dict[str, Any]:
    path = version_dir / MANIFEST_FILE
    try:
        manifest = json.loads(path.read_text())
    except OSError as exc:
        raise CorruptModelError(f"{path}: cannot read ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CorruptModelError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(manifest, dict):
        raise CorruptModelError(f"{path}: expected a JSON object")
    return manifest


def publish(root: Path | str, name: str, onnx_bytes: bytes, manifest: dict[str, Any]) -> ModelVersion:
    """Publish ``onnx_bytes`` as the next version of ``name``; returns the verified, published version.

    ``manifest`` holds every SPEC field except name, version, sha256 and created_at, which are filled in
    here. Concurrent publishers are serialised by a lock file; an existing version is never touched.
    """
    root = Path(root)
    check_name(name)
    model_dir = root / name
    model_dir.mkdir(parents=True, exist_ok=True)
    with _publish_lock(model_dir):
        version = max(Registry(root).versions(name), default=0) + 1
        final = model_dir / str(version)
        full = {
            **manifest,
            "name": name,
            "version": version,
            "sha256": sha256_hex(onnx_bytes),
            "created_at": manifest.get("created_at") or _utc_now(),
        }
        missing = [k for k in REQUIRED_MANIFEST_FIELDS if k not in full]
        if missing:
            raise RegistryError(f"manifest lacks {', '.join(missing)}")
        staging = Path(tempfile.mkdtemp(dir=model_dir, prefix=f".staging-{version}-"))
        try:
            atomic_write_bytes(staging / MODEL_FILE, onnx_bytes)
            atomic_write_json(staging / MANIFEST_FILE, full)
            os.chmod(staging, 0o755)  # mkdtemp makes it 0700; served files must be readable by others
            if final.exists():  # only a foreign writer ignoring the lock could get here
                raise RegistryError(f"{final} already exists; versions are never overwritten")
            os.rename(staging, final)  # atomic: the version appears complete or not at all
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        fsync_dir(model_dir)
    return Registry(root).load(name, version)


def _headline(manifest: dict[str, Any]) -> tuple[dict[str, float], bool]:
    """The held-out metrics promote compares, and whether higher is better."""
    metrics = manifest.get("metrics") or {}
    test = metrics.get("test") or {}
    if manifest.get("kind") == "feasibility":
        return {k: float(test[k]) for k in FEASIBILITY_METRICS if isinstance(test.get(k), int | float)}, True
    return {k: float(test[k]) for k in TRAJECTORY_METRICS if isinstance(test.get(k), int | float)}, False


def compare_metrics(candidate: dict[str, Any], current: dict[str, Any]) -> list[str]:
    """Why ``candidate``'s held-out metrics are worse than ``current``'s (empty: not worse)."""
    mine, higher = _headline(candidate)
    theirs, _ = _headline(current)
    if not mine:
        return ["it has no held-out metrics (manifest metrics.test) to compare"]
    worse = []
    for key, value in theirs.items():
        if key not in mine:
            worse.append(f"{key} missing (current: {value:.4g})")
        elif (mine[key] < value) if higher else (mine[key] > value):
            worse.append(f"{key} {mine[key]:.4g} vs {value:.4g}")
    return worse


def promote(root: Path | str, name: str, version: int, *, force: bool = False, note: str = "") -> DefaultVersion:
    """Make ``version`` the default of ``name`` (atomic). Refuses a version whose held-out metrics are worse
    than the current default's unless ``force``; promoting an earlier version is how to roll back."""
    registry = Registry(root)
    check_name(name)
    model_dir = registry.root / name
    if not model_dir.is_dir():
        raise ModelNotFoundError(f"model {name!r} not found in {registry.root}")
    with _publish_lock(model_dir):
        candidate = registry.load(name, version)  # exists and its checksum holds
        record = registry.promoted(name)
        current = registry.default(name) if registry.versions(name) else None
        if current is not None and current.version != version and not force:
            worse = compare_metrics(candidate.manifest, registry.load(name, current.version).manifest)
            if worse:
                raise PromotionRefused(
                    f"{name} version {version} is worse than the default, version {current.version} "
                    f"({current.why}): {'; '.join(worse)}. Pass --force to promote it anyway"
                )
        history = list((record or {}).get("history", []))
        if record is not None:
            history.append({k: record.get(k) for k in ("version", "promoted_at", "forced", "note")})
        new = {
            "version": version, "promoted_at": _utc_now(), "forced": bool(force), "note": note,
            "previous": current.version if current is not None and current.version != version
            else (record or {}).get("previous"),
            "history": history[-50:],
        }  # fmt: skip
        atomic_write_json(model_dir / DEFAULT_FILE, new)
        fsync_dir(model_dir)
    return registry.default(name)


@contextmanager
def _publish_lock(model_dir: Path) -> Iterator[None]:
    with open(model_dir / ".publish.lock", "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _utc_now() -> str:
    from datetime import UTC, datetime

    return datetime.now(UTC).isoformat(timespec="seconds")
