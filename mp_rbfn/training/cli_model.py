"""``mp-rbfn train`` and ``mp-rbfn publish``: argument parsing and reporting; the work is in train/publish."""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any

from mp_rbfn.flags import add_flags, from_args
from mp_rbfn.kernel.contract import REPO_MODELS_DIR
from mp_rbfn.service.registry import DEFAULT_MODEL_NAME

OFFGRID_FIXTURE = Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "offgrid.npz"

TRAIN_HELP = """\
Train MP-RBFN (or one of the paper's comparison models) on a generated dataset.

The dataset is split 70/30 into train and test with --seed; a validation part of the training
split (--val-fraction) picks the best epoch, the test split is only used once, at the end.
The training split is doubled with its mirror images (y -> -y) unless --no-mirror.

--head lstsq (default): the output layer is solved by least squares after every epoch and Adam
trains the hidden layers; --head adam: Adam on all parameters, as in the paper.

OUT holds checkpoint.pt (after every epoch; run the same command again to resume), model.pt
(the best epoch), history.json, metrics.json (test split) and training_curve.png.

examples:
  mp-rbfn train --data data/default --out runs/mp-rbfn-exact
  mp-rbfn train --data data/default --out runs/mlp-tanh --arch mlp-tanh --boundary none --head adam
"""

PUBLISH_HELP = """\
Export a trained run to ONNX, check it against PyTorch on 10 000 random in-domain queries (the
states: max abs difference <= 1e-4, or 1.5x PyTorch's own float32 difference where that is larger;
the accelerations output: the same with 1e-3 m/s^2), and publish it as the next version
MODELS_DIR/NAME/<n>/ with model.onnx and manifest.json. A --keep-head run is published as the graph
it kept (found by its path and sha256) with its a(t) beside it: that version's trajectories bit for
bit (where that graph is gone or changed, the run's own model, with a warning). Publishing is atomic
and never overwrites a version, and never changes the model's default: mp-rbfn promote NAME VERSION
does (docs/spec.md, "Version policy").
"""


EVALUATE_HELP = """\
Train (or reuse, runs resume) every model of the paper's comparison with the same settings on the
same seeded split, score them and the analytic quintic-polynomial MPs on the held-out test split,
time all methods at 50 / 3 500 / 13 000 trajectories, and write a report with the paper's figures
beside ours (Tables I-IV) and a Fig. 1-like plot.

examples:
  mp-rbfn evaluate --data data/full                 # the published figures (docs/results.md)
  mp-rbfn evaluate --quick --out-md /tmp/r.md       # a smoke run on a tiny generated dataset
"""


def register(sub: Any) -> None:
    train = sub.add_parser(
        "train", help="train MP-RBFN on a dataset", description=TRAIN_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    train.add_argument("--data", type=Path, required=True, help="a dataset directory (mp-rbfn generate --out)")
    train.add_argument("--out", type=Path, required=True, help="the run directory")
    from mp_rbfn.training.learning.config import TrainConfig  # no torch: the parser is built on every install

    add_flags(train.add_argument_group("training settings (TrainConfig)"), TrainConfig)
    train.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(handler=run_train)

    pub = sub.add_parser(
        "publish", help="export a trained run to ONNX and publish it as a new model version",
        description=PUBLISH_HELP, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    pub.add_argument("run", type=Path, help="a run directory of mp-rbfn train")
    pub.add_argument(
        "--models-dir", type=Path, default=REPO_MODELS_DIR, help=f"the registry (default: {REPO_MODELS_DIR})"
    )
    pub.add_argument("--name", default=None, help=f"model name (default: {DEFAULT_MODEL_NAME} for the paper vehicle, "
                     f"{DEFAULT_MODEL_NAME}-<profile> for another: the run's data says which)")  # fmt: skip
    pub.add_argument(
        "--feasibility", metavar="NAME[:VERSION]", default=None,
        help="pin the classifier serving this version's p_feasible (default: none pinned, the server's "
        "--feasibility-model default serves, mp-rbfn-feasibility)",
    )  # fmt: skip
    pub.add_argument(
        "--head-rank", type=int, default=None, metavar="R",
        help="publish the fast variant: the head as a rank-R factorisation (48: ~0.5x the time at 13 000 "
        "queries, +0.001 m; docs/benchmarks.md, 'A fast variant'); refused above 0.01 m added position error",
    )  # fmt: skip
    pub.set_defaults(handler=run_publish)

    ev = sub.add_parser(
        "evaluate", help="reproduce the paper's Tables I-IV and Fig. 1 on our data", description=EVALUATE_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ev.add_argument("--data", type=Path, help="a dataset directory (default with --quick: a tiny generated one)")
    ev.add_argument("--quick", action="store_true", help="tiny dataset, 1 epoch, small models: a smoke run (CI)")
    ev.add_argument("--runs-dir", type=Path, default=Path("runs/eval"), help="one run per model (default: %(default)s)")
    ev.add_argument("--out-md", type=Path, default=None,
                    help="the report (default: docs/results.md; --quick: RUNS_DIR/quick/results.md)")  # fmt: skip
    ev.add_argument("--img-dir", type=Path, default=None, help="figures (default: <out-md dir>/img)")
    ev.add_argument("--epochs", type=int, default=None, help="epochs per model (default: 60; quick: 1)")
    ev.add_argument("--latent", type=int, default=None, help="latent / hidden units (default: 1024; quick: 32)")
    ev.add_argument("--batch-size", type=int, default=256, help="minibatch size (default: 256)")
    ev.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    ev.set_defaults(handler=run_evaluate)
    _register_offgrid(sub)


OFFGRID_HELP = """\
Score published model versions on the off-grid test set: OCP solutions of queries drawn at random
over the continuous domain (any v0, any delta0 inside the lateral-acceleration limit, end poses off the
lattice), independent of the training generator. Runs each version through onnxruntime as the server
does; reports the mean position error by v0 band, straight vs steered starts, mean / p95 / p99 / max,
velocity and heading errors, and the share the model calls in-domain; plots error against v0.

examples:
  mp-rbfn offgrid --versions 1 2                                # print the tables
  mp-rbfn offgrid --versions 1 2 --out-md docs/offgrid.md --plot docs/img/offgrid_error_vs_v0.png
"""

TESTSET_HELP = """\
Build an off-grid test set: draw --candidates queries over the continuous domain
(mp_rbfn/training/dataset/offgrid.py says how), skip those that fail a sound necessary condition, solve
the rest cold with the OCP and write the feasible solutions and the infeasible queries to an .npz.
The repository's copies are tests/fixtures/offgrid.npz (paper, 6 500 candidates, seed 0) and
tests/fixtures/offgrid-ford-escort.npz (--vehicle ford-escort, 6 500 candidates, seed 1) and
tests/fixtures/offgrid-a0.npz (--variant a0, 6 500 candidates, seed 3).
"""


def _register_offgrid(sub: Any) -> None:
    off = sub.add_parser(
        "offgrid", help="score published models on the off-grid test set", description=OFFGRID_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    off.add_argument("--models-dir", type=Path, default=REPO_MODELS_DIR, help="the registry (default: the repo's)")
    off.add_argument("--name", default=DEFAULT_MODEL_NAME, help=f"model name (default: {DEFAULT_MODEL_NAME})")
    off.add_argument("--versions", type=int, nargs="+", required=True, help="the versions to score, side by side")
    off.add_argument("--testset", type=Path, default=OFFGRID_FIXTURE, help="the test set (default: the fixture)")
    off.add_argument("--out-md", type=Path, default=None, help="also write the tables (and a .json) here")
    off.add_argument("--plot", type=Path, default=None, help="write the error-against-v0 plot here (.png)")
    off.set_defaults(handler=run_offgrid)

    ts = sub.add_parser(
        "testset", help="build an off-grid test set (OCP solves)", description=TESTSET_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    ts.add_argument("--out", type=Path, required=True, help="the .npz to write")
    ts.add_argument(
        "--add-accelerations", action="store_true",
        help="instead of drawing: solve the feasible queries of the existing --out again and add the OCP's a(t) "
        "(test sets from before they kept it), checking that the trajectories are the stored ones",
    )  # fmt: skip
    ts.add_argument("--candidates", type=int, default=6500, help="queries to draw (default: %(default)s)")
    ts.add_argument("--seed", type=int, default=0, help="seed of the draw (default: %(default)s)")
    ts.add_argument("--workers", type=int, default=1, help="solver processes (default: %(default)s)")
    ts.add_argument(
        "--variant", choices=("free-a0", "a0"), default="free-a0",
        help="the OCP: free-a0 (the paper's, a(0) free) or a0 (a(0) = a0 fixed; queries (v0, delta0, a0, xf, yf, "
        "thetaf), a0 drawn over what the g-g ellipse admits at t = 0) (default: %(default)s)",
    )  # fmt: skip
    from mp_rbfn.training.cli import add_vehicle_arg

    add_vehicle_arg(ts)
    ts.set_defaults(handler=run_testset)


def run_offgrid(args: argparse.Namespace) -> int:
    import shlex
    import sys
    import time

    from mp_rbfn.kernel.atomic import atomic_write_bytes
    from mp_rbfn.training.dataset.offgrid import load_testset
    from mp_rbfn.training.paper.offgrid import evaluate_version, plot_error_vs_speed, report_markdown, to_json

    testset = load_testset(args.testset)
    reports = [evaluate_version(args.models_dir, args.name, v, testset) for v in args.versions]
    command = "mp-rbfn " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    text = report_markdown(reports, testset, command, time.strftime("%Y-%m-%d"))
    print(text)
    if args.out_md is not None:
        atomic_write_bytes(args.out_md, text.encode())
        atomic_write_bytes(args.out_md.with_suffix(".json"), to_json(reports).encode())
    if args.plot is not None:
        plot_error_vs_speed(reports, testset["queries"], args.plot)
        print(f"plot: {args.plot}")
    return 0


def _add_accelerations(path: Path, workers: int) -> int:
    from tqdm import tqdm

    from mp_rbfn.training.dataset.offgrid import load_testset, with_accelerations, write_testset
    from mp_rbfn.training.learning.config import TrainingError

    try:
        testset = load_testset(path)
    except OSError as exc:
        raise TrainingError(f"--add-accelerations: cannot read {path} ({exc})") from None
    if "accelerations" in testset:
        print(f"{path} already holds accelerations")
        return 0
    with tqdm(total=len(testset["queries"]), unit="query", desc="re-solve", mininterval=5) as bar:
        try:
            arrays, gap = with_accelerations(testset, workers=workers, progress=bar.update)
        except ValueError as exc:
            raise TrainingError(f"{path}: {exc}") from None
    write_testset(path, arrays)
    print(f"{path}: a(t) of {len(arrays['queries'])} feasible queries added; the re-solved trajectories are within "
          f"{gap:.1e} of the stored ones")  # fmt: skip
    return 0


def run_testset(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from mp_rbfn.training.cli import resolve_vehicle
    from mp_rbfn.training.dataset.offgrid import build_testset, write_testset

    if args.candidates < 1 or args.workers < 1:
        from mp_rbfn.training.learning.config import TrainingError  # no torch for a bad flag

        raise TrainingError("--candidates and --workers must be >= 1")
    if args.add_accelerations:
        return _add_accelerations(args.out, args.workers)
    vehicle = resolve_vehicle(args.vehicle)
    with tqdm(total=args.candidates, unit="query", desc="testset", mininterval=5) as bar:
        arrays = build_testset(
            args.candidates, seed=args.seed, workers=args.workers, progress=bar.update, vehicle=vehicle,
            variant=args.variant,
        )  # fmt: skip
    write_testset(args.out, arrays)
    print(f"{args.out}: {len(arrays['queries'])} feasible, {len(arrays['infeasible_queries'])} infeasible, "
          f"{len(arrays['screened_queries'])} screened out")  # fmt: skip
    return 0


def train_config(args: argparse.Namespace) -> Any:
    from mp_rbfn.training.learning.train import TrainConfig

    return from_args(TrainConfig, args)


def run_train(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from mp_rbfn.training.learning.data import Dataset, dataset_info
    from mp_rbfn.training.learning.metrics import PAPER_TARGETS
    from mp_rbfn.training.learning.train import Trainer, TrainingError

    if args.threads < 1:
        raise TrainingError(f"--threads must be >= 1, got {args.threads}")
    config = train_config(args)
    try:
        config.validate()
    except ValueError as exc:
        raise TrainingError(str(exc)) from None
    torch.set_num_threads(args.threads)
    data = Dataset.load(args.data)
    # The OCP variant (and with it the query fields) is the data's, not a flag.
    config = dataclasses.replace(config, model=dataclasses.replace(config.model, variant=data.variant))
    trainer = Trainer(data, config, args.out, data_info=dataset_info(args.data))
    print(
        f"{config.model.label}: {trainer.model.n_parameters()} parameters; {len(data)} MPs -> "
        f"train {len(trainer.train)} (with mirrored), validation {len(trainer.val)}, test {len(trainer.test)}"
    )
    bar = tqdm(total=config.epochs, unit="epoch", desc="train", disable=True if args.no_progress else None)

    def progress(epoch: int, epochs: int, figures: dict[str, float]) -> None:
        if bar.disable and not args.no_progress:  # not a terminal (a log file): one line per epoch
            line = f"epoch {epoch}/{epochs}: loss {figures['train_loss']:.5f} val {figures['val_loss']:.5f} "
            print(line + f"val position {figures['val_position_m']:.4f} m ({figures['seconds']:.1f} s)", flush=True)
        bar.n = epoch
        bar.set_postfix(loss=f"{figures['train_loss']:.4f}", val=f"{figures['val_loss']:.4f}",
                        pos_m=f"{figures['val_position_m']:.3f}")  # fmt: skip
        bar.refresh()

    result = trainer.run(progress=progress)
    bar.close()
    m = result.metrics
    print(f"best epoch {m['best_epoch']} of {config.epochs}; {result.train_time_s:.0f} s training")
    print(f"test split ({m['n']} MPs)      ours     paper target")
    for key, target in PAPER_TARGETS.items():
        flag = "ok" if m[key] <= target else "MISSED"
        print(f"  {key:<22} {m[key]:8.4f}  {target:8.2f}  {flag}")
    print(f"wrote {args.out}/ (model.pt, metrics.json, history.json, training_curve.png)")
    return 0


def run_publish(args: argparse.Namespace) -> int:
    from mp_rbfn.training.learning.publish import publish_run

    pin = None
    if args.feasibility:
        name, _, version = args.feasibility.partition(":")
        if version and not version.isdigit():
            from mp_rbfn.training.learning.train import TrainingError

            raise TrainingError(f"--feasibility NAME[:VERSION], got {args.feasibility!r}")
        pin = (name, int(version) if version else None)
    if args.head_rank is not None and args.head_rank < 1:
        from mp_rbfn.training.learning.train import TrainingError

        raise TrainingError(f"--head-rank must be >= 1, got {args.head_rank}")
    published = publish_run(args.run, args.models_dir, args.name, feasibility=pin, head_rank=args.head_rank)
    parity = published.manifest["metrics"]["onnx_parity_max_abs"]
    print(f"published {published.name} version {published.version} at {published.path} (ONNX parity {parity:.1e}); "
          f"not the default until: mp-rbfn promote {published.name} {published.version}")  # fmt: skip
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    import shlex
    import sys

    import torch

    from mp_rbfn.training.learning.data import Dataset
    from mp_rbfn.training.learning.models import ModelConfig
    from mp_rbfn.training.learning.train import TrainConfig, TrainingError
    from mp_rbfn.training.paper.evaluate import EvalSettings, evaluate, plot_fan, report

    if args.data is None and not args.quick:
        raise TrainingError("give --data DIR (or --quick for a smoke run on a tiny generated dataset)")
    if args.out_md is None:  # a smoke run never overwrites the published report
        args.out_md = args.runs_dir / "quick" / "results.md" if args.quick else Path("docs/results.md")
    torch.set_num_threads(args.threads)
    epochs = args.epochs or (1 if args.quick else 60)
    latent = args.latent or (32 if args.quick else 1024)
    data_dir = args.data or _quick_dataset(args.runs_dir / "quick-data")
    model = ModelConfig(latent=latent, accelerations=False)  # the paper's models: trajectories only
    train = TrainConfig(model=model, epochs=epochs, batch_size=args.batch_size)
    train.validate()
    settings = EvalSettings(train=train, quick=args.quick, timing_repeats=3 if args.quick else 30,
                            ocp_solves=10 if args.quick else None)  # fmt: skip
    data = Dataset.load(data_dir)
    results = evaluate(data, settings, args.runs_dir)
    img_dir = args.img_dir or args.out_md.parent / "img"
    fan = img_dir / "fan_analytic_vs_mprbfn.png"
    from mp_rbfn.training.learning.train import load_model

    plot_fan(data, load_model(args.runs_dir / "mp-rbfn-gaussian" / "model.pt"), fan)
    import os as _os

    rel = _os.path.relpath(fan, args.out_md.parent)
    command = "mp-rbfn " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    args.out_md.parent.mkdir(parents=True, exist_ok=True)
    args.out_md.write_text(report(results, command, {"fan": rel}))
    from mp_rbfn.kernel.atomic import atomic_write_json

    atomic_write_json(args.out_md.with_suffix(".json"), results)
    print(f"wrote {args.out_md} and {args.out_md.with_suffix('.json')}; figure {fan}")
    return 0


def _quick_dataset(out: Path) -> Path:
    from mp_rbfn.training.dataset.generate import GeneratorSettings, generate

    tiny = GeneratorSettings(v0_range=(9.0, 10.0), delta0_range=(0.0, 0.1), thetaf_range=(-0.8, 0.8))
    generate(out, tiny, workers=min(2, os.cpu_count() or 1))
    return out
