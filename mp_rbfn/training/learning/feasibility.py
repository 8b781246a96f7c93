"""The OCP-feasibility classifier behind ``p_feasible`` (SPEC "Answers a planner can trust"): what it is, and
what every stage of it shares (its configuration and its error).

A small MLP on a few analytic features of the query (the reachable annulus of paper eqs. 16-17, the g-g
use at t = 0, the end point's bearing and the arc consistency thetaf - 2 bearing), computed inside the
network, so the exported ONNX graph takes raw SI queries: ``queries`` float32 [N, 5] -> ``p_feasible``
float32 [N] (the probability that the OCP has a solution).

Its stages, one module each, each importing only the ones before it:

- ``feasibility_labels``: the labelled queries of a generated dataset (which are feasible, which are not, and
  how the negatives away from the flood fill's boundary are drawn);
- ``feasibility_net``: the network, its training on those queries split by task, and the threshold's
  calibration on the held-out tasks;
- ``feasibility_artifact``: the trained classifier as a model artifact: its ONNX export, the directory
  ``feasibility.onnx`` + ``feasibility.json``, the threshold recalibrated on an off-grid calibration set, and its
  publication in the registry as its own model (``mp-rbfn-feasibility``, see ``docs/planner-guide.md``).

``mp_rbfn.training.learning.feasibility_cli`` is ``mp-rbfn train-feasibility``, ``calibrate-feasibility`` and
``publish-feasibility``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mp_rbfn.kernel.errors import MpRbfnError


class FeasibilityError(MpRbfnError):
    """No usable training data, or an export that does not reproduce the network."""


@dataclass(frozen=True)
class ClassifierConfig:
    hidden: int = 64
    layers: int = 3
    epochs: int = 30
    batch_size: int = 8192
    lr: float = 5e-3
    weight_decay: float = 1e-5
    val_fraction: float = 0.15  # of the tasks (shards)
    target_acceptance: float = 0.99  # of the validation tasks' feasible queries, at the served threshold
    synthetic_per_task: int = 1500  # drawn per task, kept where beyond the boundary
    screened_draws: int = 200_000  # off-grid draws for certainly-infeasible queries
    seed: int = 0
