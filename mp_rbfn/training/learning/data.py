"""Training data from a generated dataset: the seeded 70/30 split, a validation part, and mirroring.

Mirroring: the OCP is symmetric under y -> -y (the vehicle frame's reflection), so the OCP solution of
(v0, -delta0, xf, -yf, -thetaf) is the reflected solution (x, -y, v, -delta, -theta). Adding the
reflections a partial dataset lacks to the training split doubles it at no solver cost and makes the
model symmetric where the sampled delta0 values are not. The split keeps a query and its reflection in
the same part (on the full grid both are in the data), so no test MP is ever trained on. a(t) and a0 keep their
sign under the reflection.

Queries are [N, 5] (v0, delta0, xf, yf, thetaf) or, a0 variant, [N, 6] (v0, delta0, a0, xf, yf, thetaf): the width
says which (``fields_of``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mp_rbfn.kernel.contract import fields_of_width, variant_of
from mp_rbfn.kernel.vehicle import PAPER, VehicleProfile
from mp_rbfn.training.dataset.format import MANIFEST_FILE, SETTINGS_FILE, dataset_vehicle, load_dataset

# Fields that change sign under the reflection y -> -y; states (x, y, v, delta, theta) likewise.
_ODD_FIELDS = ("yf", "thetaf", "delta0")
_STATE_MIRROR = np.array([1.0, -1.0, 1.0, -1.0, -1.0])


def fields_of(queries: np.ndarray) -> tuple[str, ...]:
    """The query fields of a batch [N, 5] or [N, 6] (the a0 variant)."""
    return fields_of_width(np.shape(queries)[1])


def query_mirror(fields: tuple[str, ...]) -> np.ndarray:
    """[F] signs of the reflection y -> -y on queries of ``fields``."""
    return np.array([-1.0 if f in _ODD_FIELDS else 1.0 for f in fields])


@dataclass(frozen=True)
class Split:
    """Index arrays into the dataset: train (minus validation), validation, test."""

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray


@dataclass(frozen=True)
class Dataset:
    queries: np.ndarray  # [N, F] float64, F = 5 or 6 (a0 variant)
    trajectories: np.ndarray  # [N, 31, 5] float64
    vehicle: VehicleProfile = PAPER  # the profile the data was generated for
    accelerations: np.ndarray | None = None  # [N, 31] the OCP's a(t) [m/s^2]; None where the data has none

    @staticmethod
    def load(path: Path) -> Dataset:
        data = load_dataset(path)
        return Dataset(queries=data["queries"], trajectories=data["trajectories"], vehicle=dataset_vehicle(path),
                       accelerations=data.get("accelerations"))  # fmt: skip

    def __len__(self) -> int:
        return len(self.queries)

    @property
    def fields(self) -> tuple[str, ...]:
        return fields_of(self.queries)

    @property
    def variant(self) -> str:
        """The OCP variant of the data: "a0" (six query fields) or "free-a0"."""
        return variant_of(self.fields)

    def subset(self, index: np.ndarray) -> Dataset:
        acc = None if self.accelerations is None else self.accelerations[index]
        return Dataset(self.queries[index], self.trajectories[index], self.vehicle, acc)

    def targets(self) -> np.ndarray:
        """[N, 31, C]: the trajectories, then a(t) as a sixth column where the data has it (C = 5 or 6)."""
        if self.accelerations is None:
            return self.trajectories
        return np.concatenate([self.trajectories, self.accelerations[..., None]], axis=2)


def mirror_groups(queries: np.ndarray) -> np.ndarray:
    """[N] int: one id per query and its reflection (equal ids for a mirror pair present in the data).

    The canonical member has the first non-zero of (yf, thetaf, delta0) positive; queries are compared
    at 1e-6 resolution (the grid's values are exact multiples of much coarser steps).
    """
    q = np.asarray(queries, dtype=np.float64)
    fields = fields_of(q)
    odd = q[:, [fields.index(f) for f in _ODD_FIELDS]]  # the fields that change sign
    first = np.argmax(np.abs(odd) > 1e-9, axis=1)
    sign = np.sign(odd[np.arange(len(q)), first])
    sign[sign == 0] = 1.0
    canonical = np.round(np.where(query_mirror(fields) < 0, q * sign[:, None], q) * 1e6).astype(np.int64)
    return np.unique(canonical, axis=0, return_inverse=True)[1].reshape(-1)


def split(queries: np.ndarray, seed: int, test_fraction: float = 0.3, val_fraction: float = 0.1) -> Split:
    """Seeded split of mirror groups: ``test_fraction`` of the MPs for test, ``val_fraction`` of the rest for
    validation. A query and its reflection always land in the same part, so mirroring cannot leak test data."""
    if not 0.0 < test_fraction < 1.0 or not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"fractions must lie in (0, 1): test {test_fraction}, val {val_fraction}")
    groups = mirror_groups(queries)
    n_groups = int(groups.max()) + 1 if len(groups) else 0
    rank = np.empty(n_groups, dtype=np.int64)
    rank[np.random.default_rng(seed).permutation(n_groups)] = np.arange(n_groups)
    order = np.argsort(rank[groups], kind="stable")  # MPs in random group order, pairs adjacent
    n = len(order)
    # Cut at group boundaries so that no pair is split.
    cut_group = np.sort(rank[groups])
    n_test = int(np.searchsorted(cut_group, cut_group[min(round(test_fraction * n), n - 1)]))
    rest = n - n_test
    n_val = int(np.searchsorted(cut_group, cut_group[min(n_test + round(val_fraction * rest), n - 1)])) - n_test
    return Split(train=order[n_test + n_val :], val=order[n_test : n_test + n_val], test=order[:n_test])


def mirrored(data: Dataset) -> Dataset:
    """``data`` plus the reflections it lacks: MPs whose mirror partner is absent and that are not their own
    reflection (yf = delta0 = thetaf = 0)."""
    q = data.queries
    fields = data.fields
    groups = mirror_groups(q)
    alone = np.bincount(groups)[groups] == 1
    self_mirror = (np.abs(q[:, [fields.index(f) for f in _ODD_FIELDS]]) < 1e-9).all(axis=1)
    add = alone & ~self_mirror
    acc = data.accelerations
    return Dataset(
        np.concatenate([q, q[add] * query_mirror(fields)]),
        np.concatenate([data.trajectories, data.trajectories[add] * _STATE_MIRROR]),
        data.vehicle,
        None if acc is None else np.concatenate([acc, acc[add]]),  # a(t) is even under the reflection
    )


def extent(queries: np.ndarray) -> dict[str, list[float]]:
    """[min, max] of every query field."""
    return {f: [float(queries[:, i].min()), float(queries[:, i].max())] for i, f in enumerate(fields_of(queries))}


def dataset_info(path: Path) -> dict[str, Any]:
    """What the dataset directory says about itself: generator settings and, when written, the counts."""
    info: dict[str, Any] = {"dataset_dir": str(path), "vehicle": dataset_vehicle(Path(path)).as_dict()}
    for key, name in (("generator", SETTINGS_FILE), ("generation", MANIFEST_FILE)):
        try:
            raw = json.loads((Path(path) / name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if key == "generation":
            raw = {k: raw[k] for k in ("counts", "complete", "content_hash") if k in raw}
        info[key] = raw
    return info
