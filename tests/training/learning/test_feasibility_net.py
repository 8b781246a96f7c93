"""The feasibility classifier's calibration (``feasibility_net``): the threshold accepts the target share."""

from __future__ import annotations

import numpy as np

from mp_rbfn.training.learning.feasibility_net import calibrate


def test_calibrate_accepts_the_target_share() -> None:
    p = np.random.default_rng(0).uniform(size=10_000).astype(np.float32)
    threshold = calibrate(p, 0.99)
    assert 0.989 <= (p >= threshold).mean() <= 0.9912
