"""The feasibility classifier's network and its training: ``FeasibilityNet`` (queries float32 [N, F], raw SI ->
logit [N], its analytic features computed inside it), trained on ``feasibility_labels``' queries, and the served
threshold calibrated on tasks it never saw.

It exists apart from the labels (numpy, no torch) and from the artifact (the ONNX bytes, files and registry
versions the server loads): this is where torch trains and evaluates the network. The split is by task (shard),
so the threshold is calibrated on queries the network never saw: the largest one that accepts
``target_acceptance`` of the validation tasks' feasible queries. Every training query enters with its mirror
image (y -> -y). ``feasibility_artifact.recalibrate`` later moves the threshold to an off-grid calibration set's.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from mp_rbfn.kernel.contract import QUERY_FIELDS
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.learning.feasibility import ClassifierConfig, FeasibilityError
from mp_rbfn.training.learning.feasibility_labels import LabelledQueries, mirrored

_N_FEATURES = 17  # the paper variant's; the a0 variant adds _N_A0_FEATURES
_N_A0_FEATURES = 4


class FeasibilityNet(nn.Module):
    """queries [N, F] (raw SI, ``fields``: the paper's five or the a0 variant's six) -> logit [N]; the exported ONNX
    graph computes its sigmoid (``export_classifier``)."""

    def __init__(
        self, hidden: int = 64, layers: int = 3, vehicle: VehicleProfile = PAPER, fields: tuple[str, ...] = QUERY_FIELDS
    ) -> None:
        super().__init__()
        self.fields = tuple(fields)
        self._column = {name: i for i, name in enumerate(self.fields)}
        dims = [_N_FEATURES + (_N_A0_FEATURES if "a0" in self._column else 0), *([hidden] * layers)]
        blocks: list[nn.Module] = []
        for a, b in itertools.pairwise(dims):
            blocks += [nn.Linear(a, b), nn.SiLU()]
        blocks.append(nn.Linear(dims[-1], 1))
        self.mlp = nn.Sequential(*blocks)
        self.hidden, self.layers = hidden, layers
        self.vehicle = vehicle  # its numbers are constants of the features (and so of the exported graph)

    def features(self, q: torch.Tensor) -> torch.Tensor:
        col = self._column
        v = q[:, col["v0"]].clamp(min=0.0)
        d0, xf, yf, th = q[:, col["delta0"]], q[:, col["xf"]], q[:, col["yf"]], q[:, col["thetaf"]]
        veh = self.vehicle
        a_bar = veh.a_max_long_m_s2 * torch.clamp(veh.v_switch_m_s / v.clamp(min=1e-3), max=1.0)
        t1 = ((veh.v_max_m_s - v) / a_bar).clamp(0.0, 3.0)
        reach = v * t1 + 0.5 * a_bar * t1**2 + veh.v_max_m_s * (3.0 - t1)  # r_max, paper eq. 17 capped
        stop = v**2 / (2.0 * abs(veh.a_min_m_s2))  # r_min, eq. 16
        radius = torch.sqrt(xf**2 + yf**2 + 1e-6)
        lat0 = v**2 * torch.tan(d0) / veh.wheelbase_m / veh.a_max_lat_m_s2
        bearing = torch.atan2(yf, xf)
        v_avg = radius / 3.0  # the mean speed a 3 s path at least as long as the chord needs
        tan0 = torch.tan(d0)
        feats = [
            v / 14.0 - 1.0, d0, lat0, xf / reach, yf / reach, (radius - stop) / (reach - stop + 1e-3),
            th / 1.6, bearing, th - 2.0 * bearing, radius / 40.0, v * th / 28.0,
            v_avg / 14.0 - 1.0, (v_avg - v) / 10.0,
            2.0 * (radius - 3.0 * v) / 9.0 / veh.a_max_long_m_s2,  # mean acceleration to cover the chord
            radius * th / 9.0 / veh.a_max_lat_m_s2,  # mean lateral acceleration of turning by thetaf over it
            (th - v_avg * tan0 * 3.0 / veh.wheelbase_m) / 1.6,  # heading change the initial steering would give
            v_avg**2 * tan0 / veh.wheelbase_m / veh.a_max_lat_m_s2,
        ]  # fmt: skip
        if "a0" in col:  # a(0) = a0 fixed: how much of the ellipse it uses at t = 0, and what it does to the reach
            a0 = q[:, col["a0"]]
            a_bar0 = torch.where(a0 >= 0, a_bar, torch.full_like(a_bar, veh.a_max_long_m_s2))
            feats += [
                a0 / veh.a_max_long_m_s2,
                (a0 / a_bar0) ** 2 + lat0**2,  # the g-g ellipse's use at t = 0 (<= 1 where admissible)
                # the chord's mean acceleration beside a0's share of it (a ramp from a0 to 0 gives a0 / 3 over 3 s)
                (2.0 * (radius - 3.0 * v) / 9.0 - a0 / 3.0) / veh.a_max_long_m_s2,
                (radius - v * 3.0 - a0 * 1.5) / (reach - stop + 1e-3),  # the distance left once a0's ramp is driven
            ]
        return torch.stack(feats, dim=1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.mlp(self.features(q)).squeeze(1)
        return out


@dataclass
class TrainedClassifier:
    net: FeasibilityNet
    threshold: float
    report: dict[str, Any]
    onnx_bytes: bytes = b""


def rates(p: np.ndarray, feasible: np.ndarray, threshold: float) -> dict[str, float]:
    """Share of feasible queries accepted (p >= threshold) and of infeasible ones rejected."""
    accept = p >= threshold
    return {
        "feasible_accepted": float(accept[feasible].mean()) if feasible.any() else float("nan"),
        "infeasible_rejected": float((~accept[~feasible]).mean()) if (~feasible).any() else float("nan"),
        "n_feasible": int(feasible.sum()),
        "n_infeasible": int((~feasible).sum()),
    }


def calibrate(p_feasible: np.ndarray, target_acceptance: float) -> float:
    """The largest threshold that accepts at least ``target_acceptance`` of these feasible queries' p."""
    p = np.sort(p_feasible.astype(np.float64))
    k = int(np.floor((1.0 - target_acceptance) * len(p)))
    return float(np.nextafter(np.float32(p[min(k, len(p) - 1)]), np.float32(0.0)))


def train_classifier(
    data: LabelledQueries,
    config: ClassifierConfig,
    progress: Callable[[int, int, dict[str, float]], None] | None = None,
) -> TrainedClassifier:
    """Train on the training tasks, pick the best epoch and the threshold on the validation tasks."""
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    tasks = np.unique(data.task[data.task >= 0])
    val_tasks = rng.choice(tasks, max(1, round(config.val_fraction * len(tasks))), replace=False)
    is_val = np.isin(data.task, val_tasks)
    screened = data.task < 0
    is_val |= screened & (rng.random(len(data.task)) < config.val_fraction)
    train_q = np.concatenate([data.queries[~is_val], mirrored(data.queries[~is_val])])
    train_y = np.concatenate([data.feasible[~is_val]] * 2)
    val_q, val_y = data.queries[is_val], data.feasible[is_val]
    if not val_y.any() or val_y.all():
        raise FeasibilityError("the validation tasks need feasible and infeasible queries: use more tasks")
    net = FeasibilityNet(config.hidden, config.layers, data.vehicle, data.fields)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = max(1, int(np.ceil(len(train_q) / config.batch_size)))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, config.lr, total_steps=config.epochs * steps_per_epoch)
    pos_weight = torch.tensor(float((~train_y).sum()) / max(1.0, float(train_y.sum())))
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)  # both classes weigh the same in total
    xt, yt = torch.from_numpy(train_q), torch.from_numpy(train_y.astype(np.float32))
    best: tuple[float, dict[str, torch.Tensor], int] = (np.inf, {}, 0)
    started = time.perf_counter()
    for epoch in range(1, config.epochs + 1):
        net.train()
        order = torch.from_numpy(rng.permutation(len(xt)))
        total = 0.0
        for i in range(steps_per_epoch):
            idx = order[i * config.batch_size : (i + 1) * config.batch_size]
            loss = loss_fn(net(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        p_val = predict_probability(net, val_q)
        threshold = calibrate(p_val[val_y], config.target_acceptance)
        val = rates(p_val, val_y, threshold)
        score = 1.0 - val["infeasible_rejected"]  # at the calibrated acceptance: the rejection decides
        if score < best[0]:
            best = (score, {k: v.detach().clone() for k, v in net.state_dict().items()}, epoch)
        if progress is not None:
            progress(epoch, config.epochs, {"loss": total / len(xt), "val_rejected": val["infeasible_rejected"],
                                            "val_accepted": val["feasible_accepted"]})  # fmt: skip
    net.load_state_dict(best[1])
    p_val = predict_probability(net, val_q)
    threshold = calibrate(p_val[val_y], config.target_acceptance)
    report: dict[str, Any] = {
        "config": asdict(config),
        "data": data.counts,
        "train_queries": len(train_q),
        "validation_tasks": len(val_tasks),
        "best_epoch": best[2],
        "threshold": threshold,
        "validation": rates(p_val, val_y, threshold),
        "train_time_s": time.perf_counter() - started,
    }
    return TrainedClassifier(net, threshold, report)


def predict_probability(net: FeasibilityNet, queries: np.ndarray, batch: int = 65536) -> np.ndarray:
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(queries), batch):
            out.append(torch.sigmoid(net(torch.from_numpy(np.asarray(queries[i : i + batch], np.float32)))).numpy())
    return np.concatenate(out) if out else np.zeros(0, np.float32)
