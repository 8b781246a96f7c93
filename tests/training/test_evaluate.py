"""``mp-rbfn evaluate --quick`` end to end: a tiny generated dataset, every model of the paper, the report."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path


def test_quick_evaluation_writes_every_table(tmp_path: Path) -> None:
    out = tmp_path / "docs" / "results.md"
    done = subprocess.run(
        [sys.executable, "-m", "mp_rbfn.cli", "evaluate", "--quick", "--runs-dir", str(tmp_path / "runs"),
         "--out-md", str(out), "--threads", "1"],
        capture_output=True, text=True, timeout=600,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-3000:]
    text = out.read_text()
    for heading in ("Table I", "Table II", "Table III", "Table IV", "Fig. 1"):
        assert f"## {heading}" in text
    results = json.loads(out.with_suffix(".json").read_text())
    assert set(results["models"]) == {
        "mp-rbfn-gaussian", "mp-rbfn-inverse-quadratic", "mp-rbfn-inverse-multiquadric", "mlp-sigmoid",
        "mlp-tanh", "rbfn", "mp-rbfn-none", "mp-rbfn-exact",
    }  # fmt: skip
    for entry in results["models"].values():
        assert 0 < entry["metrics"]["position_m"] < 50
    analytic = results["analytic"]
    assert 0.0 <= analytic["valid_share"] <= 1.0 and analytic["metrics_all"]["position_m"] > 0
    timing = results["timing"]["ms"]
    assert {"ocp", "analytic", "mp-rbfn-torch", "mp-rbfn-onnxruntime"} <= set(timing)
    assert all(len(v) == 3 and min(v) > 0 for v in timing.values())
    assert timing["ocp"][2] > timing["mp-rbfn-onnxruntime"][2]  # the point of the paper
    assert (out.parent / "img" / "fan_analytic_vs_mprbfn.png").stat().st_size > 10_000
