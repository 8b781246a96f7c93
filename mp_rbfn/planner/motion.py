"""What a driven trajectory does to its occupants, from its speeds and steering angles at every time step: the
figures ``mp-rbfn demo``, ``mp-rbfn drive`` and ``mp-rbfn compare`` report (issue 25, item 5).

The longitudinal acceleration between samples is ``diff(v) / dt`` [K] (how a CommonRoad solution's states are read:
finite differences of v), its step from one sample to the next ``diff(a)`` [K-1] and the jerk ``diff(a) / dt``.
Planners that switch plans without carrying the car's acceleration into the next plan show it here: each switch is
a step in a, a spike in the jerk.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class MotionFigures:
    max_accel_step_m_s2: float  # max |a_{k+1} - a_k| between consecutive steps
    max_jerk_m_s3: float  # max |d a / dt|
    rms_jerk_m_s3: float
    max_abs_accel_m_s2: float  # max |a|
    max_lat_accel_m_s2: float  # max |v^2 tan(delta) / l| (the KS model's)

    def as_json(self) -> dict[str, Any]:
        return {k: (None if math.isnan(v) else v) for k, v in asdict(self).items()}


def motion_figures(v: np.ndarray, delta: np.ndarray, dt: float, wheelbase_m: float) -> MotionFigures:
    """``v`` [K+1] speeds [m/s] and ``delta`` [K+1] steering angles [rad] at steps of ``dt`` [s] (module docstring).
    Figures of fewer samples than they need are NaN."""
    v = np.asarray(v, dtype=np.float64)
    delta = np.asarray(delta, dtype=np.float64)
    accel = np.diff(v) / dt  # [K]
    step = np.diff(accel)  # [K-1]
    jerk = step / dt
    lat = v**2 * np.tan(delta) / wheelbase_m

    def most(x: np.ndarray) -> float:
        return float(np.abs(x).max()) if len(x) else math.nan

    return MotionFigures(
        max_accel_step_m_s2=most(step),
        max_jerk_m_s3=most(jerk),
        rms_jerk_m_s3=float(np.sqrt(np.mean(jerk**2))) if len(jerk) else math.nan,
        max_abs_accel_m_s2=most(accel),
        max_lat_accel_m_s2=most(lat),
    )
