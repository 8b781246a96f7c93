"""Features from a published model: a new vehicle's model starts from the shipped model's RBF features.

A published MP-RBFN is a folded ONNX graph (``export.py``): its first Gemm holds ``A`` [5, K] and ``a`` [K] with
``d = q A + a = (Z ((q - mu) / sigma) - c) * eps``. Those are the features (latent map, centres, widths) in raw SI
query units, whatever statistics they were trained with. ``transplant_features`` writes them into a model whose
statistics were fitted to *this* data (mu', sigma'): with eps = 1, Z = (A * sigma')^T and c = -(a + mu' A) give the
same d for every query. Then the least-squares head is solved on the new data (``mp-rbfn train --init-from
models/mp-rbfn/3 --epochs 0``: one solve) or the features are trained further by Adam.

Why: at 2048 units most of what the model knows is the head; features fitted on one vehicle's OCP solutions cover
the query space of another (the same domain, a few per cent other limits), so a new vehicle costs one solve of the
head instead of hours of Adam epochs (docs/training.md, "A model for your own vehicle").
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mp_rbfn.kernel.contract import N_NODES
from mp_rbfn.training.learning.config import TrainingError
from mp_rbfn.training.learning.models import _STAT_ROWS, N_STATES, LatentRbfLayer, TrajectoryModel

FOLDED_INPUTS = ("A", "a")
A0_FIELD = 2  # a0's column in the a0 variant's queries (v0, delta0, a0, xf, yf, thetaf)
# Data of (nearly) one a0 would give the a0 row any size: below this spread [m/s^2] it is taken as this
A0_STD_FLOOR_M_S2 = 0.1


def is_published_graph(path: Path) -> bool:
    """A published version directory (model.onnx + manifest.json) or an .onnx file, rather than a model.pt."""
    return path.suffix == ".onnx" or (path.is_dir() and (path / "model.onnx").is_file())


def published_input_domain(path: Path) -> dict[str, Any] | None:
    """The ``input_domain`` of the published version at ``path`` (a version directory, or the .onnx file in one);
    None where there is no manifest beside the graph."""
    manifest = (path if path.is_dir() else path.parent) / "manifest.json"
    if not manifest.is_file():
        return None
    domain = json.loads(manifest.read_text()).get("input_domain")
    return domain if isinstance(domain, dict) else None


def folded_features(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(A [F, K], a [K]) float64 of a folded MP-RBFN graph (a version directory or its model.onnx)."""
    constants = folded_constants(path)
    return constants["A"], constants["a"]


def source_graph(path: Path) -> Path:
    """The graph file of ``--init-from``'s ``path``: a version directory's model.onnx, or the file itself."""
    return path / "model.onnx" if path.is_dir() else path


def folded_constants(path: Path) -> dict[str, np.ndarray]:
    """Every initializer of a folded MP-RBFN graph as float64 (``export.folded_weights``: A, a, W, G, c, ...)."""
    import onnx
    from onnx import numpy_helper

    try:
        graph = onnx.load_model_from_string(source_graph(path).read_bytes()).graph
    except Exception as exc:  # onnx raises DecodeError and its own errors, unexported: any means unreadable
        raise TrainingError(f"--init-from {path}: not a readable ONNX graph ({exc})") from None
    constants = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in graph.initializer}
    if not set(FOLDED_INPUTS) <= set(constants):
        raise TrainingError(f"--init-from {path}: not a folded MP-RBFN graph (no initializers A and a); give a "
                            "model.pt, or a version published with the folded graph")  # fmt: skip
    return constants


def with_a0_row(latent_a: np.ndarray, latent_b: np.ndarray, q: np.ndarray, scale: float, seed: int) -> np.ndarray:
    """A paper-variant graph's ``A`` [5, K] widened to the a0 variant's [6, K] (the a0 row third, SPEC field order).

    The paper's features know nothing of a0. Each latent unit gets a random a0 weight g_k ~ N(0, 1), scaled so that
    a0's spread over the data moves d_k by ``scale`` times the spread the five other fields give it: every unit then
    varies with a0 as much as ``scale`` says, in a direction of its own, and the least-squares head mixes them
    (``TrainConfig.a0_row_scale``, measured on the a0 data, docs/training.md). q: this data's queries [N, 6] float64.
    """
    five = np.delete(q, A0_FIELD, axis=1)  # [N, 5] in the graph's field order
    spread = (five @ latent_a + latent_b).std(axis=0)  # [K] std of d_k over the data
    a0_std = max(float(q[:, A0_FIELD].std()), A0_STD_FLOOR_M_S2)
    g = np.random.default_rng([seed, 25]).standard_normal(latent_a.shape[1])
    return np.insert(latent_a, A0_FIELD, scale * g * spread / a0_std, axis=0)


def transplant_features(
    model: TrajectoryModel, path: Path, q: torch.Tensor, seed: int = 0, a0_row_scale: float = 0.3
) -> bool:
    """Write the folded graph's features into ``model`` (statistics already fitted on this data's queries ``q``
    [N, F]) and recompute its feature mean; TrainingError when the widths differ. A paper-variant graph (five
    fields) starts an a0-variant model too: its features get an a0 row (``with_a0_row``). Returns whether they did."""
    latent_a, latent_b = folded_features(path)
    a0_row = latent_a.shape[0] == len(model.fields) - 1 and model.fields[A0_FIELD] == "a0"
    if a0_row:
        rows = q[:_STAT_ROWS].double().numpy()
        latent_a = with_a0_row(latent_a, latent_b, rows, a0_row_scale, seed)
    if latent_a.shape[0] != len(model.fields):
        raise TrainingError(f"--init-from {path}: a graph of {latent_a.shape[0]} query fields; this data has "
                            f"{len(model.fields)} ({', '.join(model.fields)})")  # fmt: skip
    features = model.features
    if not isinstance(features, LatentRbfLayer) or features.z.weight.shape[0] != latent_a.shape[1]:
        width = latent_a.shape[1]
        raise TrainingError(
            f"--init-from {path}: a folded graph of {width} latent units; the flags ask for "
            f"{model.config.as_dict()} (give --arch mp-rbfn --latent {width})"
        )
    mu, sigma = model.q_mean.double().numpy(), model.q_std.double().numpy()
    with torch.no_grad():
        features.z.weight.copy_(torch.from_numpy((latent_a * sigma[:, None]).T))
        features.centre.copy_(torch.from_numpy(-(latent_b + mu @ latent_a)))
        features.log_eps.zero_()
        scaled = (q[:_STAT_ROWS] - model.q_mean) / model.q_std
        model.phi_mean.copy_(features(scaled).mean(0))
    return a0_row


def keep_graph_head(model: TrajectoryModel, path: Path) -> None:
    """Overwrite the trajectory columns of ``model``'s head (features transplanted from the same graph) with the
    folded graph's own head, so that its trajectories are the graph's (float32 rounding aside) and only the columns
    the graph lacks, a(t), keep the head solved on this data: "a new version that is otherwise v3" (issue 25, item 4).

    The inverse of ``export.folded_weights``: W = H^T (s e), c = (b - H phi_mean) (s e) + m e per column with gain
    s e != 0; columns a boundary condition fixes (e = 0) have H = 0, b = 0. TrainingError unless the graph has the
    155 trajectory columns and this model adds the accelerations column."""
    graph = folded_constants(path)
    w, c = graph["W"], graph["c"]  # [K, 155], [155] in the graph's order (sample-major, STATE_ORDER)
    if w.shape != (model.head.in_features, N_NODES * N_STATES) or model.n_columns != N_STATES + 1:
        raise TrainingError(f"--keep-head: {path} has a head of {w.shape[1]} columns; it keeps a 155-column "
                            "(trajectories only) head and learns the accelerations beside it")  # fmt: skip
    with torch.no_grad():
        gain = (model.out_scale * model.envelope.reshape(-1)).double()  # [31 C] model order
        mean = (model.out_mean * model.envelope.reshape(-1)).double()
        cols = np.arange(N_NODES * model.n_columns).reshape(N_NODES, model.n_columns)[:, :N_STATES].reshape(-1)
        head_w, head_b = model.head.weight.double().clone(), model.head.bias.double().clone()
        g = gain[cols]
        live = g != 0
        w_t = torch.from_numpy(w.T.copy())  # [155, K]
        head_w[cols] = torch.where(live[:, None], w_t / torch.where(live, g, 1.0)[:, None], 0.0)
        bias = (torch.from_numpy(c) - mean[cols]) / torch.where(live, g, 1.0) + head_w[cols] @ model.phi_mean.double()
        head_b[cols] = torch.where(live, bias, 0.0)
        model.head.weight.copy_(head_w.float())
        model.head.bias.copy_(head_b.float())


def graph_gap(model: TrajectoryModel, path: Path, queries: np.ndarray) -> float:
    """Largest difference [SI units] of ``model``'s trajectories from the published graph's on ``queries``."""
    import onnxruntime as ort

    from mp_rbfn.kernel.contract import INPUT_NAME, OUTPUT_NAME

    session = ort.InferenceSession(source_graph(path).read_bytes(), providers=["CPUExecutionProvider"])
    q = np.ascontiguousarray(queries, dtype=np.float32)
    theirs = session.run([OUTPUT_NAME], {INPUT_NAME: q})[0]
    with torch.no_grad():
        mine = model(torch.from_numpy(q)).numpy()
    return float(np.abs(mine - theirs).max()) if len(q) else 0.0
