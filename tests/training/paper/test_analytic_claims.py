"""docs/results.md's claims about the analytic baseline, on real OCP solutions (the tiny generated dataset) rather
than loose sanity bounds: without heading matching it ends at yaw 0, so its error grows with |thetaf| and its final
heading error is |thetaf| exactly; matching the heading removes that error at T; the valid ones are the better ones."""

from __future__ import annotations

import numpy as np

from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.training.learning.data import Dataset
from mp_rbfn.training.learning.metrics import trajectory_errors
from mp_rbfn.training.paper.analytic import analytic_primitives


def test_the_analytic_baseline_behaves_as_the_results_say(tiny_dataset: Dataset) -> None:
    q, truth = tiny_dataset.queries, tiny_dataset.trajectories
    v_final = truth[:, -1, 2]
    plain = analytic_primitives(q, v_final, match_heading=False, vehicle=PAPER)
    matched = analytic_primitives(q, v_final, match_heading=True, vehicle=PAPER)
    # it cannot end at a final yaw other than 0: where it drives forward to a moving end, its final heading error
    # is |thetaf|, exactly (a primitive that reverses ends at yaw pi: the "forward" check rejects it)
    moving = plain.checks["forward"] & (v_final > 0.1)
    assert moving.mean() > 0.9
    gap = np.abs(plain.trajectories[moving, -1, 4] - truth[moving, -1, 4])
    np.testing.assert_allclose(gap, np.abs(q[moving, 4]), atol=1e-5)
    np.testing.assert_allclose(matched.trajectories[moving, -1, 4], q[moving, 4], atol=1e-6)
    # hence its error grows with |thetaf| (per yaw bin, where the tiny dataset has both bins)
    errors = trajectory_errors(plain.trajectories, truth, q)
    turning = np.abs(q[:, 4]) > 0.15  # the tiny dataset's final yaws are small
    straight = np.abs(q[:, 4]) < 0.01
    assert turning.any() and straight.any()
    final_gap = np.hypot(*(plain.trajectories[:, :, :2] - truth[:, :, :2]).transpose(2, 0, 1)).mean(axis=1)
    assert final_gap[turning].mean() > 2 * final_gap[straight].mean()
    # and it is far from the OCP's solutions, matched or not (the point of learning them)
    assert errors["position_m"] > 0.2
    assert trajectory_errors(matched.trajectories, truth, q)["heading_rad"] < errors["heading_rad"]
    # the primitives that pass every check are closer to the OCP than the rejected ones
    if plain.valid.any() and (~plain.valid).any():
        assert final_gap[plain.valid].mean() < final_gap[~plain.valid].mean()
