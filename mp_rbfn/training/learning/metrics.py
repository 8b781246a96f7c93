"""Accuracy against the OCP (paper Tables II and III), in numpy so every model and baseline is scored alike.

All inputs are [N, 31, 5] trajectories in SPEC order [x, y, v, delta, theta] and queries [N, 5] (or [N, 6], the a0
variant; thetaf is the last field in both).
"""

from __future__ import annotations

import numpy as np

YAW_BINS_RAD: tuple[float, ...] = (0.0, 0.8, 1.6)  # Table III's final-yaw columns (|thetaf|, both signs)
_BIN_TOLERANCE_RAD = 1e-3


def trajectory_errors(pred: np.ndarray, truth: np.ndarray, queries: np.ndarray) -> dict[str, float]:
    """Mean errors over all MPs and samples, per-MP RMSE averaged (the paper's Table II), per-yaw-bin position.

    ``position_m``: mean Euclidean distance of (x, y); ``velocity_m_s``, ``heading_rad``, ``steering_rad``:
    mean absolute differences. ``*_rmse``: the RMSE along each MP, averaged over MPs.
    """
    pred = np.asarray(pred, dtype=np.float64)
    truth = np.asarray(truth, dtype=np.float64)
    if pred.shape != truth.shape or pred.ndim != 3 or pred.shape[2] != 5:
        raise ValueError(f"pred and truth must both be [N, 31, 5], got {pred.shape} and {truth.shape}")
    diff = pred - truth
    dist = np.hypot(diff[..., 0], diff[..., 1])  # [N, 31] m
    abs_v, abs_d, abs_th = (np.abs(diff[..., i]) for i in (2, 3, 4))
    out = {
        "n": len(pred),
        "position_m": float(dist.mean()),
        "velocity_m_s": float(abs_v.mean()),
        "heading_rad": float(abs_th.mean()),
        "steering_rad": float(abs_d.mean()),
        "position_rmse_m": float(np.sqrt((dist**2).mean(1)).mean()),
        "velocity_rmse_m_s": float(np.sqrt((abs_v**2).mean(1)).mean()),
        "heading_rmse_rad": float(np.sqrt((abs_th**2).mean(1)).mean()),
        "final_position_m": float(dist[:, -1].mean()),
        "max_position_m": float(dist.max()) if dist.size else 0.0,
    }
    for yaw in YAW_BINS_RAD:
        in_bin = np.abs(np.abs(queries[:, -1]) - yaw) < _BIN_TOLERANCE_RAD
        out[f"position_m_yaw_{yaw:.1f}"] = float(dist[in_bin].mean()) if in_bin.any() else float("nan")
        out[f"n_yaw_{yaw:.1f}"] = int(in_bin.sum())
    return out


def acceleration_errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """|a - a_OCP| [m/s^2] of accelerations [N, 31] over all MPs and samples: mean, p99 and max; p99 over MPs of
    each MP's mean; and the largest |a(T)| of ``pred`` (0 by construction)."""
    err = np.abs(np.asarray(pred, np.float64) - np.asarray(truth, np.float64))
    if not err.size:
        return {}
    return {
        "acceleration_m_s2": float(err.mean()),
        "acceleration_p99_m_s2": float(np.quantile(err, 0.99)),
        "acceleration_max_m_s2": float(err.max()),
        "acceleration_p99_mp_m_s2": float(np.quantile(err.mean(axis=1), 0.99)),
        "acceleration_end_max_abs_m_s2": float(np.abs(pred[:, -1]).max()),
    }


# Targets of issue 3 (the paper's MP-RBFN figures, Tables II and III).
PAPER_TARGETS: dict[str, float] = {
    "position_m": 0.23,
    "velocity_m_s": 0.17,
    "heading_rad": 0.02,
    "position_m_yaw_0.0": 0.22,
    "position_m_yaw_0.8": 0.22,
    "position_m_yaw_1.6": 0.30,
}


def targets_met(metrics: dict[str, float]) -> dict[str, bool]:
    return {key: bool(metrics.get(key, float("inf")) <= bound) for key, bound in PAPER_TARGETS.items()}
