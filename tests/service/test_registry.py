"""The model registry: atomic publishing, versions never overwritten, checksums verified, no torch."""

from __future__ import annotations

import json
import multiprocessing as mp
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from mp_rbfn.service.registry import (
    CorruptModelError,
    ModelNotFoundError,
    Registry,
    RegistryError,
    publish,
)

MANIFEST = {
    "architecture": {"architecture": "test"}, "time_grid_s": [0.0], "state_order": ["x"], "vehicle": {},
    "ocp_weights": {}, "input_domain": {}, "training_data": {}, "metrics": {}, "training_time_s": 0.0,
    "library_versions": {},
}  # fmt: skip


def test_versions_count_up_and_the_newest_is_the_default(tmp_path: Path) -> None:
    for i in range(3):
        published = publish(tmp_path, "m", f"model {i}".encode(), MANIFEST)
        assert published.version == i + 1
    registry = Registry(tmp_path)
    assert registry.versions("m") == [1, 2, 3] and registry.model_names() == ["m"]
    assert registry.load("m").version == 3 and registry.load("m").onnx_bytes == b"model 2"
    assert registry.load("m", 1).manifest["sha256"] != registry.load("m", 2).manifest["sha256"]


def test_an_existing_version_is_never_overwritten(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"first", MANIFEST)
    (tmp_path / "m" / "7").mkdir()  # e.g. copied in by hand: the next version goes above it
    assert publish(tmp_path, "m", b"second", MANIFEST).version == 8
    assert Registry(tmp_path).load("m", 1).onnx_bytes == b"first"


def _publish_many(root: str, count: int) -> list[int]:
    return [publish(root, "m", b"x" * 100_000, MANIFEST).version for _ in range(count)]


def test_concurrent_publishers_get_distinct_versions(tmp_path: Path) -> None:
    with mp.get_context("spawn").Pool(3) as pool:
        results = pool.starmap(_publish_many, [(str(tmp_path), 4)] * 3)
    versions = sorted(v for r in results for v in r)
    assert versions == list(range(1, 13))
    assert not [p for p in (tmp_path / "m").iterdir() if p.name.startswith(".staging")]


def _read_until_done(root: str, ready: Any, done: Any, seen: Any) -> None:
    registry, loads, errors = Registry(root), 0, []
    ready.set()
    while not done.is_set():
        for version in registry.versions("m"):
            try:
                registry.load("m", version)
                loads += 1
            except (CorruptModelError, ModelNotFoundError) as exc:
                errors.append(str(exc))
    seen.put((loads, errors))


def test_a_concurrent_reader_never_sees_a_partial_version(tmp_path: Path) -> None:
    ctx = mp.get_context("spawn")
    ready, done, seen = ctx.Event(), ctx.Event(), ctx.Queue()
    reader = ctx.Process(target=_read_until_done, args=(str(tmp_path), ready, done, seen))
    reader.start()
    assert ready.wait(timeout=60)
    _publish_many(str(tmp_path), 25)  # 2.5 MB each way: big enough for a torn write to be visible
    done.set()
    loads, errors = seen.get(timeout=60)
    reader.join(timeout=60)
    assert errors == [] and loads > 0


def test_a_corrupted_model_file_is_rejected(tmp_path: Path) -> None:
    published = publish(tmp_path, "m", b"good bytes", MANIFEST)
    (published.path / "model.onnx").write_bytes(b"bad bytes!")
    with pytest.raises(CorruptModelError, match="does not match the manifest"):
        Registry(tmp_path).load("m", 1)


@pytest.mark.parametrize(("damage", "message"), [("missing", "cannot read"), ("garbage", "not valid JSON")])
def test_a_broken_manifest_is_rejected(tmp_path: Path, damage: str, message: str) -> None:
    published = publish(tmp_path, "m", b"bytes", MANIFEST)
    manifest = published.path / "manifest.json"
    if damage == "missing":
        manifest.unlink()
    else:
        manifest.write_text("{not json")
    with pytest.raises(CorruptModelError, match=message):
        Registry(tmp_path).load("m")


def test_unknown_models_and_versions_are_named(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"bytes", MANIFEST)
    with pytest.raises(ModelNotFoundError, match="'other' has no versions"):
        Registry(tmp_path).load("other")
    with pytest.raises(ModelNotFoundError, match=r"no version 5 \(versions: \[1\]\)"):
        Registry(tmp_path).load("m", 5)


def test_bad_names_and_incomplete_manifests_are_refused(tmp_path: Path) -> None:
    with pytest.raises(RegistryError, match="model name"):
        publish(tmp_path, "../escape", b"x", MANIFEST)
    with pytest.raises(RegistryError, match="lacks metrics"):
        publish(tmp_path, "m", b"x", {k: v for k, v in MANIFEST.items() if k != "metrics"})
    assert Registry(tmp_path).versions("m") == []


def test_the_default_model_in_the_repository_is_valid() -> None:
    root = Path(__file__).resolve().parents[2] / "models"
    if not Registry(root).versions("mp-rbfn"):
        pytest.skip("no default model published yet")
    published = Registry(root).load("mp-rbfn")
    assert published.manifest["name"] == "mp-rbfn" and json.dumps(published.manifest)


def test_the_registry_imports_neither_torch_nor_casadi() -> None:
    code = (
        "import sys, mp_rbfn.service.registry, mp_rbfn.kernel.contract; "
        "print(sorted({'torch', 'casadi'} & set(sys.modules)))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"


def test_promote_compares_held_out_metrics_and_records_the_history(tmp_path: Path) -> None:
    from mp_rbfn.kernel.errors import CorruptModelError
    from mp_rbfn.service.registry import PromotionRefused, promote

    from .conftest import publish_classifier_small, publish_small

    good = {"position_m": 0.1, "velocity_m_s": 0.1, "heading_rad": 0.01}
    v1 = publish_small(tmp_path, seed=1, test_metrics=good)
    v2 = publish_small(tmp_path, seed=2)  # no held-out metrics at all
    registry = Registry(tmp_path)
    assert registry.default("mp-rbfn").version == v2 and registry.default("mp-rbfn").why == "newest"
    assert promote(tmp_path, "mp-rbfn", v1).version == v1  # the newest (the default) has nothing to compare
    v3 = publish_small(tmp_path, seed=3, test_metrics={**good, "heading_rad": 0.005})  # better
    assert registry.default("mp-rbfn").version == v1  # publishing does not change the default
    with pytest.raises(PromotionRefused, match="no held-out metrics"):
        promote(tmp_path, "mp-rbfn", v2)
    assert promote(tmp_path, "mp-rbfn", v3, note="better heading").version == v3
    rollback = promote(tmp_path, "mp-rbfn", v1, force=True)  # worse heading: needs force
    assert (rollback.version, rollback.previous, rollback.forced) == (v1, v3, True)
    record = json.loads((tmp_path / "mp-rbfn" / "default.json").read_text())
    assert [h["version"] for h in record["history"]] == [v1, v3] and record["history"][1]["note"] == "better heading"
    with pytest.raises(ModelNotFoundError):
        promote(tmp_path, "mp-rbfn", 99)
    # Classifiers: higher acceptance and rejection rates are better.
    c1 = publish_classifier_small(tmp_path, seed=1, feasible_accepted=0.99, infeasible_rejected=0.95)
    c2 = publish_classifier_small(tmp_path, seed=2, feasible_accepted=0.99, infeasible_rejected=0.90)
    promote(tmp_path, "mp-rbfn-feasibility", c1)
    with pytest.raises(PromotionRefused, match="infeasible_rejected"):
        promote(tmp_path, "mp-rbfn-feasibility", c2)
    (tmp_path / "mp-rbfn" / "default.json").write_text("{not json")
    with pytest.raises(CorruptModelError, match="promote again"):
        registry.default("mp-rbfn")
