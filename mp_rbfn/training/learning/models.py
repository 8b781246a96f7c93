"""The networks: MP-RBFN (paper eq. 14), its variants, and the paper's comparison models.

Every model maps raw SI queries q [B, 5] = (v0, delta0, xf, yf, thetaf) to trajectories [B, 31, 5]
([x, y, v, delta, theta] at t = 0, 0.1, ..., 3 s) in three parts:

    features  phi = f(scale(q))            [B, K]   (RBF layer on a latent space, RBF on q, or an MLP layer)
    head      r   = (phi W + b) * s + m    [B, 31, 5]  linear; s, m fixed per-output scale and offset
    boundary  y   = r                      "none"    (MP-RBFN w/o interp., MLPs, basic RBFN)
              y   = g(q) + r               "interp"  (MP-RBFN, the "init. guess" of eq. 14)
              y   = g(q) + e(t) * r        "exact"   (ours: meets the boundary conditions by construction)

g(q) is eq. 14's linear interpolation in time between the known initial and final states; e(t) is a
per-state time envelope that is 0 wherever the state is fixed by the boundary conditions (x, y, theta,
delta at t = 0 and T; v at t = 0), so those samples equal g(q) exactly, whatever the weights.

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
N_OUT = N_NODES * N_STATES  # 155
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
    """q [B, 5] (raw SI) -> trajectories [B, 31, 5]; see the module docstring for the three parts."""

    q_mean: torch.Tensor  # [5] buffers, set by fit_statistics
    q_std: torch.Tensor
    phi_mean: torch.Tensor  # [K]
    out_mean: torch.Tensor  # [155]
    out_scale: torch.Tensor
    s: torch.Tensor  # [31] t / T
    envelope: torch.Tensor  # [31, 5]

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        n = config.latent
        if config.architecture == "mp-rbfn":
            self.features: nn.Module = LatentRbfLayer(5, n, config.kernel)
        elif config.architecture == "rbfn":
            self.features = InputRbfLayer(5, n, config.kernel)
        else:
            self.features = MlpLayer(5, n, config.architecture.removeprefix("mlp-"))
        self.head = nn.Linear(n, N_OUT)
        # Fixed statistics, set from the training data by ``fit_statistics``.
        self.register_buffer("q_mean", torch.zeros(5))
        self.register_buffer("q_std", torch.ones(5))
        # Feature mean [K], subtracted before the head: centred features keep the float32 sums of the head
        # from cancelling large terms (ONNX/PyTorch parity), the bias absorbs the shift exactly.
        self.register_buffer("phi_mean", torch.zeros(config.latent))
        self.register_buffer("out_mean", torch.zeros(N_OUT))
        self.register_buffer("out_scale", torch.ones(N_OUT))
        s = torch.tensor(TIME_GRID / HORIZON_S, dtype=torch.float32)  # t / T, exactly 0 and 1 at the ends
        self.register_buffer("s", s)
        self.register_buffer("envelope", _envelope(s) if config.boundary == "exact" else torch.ones(N_NODES, 5))

    # -- the three parts --------------------------------------------------------------------------
    def phi(self, q: torch.Tensor) -> torch.Tensor:
        """Hidden features [B, K] of raw queries, centred."""
        return self.features((q - self.q_mean) / self.q_std) - self.phi_mean

    def guess(self, q: torch.Tensor) -> torch.Tensor:
        """Eq. 14's interpolation branch [B, 31, 5]; zeros when the boundary is "none"."""
        if self.config.boundary == "none":
            return q.new_zeros(q.shape[0], N_NODES, N_STATES)
        v0, d0, xf, yf, thf = (q[:, i : i + 1] for i in range(5))
        s = self.s
        one = torch.ones_like(s)
        # Columns in STATE_ORDER: x, y, v, delta, theta.
        return torch.stack((xf * s, yf * s, v0 * one, d0 * (1.0 - s), thf * s), dim=2)

    def compose(self, q: torch.Tensor, head_out: torch.Tensor) -> torch.Tensor:
        """Trajectories from the head's raw output [B, 155]."""
        r = (head_out * self.out_scale + self.out_mean).view(-1, N_NODES, N_STATES)
        if self.config.boundary == "exact":
            r = r * self.envelope
        return self.guess(q) + r

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.compose(q, self.head(self.phi(q)))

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
        """What the head must output before scaling, [B, 155]: (y - g) / e; NaN where e = 0 (fixed samples)."""
        r = y - self.guess(q)
        if self.config.boundary == "exact":
            r = torch.where(self.envelope > 0, r / self.envelope, torch.nan)
        return r.reshape(-1, N_OUT)

    def n_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())


def _envelope(s: torch.Tensor) -> torch.Tensor:
    """e(t) [31, 5]: 4 s (1 - s) (peak 1) for states fixed at both ends, s for v (fixed at t = 0 only)."""
    both = 4.0 * s * (1.0 - s)
    return torch.stack((both, both, s, both, both), dim=1)


def head_column_fixed(model: TrajectoryModel) -> torch.Tensor:
    """[155] bool: outputs that the boundary conditions fix (their head weights are irrelevant)."""
    return (model.envelope == 0).reshape(-1)
