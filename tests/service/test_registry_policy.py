"""The registry's version policy rule by rule (SPEC "Version policy"), on plain bytes: the registry never parses
ONNX, so these run without torch or onnxruntime and fast enough for mutation testing (scripts/mutation.sh)."""

from __future__ import annotations

import json
import os
import re
import stat
from pathlib import Path
from typing import Any

import pytest

from mp_rbfn.service.registry import (
    DEFAULT_FILE,
    REQUIRED_MANIFEST_FIELDS,
    CorruptModelError,
    DefaultVersion,
    ModelNotFoundError,
    PromotionRefused,
    Registry,
    RegistryError,
    check_name,
    compare_metrics,
    promote,
    publish,
    sha256_hex,
)

GOOD = {"position_m": 0.1, "velocity_m_s": 0.2, "heading_rad": 0.01}


def manifest(test: dict[str, Any] | None = None, **extra: Any) -> dict[str, Any]:
    base: dict[str, Any] = {k: {} for k in REQUIRED_MANIFEST_FIELDS if k not in ("name", "version", "sha256",
                                                                                 "created_at")}  # fmt: skip
    base["metrics"] = {"test": test} if test is not None else {}
    return {**base, **extra}


def test_names() -> None:
    for ok in ("m", "mp-rbfn", "A.b_c-9", "x" * 64):
        assert check_name(ok) == ok
    for bad in ("", ".hidden", "-x", "a/b", "a b", "x" * 65, "é"):
        with pytest.raises(RegistryError, match="model name"):
            check_name(bad)


def test_publish_fills_in_the_identity_and_verifies_on_read(tmp_path: Path) -> None:
    got = publish(tmp_path, "m", b"bytes-1", manifest(GOOD, created_at="2020-01-01T00:00:00+00:00"))
    assert (got.name, got.version, got.onnx_bytes) == ("m", 1, b"bytes-1")
    assert got.path == tmp_path / "m" / "1"
    assert got.manifest["sha256"] == sha256_hex(b"bytes-1") and got.manifest["name"] == "m"
    assert got.manifest["version"] == 1 and got.manifest["created_at"] == "2020-01-01T00:00:00+00:00"
    second = publish(tmp_path, "m", b"bytes-2", manifest(GOOD, name="ignored", version=99))
    assert second.version == 2 and second.manifest["name"] == "m" and second.manifest["version"] == 2
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", second.manifest["created_at"])
    # served files are readable by others; nothing is left in staging
    assert stat.S_IMODE(os.stat(second.path).st_mode) == 0o755
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == [".publish.lock", "1", "2"]
    on_disk = json.loads((second.path / "manifest.json").read_text())
    assert on_disk == second.manifest and (second.path / "model.onnx").read_bytes() == b"bytes-2"


def test_publish_refuses_a_manifest_without_the_spec_fields(tmp_path: Path) -> None:
    incomplete = manifest(GOOD)
    del incomplete["vehicle"], incomplete["training_time_s"]
    with pytest.raises(RegistryError, match=r"manifest lacks vehicle, training_time_s$"):
        publish(tmp_path, "m", b"x", incomplete)
    assert Registry(tmp_path).versions("m") == []
    assert [p.name for p in (tmp_path / "m").iterdir()] == [".publish.lock"]
    with pytest.raises(RegistryError, match="model name"):
        publish(tmp_path, "../evil", b"x", manifest(GOOD))


def test_listing_skips_what_is_not_a_version_or_a_model(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"x", manifest(GOOD))
    for junk in ("0", "-1", ".staging-2-abc", "v3", "10x"):
        (tmp_path / "m" / junk).mkdir()
    (tmp_path / "m" / "12").write_text("a file, not a version")
    (tmp_path / "m" / "5").mkdir()
    (tmp_path / ".hidden").mkdir()
    (tmp_path / "afile").write_text("")
    registry = Registry(tmp_path)
    assert registry.versions("m") == [1, 5] and registry.latest_version("m") == 5
    assert registry.model_names() == ["m"]
    assert registry.versions("../m") == [] and registry.versions("nope") == []
    assert Registry(tmp_path / "missing").model_names() == []
    publish(tmp_path, "a-model", b"y", manifest(GOOD))
    assert registry.model_names() == ["a-model", "m"]


def test_unknown_models_and_versions_are_named(tmp_path: Path) -> None:
    registry = Registry(tmp_path)
    with pytest.raises(ModelNotFoundError, match=r"model 'm' has no versions in .* \(models there: none\)"):
        registry.latest_version("m")
    publish(tmp_path, "m", b"x", manifest(GOOD))
    publish(tmp_path, "other", b"x", manifest(GOOD))
    with pytest.raises(ModelNotFoundError, match=r"models there: m, other"):
        registry.latest_version("third")
    with pytest.raises(ModelNotFoundError, match=r"model 'm' has no version 3 \(versions: \[1\]\)"):
        registry.load("m", 3)
    with pytest.raises(ModelNotFoundError, match=r"model 'third' not found in"):
        registry.load("third", 1)
    with pytest.raises(ModelNotFoundError, match="not found"):
        promote(tmp_path, "third", 1)


def test_a_modified_or_missing_model_file_is_corrupt(tmp_path: Path) -> None:
    path = publish(tmp_path, "m", b"original", manifest(GOOD)).path
    (path / "model.onnx").write_bytes(b"tampered")
    with pytest.raises(CorruptModelError, match=r"model.onnx: sha256 [0-9a-f]{16}\.\.\. does not match the manifest's "
                                                r"[0-9a-f]{16}\.\.\. \(corrupted"):  # fmt: skip
        Registry(tmp_path).load("m", 1)
    (path / "model.onnx").unlink()
    with pytest.raises(CorruptModelError, match=r"model\.onnx: cannot read"):
        Registry(tmp_path).load("m", 1)


@pytest.mark.parametrize(
    ("content", "message"),
    [("{broken", "not valid JSON"), ("[1, 2]", "expected a JSON object"), (b"\xff\xfe", "not valid JSON"), (None,
                                                                                                        "cannot read")],
)  # fmt: skip
def test_a_broken_manifest_is_corrupt(tmp_path: Path, content: str | bytes | None, message: str) -> None:
    path = publish(tmp_path, "m", b"x", manifest(GOOD)).path / "manifest.json"
    if content is None:
        path.unlink()
    else:
        path.write_bytes(content.encode() if isinstance(content, str) else content)
    with pytest.raises(CorruptModelError, match=message):
        Registry(tmp_path).load("m", 1)


def test_the_default_is_the_newest_until_something_is_promoted(tmp_path: Path) -> None:
    for i in range(3):
        publish(tmp_path, "m", bytes([i]), manifest(GOOD))
    registry = Registry(tmp_path)
    assert registry.promoted("m") is None
    assert registry.default("m") == DefaultVersion(3, "newest")
    assert registry.load("m").version == 3
    got = promote(tmp_path, "m", 2, note="pin")
    assert (got.version, got.why, got.forced, got.note, got.previous) == (2, "promoted", False, "pin", 3)
    assert got.promoted_at is not None and registry.load("m").version == 2
    publish(tmp_path, "m", b"newer", manifest({k: v / 2 for k, v in GOOD.items()}))
    assert registry.default("m").version == 2  # publishing never moves a promoted default
    assert got.as_dict() == {"version": 2, "why": "promoted", "promoted_at": got.promoted_at, "forced": False,
                             "note": "pin", "previous": 3}  # fmt: skip


@pytest.mark.parametrize(
    ("content", "message"),
    [("{not json", "unreadable"), ('["version", 1]', "expected"), ('{"version": "2"}', "expected"),
     ('{"note": "x"}', "expected"), (b"\xff", "unreadable")],
)  # fmt: skip
def test_a_broken_default_file_is_named(tmp_path: Path, content: str | bytes, message: str) -> None:
    publish(tmp_path, "m", b"x", manifest(GOOD))
    (tmp_path / "m" / DEFAULT_FILE).write_bytes(content.encode() if isinstance(content, str) else content)
    with pytest.raises(CorruptModelError, match=message) as err:
        Registry(tmp_path).default("m")
    assert "default.json" in str(err.value)


def test_a_default_file_with_only_a_version(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"x", manifest(GOOD))
    (tmp_path / "m" / DEFAULT_FILE).write_text('{"version": 1}')
    assert Registry(tmp_path).default("m") == DefaultVersion(1, "promoted", None, False, "", None)
    (tmp_path / "m" / DEFAULT_FILE).write_text('{"version": 1, "forced": 1, "note": 7, "previous": 4}')
    got = Registry(tmp_path).default("m")
    assert got.forced is True and got.note == "7" and got.previous == 4


@pytest.mark.parametrize(
    ("candidate", "worse"),
    [
        (GOOD, []),
        ({**GOOD, "position_m": 0.05}, []),
        ({**GOOD, "position_m": 0.11}, ["position_m 0.11 vs 0.1"]),
        ({**GOOD, "velocity_m_s": 0.3, "heading_rad": 0.02}, ["velocity_m_s 0.3 vs 0.2", "heading_rad 0.02 vs 0.01"]),
        ({"position_m": 0.1, "velocity_m_s": 0.2}, ["heading_rad missing (current: 0.01)"]),
        ({"position_m": 0.1, "velocity_m_s": 0.2, "heading_rad": "0.0"}, ["heading_rad missing (current: 0.01)"]),
        ({}, ["it has no held-out metrics (manifest metrics.test) to compare"]),
    ],
)
def test_trajectory_metrics_lower_is_better(candidate: dict[str, Any], worse: list[str]) -> None:
    assert compare_metrics(manifest(candidate), manifest(GOOD)) == worse


def test_metrics_the_current_lacks_are_not_compared_and_integers_count() -> None:
    assert compare_metrics(manifest({"position_m": 9, "velocity_m_s": 0.05}), manifest({"velocity_m_s": 0.1})) == []
    assert compare_metrics(manifest({"position_m": 2}), manifest({"position_m": 1})) == ["position_m 2 vs 1"]
    assert compare_metrics(manifest({**GOOD, "other": 9.0}), manifest({**GOOD, "other": 0.0})) == []
    no_test = manifest(GOOD)
    no_test["metrics"] = None
    assert compare_metrics(manifest(GOOD), no_test) == []
    assert compare_metrics(no_test, manifest(GOOD)) == ["it has no held-out metrics (manifest metrics.test) to compare"]


def test_classifier_metrics_higher_is_better() -> None:
    current = manifest({"feasible_accepted": 0.99, "infeasible_rejected": 0.9}, kind="feasibility")
    better = manifest({"feasible_accepted": 0.995, "infeasible_rejected": 0.9}, kind="feasibility")
    worse = manifest({"feasible_accepted": 0.98, "infeasible_rejected": 0.95}, kind="feasibility")
    assert compare_metrics(better, current) == []
    assert compare_metrics(worse, current) == ["feasible_accepted 0.98 vs 0.99"]
    # a classifier's trajectory metrics are not what counts
    assert (
        compare_metrics(manifest({"position_m": 9.0, **better["metrics"]["test"]}, kind="feasibility"), current) == []
    )
    assert compare_metrics(manifest(GOOD, kind="feasibility"), current) == [
        "it has no held-out metrics (manifest metrics.test) to compare"]  # fmt: skip


def test_promote_refuses_worse_unless_forced_and_keeps_the_history(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"1", manifest(GOOD))
    publish(tmp_path, "m", b"2", manifest({**GOOD, "heading_rad": 0.02}))
    publish(tmp_path, "m", b"3", manifest({**GOOD, "heading_rad": 0.005}))
    # default: newest (3); promoting 3 itself compares nothing
    first = promote(tmp_path, "m", 3)
    assert (first.version, first.previous, first.forced) == (3, None, False)
    with pytest.raises(PromotionRefused) as err:
        promote(tmp_path, "m", 2)
    assert str(err.value) == (
        "m version 2 is worse than the default, version 3 (promoted): heading_rad 0.02 vs 0.005. "
        "Pass --force to promote it anyway"
    )
    assert Registry(tmp_path).default("m").version == 3  # the refusal changed nothing
    forced = promote(tmp_path, "m", 2, force=True, note="rollback test")
    assert (forced.version, forced.previous, forced.forced, forced.note) == (2, 3, True, "rollback test")
    again = promote(tmp_path, "m", 2)  # re-promoting the default: no comparison, keeps the previous
    assert (again.version, again.previous, again.forced) == (2, 3, False)
    back = promote(tmp_path, "m", 3)  # better than 2: no force needed
    assert (back.version, back.previous) == (3, 2)
    record = json.loads((tmp_path / "m" / DEFAULT_FILE).read_text())
    assert [h["version"] for h in record["history"]] == [3, 2, 2]
    assert record["history"][1] == {"version": 2, "promoted_at": record["history"][1]["promoted_at"], "forced": True,
                                    "note": "rollback test"}  # fmt: skip
    assert set(record) == {"version", "promoted_at", "forced", "note", "previous", "history"}
    assert record["version"] == 3 and record["forced"] is False and record["note"] == ""


def test_promote_against_the_newest_when_nothing_was_promoted(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"1", manifest({**GOOD, "position_m": 0.5}))
    publish(tmp_path, "m", b"2", manifest(GOOD))
    with pytest.raises(PromotionRefused, match=r"version 2 \(newest\): position_m 0.5 vs 0.1"):
        promote(tmp_path, "m", 1)
    assert promote(tmp_path, "m", 1, force=True).previous == 2


def test_promote_keeps_fifty_history_entries(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"1", manifest(GOOD))
    publish(tmp_path, "m", b"2", manifest(GOOD))
    for i in range(53):
        promote(tmp_path, "m", 1 + i % 2)
    history = json.loads((tmp_path / "m" / DEFAULT_FILE).read_text())["history"]
    assert len(history) == 50 and history[-1]["version"] == 2 and history[0]["version"] == 1


def test_promote_checks_the_candidate_first(tmp_path: Path) -> None:
    path = publish(tmp_path, "m", b"1", manifest(GOOD)).path
    publish(tmp_path, "m", b"2", manifest(GOOD))
    (path / "model.onnx").write_bytes(b"tampered")
    with pytest.raises(CorruptModelError):
        promote(tmp_path, "m", 1, force=True)
    assert not (tmp_path / "m" / DEFAULT_FILE).exists()
    with pytest.raises(RegistryError, match="model name"):
        promote(tmp_path, "bad name", 1)


def test_publish_creates_a_missing_registry_and_returns_the_new_version(tmp_path: Path) -> None:
    root = tmp_path / "a" / "b"
    assert publish(root, "m", b"1", manifest(GOOD)).version == 1
    publish(root, "m", b"2", manifest(GOOD))
    promote(root, "m", 1)
    third = publish(root, "m", b"3", manifest(GOOD))  # the published version, not the (promoted) default
    assert (third.version, third.onnx_bytes) == (3, b"3")


def test_a_version_directory_in_the_way_is_never_overwritten(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"1", manifest(GOOD))
    (tmp_path / "m" / "2").write_text("not a directory: not a version, but in the way")
    with pytest.raises(RegistryError, match=r"/m/2 already exists; versions are never overwritten$"):
        publish(tmp_path, "m", b"2", manifest(GOOD))
    assert (tmp_path / "m" / "2").read_text().startswith("not a directory")
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == [".publish.lock", "1", "2"]  # staging removed


def test_every_worse_metric_is_named_in_the_refusal(tmp_path: Path) -> None:
    publish(tmp_path, "m", b"1", manifest(GOOD))
    publish(tmp_path, "m", b"2", manifest({k: v * 2 for k, v in GOOD.items()}))
    promote(tmp_path, "m", 1)
    with pytest.raises(PromotionRefused) as err:
        promote(tmp_path, "m", 2)
    assert ": position_m 0.2 vs 0.1; velocity_m_s 0.4 vs 0.2; heading_rad 0.02 vs 0.01. Pass" in str(err.value)
