"""The networks: MP-RBFN (paper eq. 14), its variants, and the paper's comparison models.

Every model maps raw SI queries q [B, F] to trajectories [B, 31, 5] ([x, y, v, delta, theta] at t = 0, 0.1,
..., 3 s) and, with ``accelerations``, a(t) [B, 31] [m/s^2]. F = 5, (v0, delta0, xf, yf, thetaf), in the paper's
variant; F = 6, (v0, delta0, a0, xf, yf, thetaf), in the a0 variant (a(0) = a0 fixed). Internally the outputs are
C columns per sample, [x, y, v, delta, theta(, a)], C = 5 or 6, in three parts:

    features  phi = f(scale(q))            [B, K]   (RBF layer on a latent space, RBF on q, or an MLP layer)
    head      r   = (phi W + b) * s + m    [B, 31, C]  linear; s, m fixed per-output scale and offset
    boundary  y   = r                      "none"    (MP-RBFN w/o interp., MLPs, basic RBFN)
              y   = g(q) + r               "interp"  (MP-RBFN, the "init. guess" of eq. 14)
              y   = g(q) + e(t) * r        "exact"   (ours: meets the boundary conditions by construction)

g(q) is eq. 14's linear interpolation in time between the known initial and final states (a: 0 at the end; from a0
at the start in the a0 variant, from 0 in the paper's, where a(0) is free); e(t) is a per-column time envelope that
is 0 wherever the boundary conditions fix the sample (x, y, theta, delta at t = 0 and T; v at t = 0; a at t = T and,
a0 variant, t = 0), so those samples equal g(q) exactly, whatever the weights.

The head is linear, so for fixed features the best W is a least-squares solve (``mp_rbfn.training.learning.train``).
Input scaling is a buffer inside the model, so the exported ONNX graph takes raw queries.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from mp_rbfn.kernel.contract import HORIZON_S, N_NODES, STATE_ORDER, TIME_GRID
from mp_rbfn.training.learning.config import Kernel
from mp_rbfn.training.learning.config import ModelConfig as ModelConfig  # re-exported: models' settings

N_STATES = len(STATE_ORDER)
N_OUT = N_NODES * N_STATES  # 155: the trajectory outputs; 186 with the accelerations column
ACCEL_COLUMN = N_STATES  # the internal column of a(t), after STATE_ORDER's five
_STAT_ROWS = 200_000  # rows used for the feature mean


def rbf(kernel: Kernel, r2: torch.Tensor) -> torch.Tensor:
    """rho(eps r) of Table I as a function of (eps r)^2 (no square root: smooth at r = 0)."""
    if kernel == "gaussian":
        return torch.exp(-r2)
    if kernel == "inverse_quadratic":
        return 1.0 / (1.0 + r2)
    return torch.rsqrt(1.0 + r2)


class LatentRbfLayer(nn.Module):
    """MP-RBFN's hidden layers: z = Z q (no bias), then phi_k = rho(eps_k |z_k - c_k|) per latent unit."""

    def __init__(self, n_in: int, n_latent: int, kernel: Kernel) -> None:
        super().__init__()
        self.kernel = kernel
        self.z = nn.Linear(n_in, n_latent, bias=False)
        self.centre = nn.Parameter(torch.zeros(n_latent))
        self.log_eps = nn.Parameter(torch.zeros(n_latent))  # eps = exp(log_eps) > 0

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        d = (self.z(q) - self.centre) * torch.exp(self.log_eps)
        return rbf(self.kernel, d * d)

    @torch.no_grad()
    def init_from(self, q: torch.Tensor, generator: torch.Generator) -> None:
        """Centres at the latent values of random samples, widths from the latent spread."""
        nn.init.normal_(self.z.weight, std=1.0 / math.sqrt(q.shape[1]), generator=generator)
        z = self.z(q)
        pick = torch.randint(0, q.shape[0], (z.shape[1],), generator=generator)
        self.centre.copy_(z[pick, torch.arange(z.shape[1])])
        self.log_eps.copy_(-torch.log(z.std(dim=0).clamp_min(1e-3)))


class InputRbfLayer(nn.Module):
    """The basic RBFN of eq. 12: centres c_k in the (scaled) input space, one shape eps_k each."""

    def __init__(self, n_in: int, n_centres: int, kernel: Kernel) -> None:
        super().__init__()
        self.kernel = kernel
        self.centres = nn.Parameter(torch.zeros(n_centres, n_in))
        self.log_eps = nn.Parameter(torch.zeros(n_centres))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        r2 = (q * q).sum(1, keepdim=True) - 2.0 * q @ self.centres.T + (self.centres * self.centres).sum(1)
        return rbf(self.kernel, r2.clamp_min(0.0) * torch.exp(2.0 * self.log_eps))

    @torch.no_grad()
    def init_from(self, q: torch.Tensor, generator: torch.Generator) -> None:
        pick = torch.randint(0, q.shape[0], (self.centres.shape[0],), generator=generator)
        self.centres.copy_(q[pick])
        self.log_eps.fill_(math.log(1.0))


class MlpLayer(nn.Module):
    """The comparison MLPs: one hidden layer of ``n_hidden`` units (tanh or sigmoid)."""

    def __init__(self, n_in: int, n_hidden: int, activation: str) -> None:
        super().__init__()
        self.linear = nn.Linear(n_in, n_hidden)
        self.activation = torch.tanh if activation == "tanh" else torch.sigmoid

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.activation(self.linear(q))

    @torch.no_grad()
    def init_from(self, q: torch.Tensor, generator: torch.Generator) -> None:
        nn.init.normal_(self.linear.weight, std=1.0 / math.sqrt(q.shape[1]), generator=generator)
        nn.init.uniform_(self.linear.bias, -1.0, 1.0, generator=generator)


class TrajectoryModel(nn.Module):
    """q [B, F] (raw SI) -> trajectories [B, 31, 5] (and a(t) [B, 31]); see the module docstring for the three parts."""

    q_mean: torch.Tensor  # [F] buffers, set by fit_statistics
    q_std: torch.Tensor
    phi_mean: torch.Tensor  # [K]
    out_mean: torch.Tensor  # [31 C]
    out_scale: torch.Tensor
    s: torch.Tensor  # [31] t / T
    envelope: torch.Tensor  # [31, C]

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.fields = config.query_fields
        self.n_columns = N_STATES + 1 if config.accelerations else N_STATES  # C
        n, n_in, n_out = config.latent, len(self.fields), N_NODES * self.n_columns
        if config.architecture == "mp-rbfn":
            self.features: nn.Module = LatentRbfLayer(n_in, n, config.kernel)
        elif config.architecture == "rbfn":
            self.features = InputRbfLayer(n_in, n, config.kernel)
        else:
            self.features = MlpLayer(n_in, n, config.architecture.removeprefix("mlp-"))
        self.head = nn.Linear(n, n_out)
        # Fixed statistics, set from the training data by ``fit_statistics``.
        self.register_buffer("q_mean", torch.zeros(n_in))
        self.register_buffer("q_std", torch.ones(n_in))
        # Feature mean [K], subtracted before the head: centred features keep the float32 sums of the head
        # from cancelling large terms (ONNX/PyTorch parity), the bias absorbs the shift exactly.
        self.register_buffer("phi_mean", torch.zeros(config.latent))
        self.register_buffer("out_mean", torch.zeros(n_out))
        self.register_buffer("out_scale", torch.ones(n_out))
        s = torch.tensor(TIME_GRID / HORIZON_S, dtype=torch.float32)  # t / T, exactly 0 and 1 at the ends
        self.register_buffer("s", s)
        envelope = _envelope(s, config.variant)[:, : self.n_columns]
        self.register_buffer("envelope", envelope if config.boundary == "exact" else torch.ones_like(envelope))

    @property
    def n_outputs(self) -> int:
        """Head outputs, 31 C (155, or 186 with accelerations)."""
        return N_NODES * self.n_columns

    # -- the three parts --------------------------------------------------------------------------
    def phi(self, q: torch.Tensor) -> torch.Tensor:
        """Hidden features [B, K] of raw queries, centred."""
        return self.features((q - self.q_mean) / self.q_std) - self.phi_mean

    def guess(self, q: torch.Tensor) -> torch.Tensor:
        """Eq. 14's interpolation branch [B, 31, C]; zeros when the boundary is "none"."""
        if self.config.boundary == "none":
            return q.new_zeros(q.shape[0], N_NODES, self.n_columns)
        part = {name: q[:, i : i + 1] for i, name in enumerate(self.fields)}  # each [B, 1]
        s = self.s
        one = torch.ones_like(s)
        # Columns: x, y, v, delta, theta (STATE_ORDER), then a: a0 -> 0 (a0 variant) or 0 (a(0) free).
        columns = [part["xf"] * s, part["yf"] * s, part["v0"] * one, part["delta0"] * (1.0 - s), part["thetaf"] * s]
        if self.n_columns > N_STATES:
            columns.append(part["a0"] * (1.0 - s) if "a0" in part else torch.zeros_like(part["v0"] * s))
        return torch.stack(columns, dim=2)

    def compose_all(self, q: torch.Tensor, head_out: torch.Tensor) -> torch.Tensor:
        """All output columns [B, 31, C] from the head's raw output [B, 31 C]."""
        r = (head_out * self.out_scale + self.out_mean).view(-1, N_NODES, self.n_columns)
        if self.config.boundary == "exact":
            r = r * self.envelope
        return self.guess(q) + r

    def compose(self, q: torch.Tensor, head_out: torch.Tensor) -> torch.Tensor:
        """Trajectories [B, 31, 5] from the head's raw output."""
        return self.compose_all(q, head_out)[..., :N_STATES]

    def outputs(self, q: torch.Tensor) -> torch.Tensor:
        """Every output column [B, 31, C]: the trajectory's five states, then a(t) where the model has it."""
        return self.compose_all(q, self.head(self.phi(q)))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        """Trajectories [B, 31, 5] (``outputs`` has the accelerations too)."""
        return self.outputs(q)[..., :N_STATES]

    # -- set-up from data -------------------------------------------------------------------------
    @torch.no_grad()
    def fit_statistics(self, q: torch.Tensor, y: torch.Tensor, seed: int = 0) -> None:
        """Input scaling, output scaling of the head's target, and feature initialisation from data."""
        self.q_mean.copy_(q.mean(0))
        self.q_std.copy_(q.std(0).clamp_min(1e-6))
        target = self.head_target(q, y)
        valid = torch.isfinite(target)
        mean = torch.where(valid, target, 0.0).sum(0) / valid.sum(0).clamp_min(1)
        var = torch.where(valid, (target - mean) ** 2, 0.0).sum(0) / valid.sum(0).clamp_min(1)
        self.out_mean.copy_(mean)
        self.out_scale.copy_(var.sqrt().clamp_min(1e-6))
        generator = torch.Generator().manual_seed(seed)
        scaled = (q - self.q_mean) / self.q_std
        self.features.init_from(scaled, generator)  # type: ignore[operator]
        self.phi_mean.copy_(self.features(scaled[:_STAT_ROWS]).mean(0))

    def head_target(self, q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """What the head must output before scaling, [B, 31 C] of targets y [B, 31, C]: (y - g) / e; NaN where
        e = 0 (fixed samples)."""
        r = y - self.guess(q)
        if self.config.boundary == "exact":
            r = torch.where(self.envelope > 0, r / self.envelope, torch.nan)
        return r.reshape(-1, self.n_outputs)

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _envelope(s: torch.Tensor, variant: str) -> torch.Tensor:
    """e(t) [31, 6]: 4 s (1 - s) (peak 1) for columns fixed at both ends, s for v (fixed at t = 0 only), 1 - s for a
    where only a(T) = 0 is fixed (a(0) free, the paper's variant)."""
    both = 4.0 * s * (1.0 - s)
    accel = both if variant == "a0" else 1.0 - s
    return torch.stack((both, both, s, both, both, accel), dim=1)


def head_column_fixed(model: TrajectoryModel) -> torch.Tensor:
    """[31 C] bool: outputs that the boundary conditions fix (their head weights are irrelevant)."""
    return (model.envelope == 0).reshape(-1)
