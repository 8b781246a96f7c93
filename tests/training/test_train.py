"""Training on a tiny real dataset: the loss falls, boundary conditions, resume, mirroring, the paper's models."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mp_rbfn.kernel.contract import TIME_GRID
from mp_rbfn.training.learning.data import Dataset, mirror_groups, mirrored, split
from mp_rbfn.training.learning.metrics import trajectory_errors
from mp_rbfn.training.learning.models import ModelConfig, TrajectoryModel
from mp_rbfn.training.learning.train import (
    TrainConfig,
    Trainer,
    TrainingError,
    TrainResult,
    predict,
    resolve_device,
)
from mp_rbfn.training.ocp import JerkOptimalOcp

from .conftest import SMALL_MODEL


def test_paper_style_adam_lowers_the_loss(tiny_dataset: Dataset, tmp_path: Path) -> None:
    config = TrainConfig(model=SMALL_MODEL, head="adam", epochs=5, batch_size=64, lr_schedule="constant")
    history = Trainer(tiny_dataset, config, tmp_path).run().history
    assert history[-1]["train_loss"] < history[1]["train_loss"]
    assert history[-1]["val_loss"] < 0.5 * history[0]["val_loss"]  # history[0]: the untrained model


def test_hybrid_training_beats_the_interpolation_guess(trained_run: TrainResult, tiny_dataset: Dataset) -> None:
    history = trained_run.history
    assert history[-1]["val_loss"] <= history[0]["val_loss"]  # Adam steps never end worse than the first solve
    parts = split(tiny_dataset.queries, seed=0)
    test = tiny_dataset.subset(parts.test)
    guess = TrajectoryModel(ModelConfig(boundary="interp", latent=8)).guess(torch.tensor(test.queries)).numpy()[..., :5]
    guess_error = trajectory_errors(guess, test.trajectories, test.queries)["position_m"]
    assert trained_run.metrics["position_m"] < 0.2 * guess_error
    assert (trained_run.run_dir / "training_curve.png").stat().st_size > 10_000


def _boundary_errors(queries: np.ndarray, traj: np.ndarray) -> dict[str, float]:
    """Largest violation of each boundary condition (SPEC) over a batch."""
    v0, d0, xf, yf, thf = queries.T
    start, end = traj[:, 0], traj[:, -1]
    return {
        "x(0)": np.abs(start[:, 0]).max(), "y(0)": np.abs(start[:, 1]).max(), "v(0)": np.abs(start[:, 2] - v0).max(),
        "delta(0)": np.abs(start[:, 3] - d0).max(), "theta(0)": np.abs(start[:, 4]).max(),
        "x(T)": np.abs(end[:, 0] - xf).max(), "y(T)": np.abs(end[:, 1] - yf).max(),
        "delta(T)": np.abs(end[:, 3]).max(), "theta(T)": np.abs(end[:, 4] - thf).max(),
    }  # fmt: skip


def test_exact_variant_meets_the_boundary_conditions_for_any_weights(trained_run: TrainResult) -> None:
    rng = np.random.default_rng(1)
    queries = np.stack(
        [rng.uniform(0, 28, 500), rng.uniform(-1, 1, 500), rng.uniform(0, 80, 500), rng.uniform(-30, 30, 500),
         rng.uniform(-1.6, 1.6, 500)], axis=1,
    ).astype(np.float32)  # fmt: skip
    scrambled = TrajectoryModel(SMALL_MODEL)
    with torch.no_grad():
        for p in scrambled.parameters():
            p.normal_(std=3.0)
    for model in (trained_run.model, scrambled):
        errors = _boundary_errors(queries, predict(model, queries))
        # float32 of the query itself is the only rounding: the fixed samples are copies or products with 0/1.
        assert max(errors.values()) <= 1e-5, errors


def test_plain_variant_does_not_meet_them_by_construction(tiny_dataset: Dataset) -> None:
    model = TrajectoryModel(ModelConfig(boundary="none", latent=16))
    model.fit_statistics(torch.tensor(tiny_dataset.queries, dtype=torch.float32),
                         torch.tensor(tiny_dataset.targets(), dtype=torch.float32))  # fmt: skip
    errors = _boundary_errors(tiny_dataset.queries[:50], predict(model, tiny_dataset.queries[:50]))
    assert errors["x(T)"] > 1e-2  # the test above could fail


@pytest.mark.parametrize(
    ("config", "parameters"),
    [
        (ModelConfig("mp-rbfn", "interp", "gaussian", accelerations=False), 166_043),  # paper: 165k
        (ModelConfig("mp-rbfn", "none", "inverse_quadratic", accelerations=False), 166_043),
        (ModelConfig("mp-rbfn", "exact", "inverse_multiquadric", accelerations=False), 166_043),
        (ModelConfig("rbfn", "none", "gaussian", accelerations=False), 165_019),  # paper: 165k
        (ModelConfig("mlp-tanh", "none", accelerations=False), 165_019),  # paper: 164k
        (ModelConfig("mlp-sigmoid", "none", accelerations=False), 165_019),
    ],
)
def test_every_model_of_the_paper_trains(
    config: ModelConfig, parameters: int, tiny_dataset: Dataset, tmp_path: Path
) -> None:
    assert TrajectoryModel(config).n_parameters() == parameters
    small = ModelConfig(config.architecture, config.boundary, config.kernel, latent=32)
    result = Trainer(tiny_dataset, TrainConfig(model=small, epochs=1, batch_size=256), tmp_path).run()
    assert np.isfinite(result.metrics["position_m"]) and result.metrics["n"] == len(split(tiny_dataset.queries, 0).test)


def test_an_interrupted_run_resumes_to_the_same_model(tiny_dataset: Dataset, tmp_path: Path) -> None:
    config = TrainConfig(model=SMALL_MODEL, epochs=3, batch_size=128)
    whole = Trainer(tiny_dataset, config, tmp_path / "whole").run()

    def stop_after_first(epoch: int, epochs: int, figures: dict[str, float]) -> None:
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Trainer(tiny_dataset, config, tmp_path / "split").run(progress=stop_after_first)
    resumed_trainer = Trainer(tiny_dataset, config, tmp_path / "split")
    assert resumed_trainer.try_resume() and resumed_trainer.epoch == 1
    resumed = Trainer(tiny_dataset, config, tmp_path / "split").run()
    assert len(resumed.history) == len(whole.history) == 4
    for key, value in whole.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=0, atol=1e-6)


def test_a_run_directory_of_other_settings_is_refused(trained_run: TrainResult, tiny_dataset: Dataset) -> None:
    other = TrainConfig(model=SMALL_MODEL, epochs=5, batch_size=128)
    with pytest.raises(TrainingError, match="other settings or data"):
        Trainer(tiny_dataset, other, trained_run.run_dir).run()


def test_a_corrupt_checkpoint_is_refused(tiny_dataset: Dataset, tmp_path: Path) -> None:
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(TrainingError, match="unreadable"):
        Trainer(tiny_dataset, TrainConfig(model=SMALL_MODEL, epochs=1), tmp_path).run()


def test_the_reflection_of_an_ocp_solution_solves_the_reflected_query(tiny_dataset: Dataset) -> None:
    ocp = JerkOptimalOcp()
    rows = np.nonzero((tiny_dataset.queries[:, 1] != 0) & (tiny_dataset.queries[:, 3] != 0))[0][:4]
    reflected = mirrored(tiny_dataset.subset(rows))
    assert len(reflected) == 2 * len(rows)
    for q, traj in zip(reflected.queries[len(rows) :], reflected.trajectories[len(rows) :], strict=True):
        solution = ocp.solve(q)
        assert solution.feasible
        np.testing.assert_allclose(solution.trajectory(), traj, atol=2e-4)


def test_the_split_keeps_mirror_pairs_together(tiny_dataset: Dataset) -> None:
    q = tiny_dataset.queries
    groups = mirror_groups(q)
    assert groups.max() + 1 < len(q)  # the tiny grid holds pairs (delta0 = 0, yf = +-k)
    parts = split(q, seed=0)
    assert sorted(np.concatenate([parts.train, parts.val, parts.test]).tolist()) == list(range(len(q)))
    assert not set(groups[parts.test]) & set(groups[parts.train]) and not set(groups[parts.val]) & set(
        groups[parts.train]
    )
    assert abs(len(parts.test) - 0.3 * len(q)) <= 2
    assert len(TIME_GRID) == tiny_dataset.trajectories.shape[1]


# --- --device (CPU only here; a GPU run is the same code with tensors on cuda) ----------------------------------
def test_device_resolution_without_cuda(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(TrainingError, match="CUDA is not available"):
        resolve_device("cuda")
    with pytest.raises(TrainingError, match="device must be"):
        TrainConfig(model=SMALL_MODEL, device="tpu").validate()  # type: ignore[arg-type]


def test_device_is_not_part_of_the_run_identity(tiny_dataset: Dataset, tmp_path: Path) -> None:
    # a run started on one device resumes on another ("auto" is the CPU here) to the same model, kept on the CPU
    config = TrainConfig(model=SMALL_MODEL, epochs=2, batch_size=128)
    whole = Trainer(tiny_dataset, config, tmp_path / "whole").run()

    def stop_after_first(epoch: int, epochs: int, figures: dict[str, float]) -> None:
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        Trainer(tiny_dataset, config, tmp_path / "split").run(progress=stop_after_first)
    moved = dataclasses.replace(config, device="auto")
    resumed = Trainer(tiny_dataset, moved, tmp_path / "split").run()
    for key, value in whole.model.state_dict().items():
        torch.testing.assert_close(resumed.model.state_dict()[key], value, rtol=0, atol=1e-6)
    assert all(p.device.type == "cpu" for p in resumed.model.parameters())
    saved = torch.load(tmp_path / "split" / "model.pt", weights_only=True)
    assert all(v.device.type == "cpu" for v in saved["state"].values())
    metrics = json.loads((tmp_path / "split" / "metrics.json").read_text())
    assert metrics["device"] == "cpu" and metrics["config"]["device"] == "auto"


def test_train_cli_device_cuda_without_cuda_exits_2(
    tiny_dataset_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from mp_rbfn.cli import main

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    argv = ["train", "--data", str(tiny_dataset_dir), "--out", str(tmp_path / "run"), "--epochs", "1",
            "--latent", "8", "--threads", "1", "--no-progress"]  # fmt: skip
    assert main([*argv, "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert "--device cuda: CUDA is not available" in err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert main([*argv, "--device", "cpu"]) == 0
    assert (tmp_path / "run" / "model.pt").exists()


def _features(model: TrajectoryModel) -> dict[str, torch.Tensor]:
    return {k: v for k, v in model.state_dict().items() if not k.startswith("head.") and k != "phi_mean"}


def test_init_from_keeps_the_features_and_solves_the_head_again(
    trained_run: TrainResult, tiny_dataset: Dataset, tmp_path: Path
) -> None:
    source = trained_run.run_dir / "model.pt"
    again = TrainConfig(model=SMALL_MODEL, epochs=0, batch_size=128, lstsq_rows=0, init_from=str(source))
    result = Trainer(tiny_dataset, again, tmp_path).run()
    for key, value in _features(trained_run.model).items():
        torch.testing.assert_close(result.model.state_dict()[key], value, rtol=0, atol=0)
    # The same features, data and ridge: the least-squares head is the source's, so is its validation loss.
    best = min(h["val_loss"] for h in trained_run.history)
    assert result.history[0]["val_loss"] == pytest.approx(best, rel=1e-3)
    assert json.loads((tmp_path / "metrics.json").read_text())["data"]["init_from"]["path"] == str(source)
    other_ridge = dataclasses.replace(again, ridge=1e-1)
    changed = Trainer(tiny_dataset, other_ridge, tmp_path / "ridge").run().model
    assert not torch.equal(changed.head.weight, result.model.head.weight)


def test_init_from_refuses_another_architecture_and_epochs_0_needs_it(
    trained_run: TrainResult, tiny_dataset: Dataset, tmp_path: Path
) -> None:
    wider = dataclasses.replace(SMALL_MODEL, latent=SMALL_MODEL.latent + 1)
    source = str(trained_run.run_dir / "model.pt")
    with pytest.raises(TrainingError, match="keeps the architecture"):
        Trainer(tiny_dataset, TrainConfig(model=wider, epochs=0, init_from=source), tmp_path)
    with pytest.raises(TrainingError, match="0 only re-solves the head of --init-from"):
        Trainer(tiny_dataset, TrainConfig(model=SMALL_MODEL, epochs=0), tmp_path)
