"""kinematic_violation: 0 for the OCP's own solutions, the right normalised excess for each broken constraint."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mp_rbfn.kernel.contract import DT_S
from mp_rbfn.kernel.vehicle import PAPER
from mp_rbfn.service.core.kinematics import TERMS, kinematic_violation, violation_terms

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "offgrid.npz"


@pytest.fixture(scope="module")
def ocp() -> np.ndarray:
    with np.load(FIXTURE) as data:
        out: np.ndarray = data["trajectories"]
    return out


def test_ocp_solutions_break_nothing(ocp: np.ndarray) -> None:
    assert kinematic_violation(ocp, vehicle=PAPER).max() < 1e-4
    assert set(violation_terms(ocp, vehicle=PAPER)) == set(TERMS)


def _straight(v: float = 10.0) -> np.ndarray:
    t = np.zeros((1, 31, 5), np.float32)
    t[0, :, 0] = v * DT_S * np.arange(31)
    t[0, :, 2] = v
    return t


@pytest.mark.parametrize(
    ("term", "edit", "want"),
    [
        ("steering", lambda t: t[0, 15:, 3].__setitem__(slice(None), 1.2), 0.2),  # |delta| 1.2 rad: 20 % over
        ("steering_rate", lambda t: t[0, 10:, 3].__setitem__(slice(None), 0.08), 0.08 / DT_S / 0.4 - 1),
        ("speed", lambda t: t[0, 20:21, 2].__setitem__(slice(None), 30.8), 30.8 / 28 - 1),
    ],
)
def test_each_broken_constraint_is_measured_against_its_bound(term: str, edit: object, want: float) -> None:
    t = _straight(10.0 if term != "speed" else 28.0)
    assert kinematic_violation(t, vehicle=PAPER)[0] == 0.0
    edit(t)  # type: ignore[operator]
    terms = violation_terms(t, vehicle=PAPER)
    assert terms[term][0] == pytest.approx(want, rel=1e-4)
    assert kinematic_violation(t, vehicle=PAPER)[0] >= terms[term][0]


def test_lateral_acceleration_beyond_the_ellipse() -> None:
    t = _straight(20.0)
    t[0, :, 3] = np.arctan(2 * 4.9 * PAPER.wheelbase_m / 400)  # twice the lateral limit, at constant speed
    t[0, 0, 3] = t[0, 1, 3]
    assert violation_terms(t, vehicle=PAPER)["gg_ellipse"][0] == pytest.approx(1.0, rel=1e-4)


def test_jerk_and_braking() -> None:
    t = _straight(20.0)
    t[0, 16:, 2] = 20.0 - 2.0 * np.arange(1, 16)  # a(t) jumps from 0 to -20 m/s^2
    terms = violation_terms(t, vehicle=PAPER)
    assert terms["braking"][0] == pytest.approx(20 / 11.5 - 1, rel=1e-3)
    assert terms["jerk"][0] > 10  # a jump of 20 m/s^2 in 0.1 s: 200 m/s^3
    assert np.isinf(kinematic_violation(np.full((1, 31, 5), np.nan, np.float32), vehicle=PAPER)[0])


def test_a_batch_scores_each_trajectory_as_alone(ocp: np.ndarray) -> None:
    # Small batches take their maxima in one reduceat, large ones series by series: the same bits either way, and
    # for non-finite values (inf) too.
    rng = np.random.default_rng(7)
    t = np.concatenate([ocp, ocp + rng.normal(0, 0.3, ocp.shape).astype(np.float32)])[:200].copy()
    t[5, 3, 2], t[70, 9, 3], t[150, 0, 1] = np.nan, np.inf, -np.inf
    whole = kinematic_violation(t, vehicle=PAPER)
    alone = np.concatenate([kinematic_violation(t[i : i + 1], vehicle=PAPER) for i in range(len(t))])
    assert whole.tobytes() == alone.tobytes()
    assert np.isinf(whole[[5, 70]]).all()
    for name, values in violation_terms(t, vehicle=PAPER).items():
        parts = [violation_terms(t[i : i + 64], vehicle=PAPER)[name] for i in range(0, len(t), 64)]
        assert values.tobytes() == np.concatenate(parts).tobytes(), name
