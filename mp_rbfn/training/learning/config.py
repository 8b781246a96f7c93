"""The typed settings of training (no torch: the CLI builds its flags from these on a serve-only install).

``ModelConfig`` is stored in checkpoints and in the registry manifest; ``TrainConfig`` is the identity of a
run directory (a resumed run must have the same), except ``device``: where a run computes is not what it is, so
a run may be resumed on another device (``Trainer._identity`` leaves it out). ``mp-rbfn train``'s flags are
generated from the field metadata (``mp_rbfn.flags``); validation is ``validate()``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from mp_rbfn.flags import flag
from mp_rbfn.kernel.contract import query_fields
from mp_rbfn.kernel.errors import MpRbfnError


class TrainingError(MpRbfnError):
    """Bad training settings, an unusable dataset, or a run directory of another run."""


Kernel = Literal["gaussian", "inverse_quadratic", "inverse_multiquadric"]
Boundary = Literal["none", "interp", "exact"]
Architecture = Literal["mp-rbfn", "rbfn", "mlp-tanh", "mlp-sigmoid"]
Device = Literal["cpu", "cuda", "auto"]
DEVICES: tuple[str, ...] = ("cpu", "cuda", "auto")
ARCHITECTURES: tuple[str, ...] = ("mp-rbfn", "rbfn", "mlp-tanh", "mlp-sigmoid")


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and hyperparameters; stored in checkpoints and in the registry manifest."""

    architecture: Architecture = field(
        default="mp-rbfn",
        metadata=flag("--arch", "mp-rbfn (eq. 14), rbfn (eq. 12), or an MLP with one hidden layer"),
    )
    boundary: Boundary = field(
        default="exact",
        metadata=flag("--boundary", "none: plain output; interp: eq. 14's interpolation branch; exact: boundary "
                      "conditions met by construction"),
    )  # fmt: skip
    kernel: Kernel = field(default="gaussian", metadata=flag("--kernel", "RBF kernel (Table I)"))
    # N: latent units = RBF units for mp-rbfn; centres for rbfn; hidden units for MLPs
    latent: int = field(default=1024, metadata=flag("--latent", "latent / hidden units N = K"))
    # A second output, a(t) [m/s^2] at the 31 samples (SPEC "accelerations in the answer"), learned from the OCP's
    # a(t) by the same head; a(T) = 0 (and a(0) = a0 in the a0 variant) by construction with the exact boundary.
    accelerations: bool = field(
        default=True,
        metadata=flag("--no-accelerations", "do not learn the accelerations output (models before it had none)",
                      invert=True),
    )  # fmt: skip
    # The OCP variant of the data ("free-a0": queries of 5 fields; "a0": 6, a0 third): taken from the data, not a flag.
    variant: str = "free-a0"

    @property
    def query_fields(self) -> tuple[str, ...]:
        return query_fields(self.variant)

    def validate(self) -> None:
        if self.architecture not in ARCHITECTURES:
            raise ValueError(f"architecture must be one of {', '.join(ARCHITECTURES)}, got {self.architecture!r}")
        if self.boundary not in ("none", "interp", "exact"):
            raise ValueError(f"boundary must be none, interp or exact, got {self.boundary!r}")
        if self.kernel not in ("gaussian", "inverse_quadratic", "inverse_multiquadric"):
            raise ValueError(f"unknown kernel {self.kernel!r}")
        if self.latent < 1:
            raise ValueError(f"latent must be >= 1, got {self.latent}")
        query_fields(self.variant)  # a ValueError naming the variants

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def label(self) -> str:
        """The name the paper's tables use."""
        if self.architecture == "mp-rbfn":
            return {"none": "MP-RBFN w/o interp.", "interp": "MP-RBFN", "exact": "MP-RBFN exact-BC (ours)"}[
                self.boundary
            ]
        return {"rbfn": "basic RBFN", "mlp-tanh": "MLP tanh", "mlp-sigmoid": "MLP sigmoid"}[self.architecture]


@dataclass(frozen=True)
class LossWeights:
    """Weights of the per-state MSEs [1/m^2, s^2/m^2, 1/rad^2, 1/rad^2].

    Defaults balance the states' typical errors (position ~0.2 m, velocity ~0.2 m/s, angles ~0.02 rad):
    angles get 100x so that 0.02 rad counts like 0.2 m.
    """

    position: float = field(default=1.0, metadata=flag("--w-position", "loss weight of the x, y MSE [1/m^2]"))
    velocity: float = field(default=1.0, metadata=flag("--w-velocity", "loss weight of the v MSE [s^2/m^2]"))
    heading: float = field(default=100.0, metadata=flag("--w-heading", "loss weight of the theta MSE [1/rad^2]"))
    steering: float = field(default=100.0, metadata=flag("--w-steering", "loss weight of the delta MSE [1/rad^2]"))
    acceleration: float = field(
        default=1.0, metadata=flag("--w-acceleration", "loss weight of the a(t) MSE [s^4/m^2] (accelerations output)")
    )


@dataclass(frozen=True)
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    weights: LossWeights = field(default_factory=LossWeights)
    head: Literal["lstsq", "adam"] = field(default="lstsq", metadata=flag("--head", "see above"))
    epochs: int = field(default=40, metadata=flag("--epochs", "epochs"))
    batch_size: int = field(default=1024, metadata=flag("--batch-size", "minibatch size"))
    lr: float = field(default=1e-3, metadata=flag("--lr", "Adam learning rate"))
    betas: tuple[float, float] = (0.9, 0.999)
    lr_schedule: Literal["cosine", "constant"] = field(
        default="cosine", metadata=flag("--lr-schedule", "cosine: decay to lr/20 over the run; constant: the paper's")
    )
    lstsq_rows: int = field(  # training rows used for each least-squares solve of the head; 0: all of them
        default=300_000,
        metadata=flag("--lstsq-rows", "training rows of each least-squares solve of the head (0: all)"),
    )
    ridge: float = field(  # Tikhonov term relative to mean(diag(phi^T phi)); bounds |W| for float32 parity
        default=1e-6, metadata=flag("--ridge", "least-squares ridge, relative")
    )
    mirror: bool = field(
        default=True, metadata=flag("--no-mirror", "do not add the mirrored training MPs", invert=True)
    )
    test_fraction: float = field(default=0.3, metadata=flag("--test-fraction", "held-out test share"))
    val_fraction: float = field(default=0.1, metadata=flag("--val-fraction", "validation share of train"))
    seed: int = field(default=0, metadata=flag("--seed", "seed of the split, initialisation and batches"))
    # A model.pt of an earlier run: its features (centres, widths, statistics) are the start instead of the
    # k-means initialisation, and the head is solved again on this run's data (--epochs 0: only that).
    init_from: str = field(
        default="",
        metadata=flag("--init-from", "start from this model.pt (same architecture flags) or a published version "
                      "(models/mp-rbfn/3: its folded graph's features, e.g. for another vehicle): the features are "
                      "kept and the head is solved again on this data; with --epochs 0 that is all",
                      metavar="MODEL_PT|VERSION_DIR"),
    )  # fmt: skip
    # A paper graph's features start an a0-variant model with an a0 row of this scale (training.learning.transfer):
    # 0.15-0.3 were best of 0, 0.15, 0.3, 0.5, 0.7, 1.0 on the a0 data's test split (docs/training.md).
    a0_row_scale: float = field(
        default=0.3,
        metadata=flag("--a0-row-scale", "--init-from a paper-variant graph for a0-variant data: how much each "
                      "feature moves with a0, relative to what the five other fields move it"),
    )  # fmt: skip
    # Keep the published graph's trajectory head and solve only the accelerations column on this data: a version of
    # that model "otherwise the same" with the accelerations output (training.learning.transfer.keep_graph_head).
    keep_head: bool = field(
        default=False,
        metadata=flag("--keep-head", "with --init-from a published version without accelerations and --epochs 0: "
                      "keep its trajectories exactly (its head) and learn only the accelerations output on this data"),
    )  # fmt: skip
    device: Device = field(  # not part of the run's identity: a run may resume on another device
        default="cpu",
        metadata=flag("--device", "where to train: cpu, cuda (an error without CUDA) or auto (cuda when available); "
                      "saved models are on the CPU either way"),
    )  # fmt: skip

    def validate(self) -> None:
        self.model.validate()
        if self.device not in DEVICES:
            raise TrainingError(f"device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        if self.head not in ("lstsq", "adam"):
            raise TrainingError(f"head must be lstsq or adam, got {self.head!r}")
        if self.batch_size < 1:
            raise TrainingError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.lstsq_rows < 0:
            raise TrainingError(f"lstsq_rows must be >= 0 (0: all rows), got {self.lstsq_rows}")
        if self.epochs < 0 or (self.epochs == 0 and not (self.init_from and self.head == "lstsq")):
            raise TrainingError(
                f"epochs must be >= 1, got {self.epochs} (0 only re-solves the head of --init-from, with --head lstsq)"
            )
        if self.keep_head and not (self.init_from and self.epochs == 0 and self.head == "lstsq"
                                   and self.model.accelerations):  # fmt: skip
            raise TrainingError("--keep-head needs --init-from VERSION_DIR, --epochs 0, --head lstsq and the "
                                "accelerations output (it keeps that version's head and adds a(t))")  # fmt: skip
        if not self.a0_row_scale >= 0:
            raise TrainingError(f"a0_row_scale must be >= 0, got {self.a0_row_scale}")
        if not self.lr > 0:
            raise TrainingError(f"lr must be > 0, got {self.lr}")
        if not 0.0 < self.test_fraction < 1.0 or not 0.0 < self.val_fraction < 1.0:
            raise TrainingError("test_fraction and val_fraction must lie in (0, 1)")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(raw: dict[str, Any]) -> TrainConfig:
        raw = dict(raw)
        raw["model"] = ModelConfig(**raw["model"])
        raw["weights"] = LossWeights(**raw["weights"])
        raw["betas"] = tuple(raw["betas"])
        return TrainConfig(**raw)
