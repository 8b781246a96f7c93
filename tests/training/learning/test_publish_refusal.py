"""``publish`` refuses a model whose ONNX export fails the parity check: no version appears in the registry."""

from __future__ import annotations

from pathlib import Path

import pytest

from mp_rbfn.service.registry import Registry
from mp_rbfn.training.learning import export
from mp_rbfn.training.learning.publish import publish_run
from mp_rbfn.training.learning.train import TrainResult


def test_a_model_failing_parity_is_never_published(
    trained_run: TrainResult, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A zero tolerance: every real export (float32 ONNX against the float64 reference) now fails the check, the
    # folded graph and the traced fallback alike, exactly as a broken exporter would.
    monkeypatch.setattr(export, "PARITY_TOLERANCE", 0.0)
    monkeypatch.setattr(export, "PARITY_FLOAT32_MARGIN", 0.0)
    with pytest.raises(export.ExportError, match="differ by"):
        publish_run(trained_run.run_dir, tmp_path, "tiny")
    assert Registry(tmp_path).versions("tiny") == []
    assert not (tmp_path / "tiny").exists() or not any(p.name.isdigit() for p in (tmp_path / "tiny").iterdir())
    monkeypatch.setattr(export, "PARITY_TOLERANCE", 1e-4)
    assert publish_run(trained_run.run_dir, tmp_path, "tiny").version == 1
