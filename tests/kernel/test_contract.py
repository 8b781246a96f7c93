"""The kernel's shared formulas and rules, checked against their definitions (SPEC "Boundaries")."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from mp_rbfn.kernel.contract import (
    initial_state_admissible,
    initial_steering_limit,
    lateral_acceleration,
    steering_support,
    within_steering_support,
)
from mp_rbfn.kernel.vehicle import PAPER


def test_lateral_acceleration_is_v_squared_tan_delta_over_wheelbase() -> None:
    v, d = np.array([0.0, 10.0, 20.0]), np.array([0.3, -0.05, 0.01])
    np.testing.assert_allclose(lateral_acceleration(v, d, vehicle=PAPER), v**2 * np.tan(d) / 2.6)


@pytest.mark.parametrize("v0", [0.0, 1.0, 2.9, 5.0, 11.0, 20.0, 28.0])
def test_the_initial_steering_limit_is_the_edge_of_the_g_g_ellipse(v0: float) -> None:
    limit = float(initial_steering_limit(v0, vehicle=PAPER))
    assert 0 < limit <= PAPER.delta_max_rad
    assert initial_state_admissible(v0, limit, vehicle=PAPER) and initial_state_admissible(v0, -limit, vehicle=PAPER)
    assert not initial_state_admissible(v0, limit * 1.001 + 1e-6, vehicle=PAPER)
    if limit < PAPER.delta_max_rad:  # the lateral limit binds: exactly a_max_lat there
        assert lateral_acceleration(v0, limit, vehicle=PAPER) == pytest.approx(PAPER.a_max_lat_m_s2)


def test_steering_beyond_the_mechanical_limit_is_never_admissible() -> None:
    assert not initial_state_admissible(0.0, 1.05, vehicle=PAPER)
    assert initial_state_admissible(0.0, 1.0, vehicle=PAPER)


def test_steering_support_follows_the_data_at_each_speed() -> None:
    # Training data: at 5 m/s steering in [-0.2, 0.3], at 20 m/s only delta0 = 0.
    q = np.zeros((4, 5))
    q[:, 0] = [5.1, 5.2, 20.1, 20.2]
    q[:, 1] = [-0.2, 0.3, 0.0, 0.0]
    support = steering_support(q)
    v0 = np.array([5.0, 5.0, 5.0, 20.3, 20.3, 12.0])
    d0 = np.array([0.0, 0.35, -0.25, 0.005, 0.05, 0.0])
    assert within_steering_support(v0, d0, support).tolist() == [True, False, False, True, False, False]


def test_the_kernel_imports_nothing_else_of_the_project() -> None:
    code = (
        "import sys, mp_rbfn.kernel.contract, mp_rbfn.kernel.errors, mp_rbfn.kernel.atomic, mp_rbfn.kernel.queries_io; "
        "print(sorted(m for m in sys.modules if m.startswith('mp_rbfn') and not m.startswith('mp_rbfn.kernel')))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "['mp_rbfn']"


def test_the_grpc_transport_does_not_import_the_web_framework() -> None:
    code = "import sys, mp_rbfn.service.transports.grpc_server; print('fastapi' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
