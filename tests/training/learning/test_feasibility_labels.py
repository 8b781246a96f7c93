"""The feasibility classifier's labels (``feasibility_labels``), from a tiny generated dataset: every source of
labels is present, the screened queries are certainly infeasible, the negatives beyond the boundary are more than
a lattice cell from every feasible query of their task, and mirroring is an involution."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.dataset.domain import end_pose_admissible
from mp_rbfn.training.learning.feasibility import ClassifierConfig
from mp_rbfn.training.learning.feasibility_labels import labelled_queries, mirrored


def test_labels_come_from_the_shards_and_the_screens(tiny_dataset_dir: Path) -> None:
    data = labelled_queries(tiny_dataset_dir, ClassifierConfig(synthetic_per_task=400, screened_draws=3000))
    counts = data.counts
    assert counts["feasible"] > 0 and counts["boundary"] > 0 and counts["beyond_boundary"] > 0
    assert counts["screened"] > 0 and counts["tasks"] >= 4
    screened = data.queries[data.source == 3]
    assert not end_pose_admissible(
        screened, vehicle=PAPER
    ).any()  # certainly infeasible: a sound screen rejects every one
    assert data.feasible[data.source == 0].all() and not data.feasible[data.source > 0].any()
    # Beyond the boundary: no feasible query of the same task within one lattice cell.
    good = data.queries[data.source == 0]
    far = data.queries[data.source == 2]
    same = np.isclose(far[:, None, 0], good[None, :, 0]) & np.isclose(far[:, None, 1], good[None, :, 1])
    cells = np.abs(far[:, None, 2:] - good[None, :, 2:]) / np.array([3.0, 1.0, 0.16])
    near = same & (np.max(cells, axis=2) < 0.5)
    assert not near.any()
    np.testing.assert_array_equal(mirrored(mirrored(data.queries)), data.queries)
