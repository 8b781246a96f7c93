from __future__ import annotations

from pathlib import Path

from mp_rbfn.training.learning.plots import plot_flood_layer


def test_flood_layer_plot_is_written_with_its_counts(tmp_path: Path) -> None:
    png = tmp_path / "layer.png"
    counts = plot_flood_layer(png, 4.0, 0.0, 0.16)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert 0 < counts["feasible"] <= counts["attempted"] < counts["domain"]
