"""``mp-rbfn train-feasibility`` and ``mp-rbfn publish-feasibility``: the classifier behind ``p_feasible``."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

from mp_rbfn.kernel.contract import REPO_MODELS_DIR

OFFGRID_FIXTURE = Path(__file__).resolve().parents[3] / "tests" / "fixtures" / "offgrid.npz"

TRAIN_HELP = """\
Train the OCP-feasibility classifier (p_feasible) on a generated dataset's feasible and infeasible
queries (mp_rbfn/training/learning/feasibility_labels.py says which, and how negatives away from the
flood fill's boundary are labelled), calibrate its threshold on held-out tasks (--target-acceptance of
their feasible queries accepted), export it to ONNX and write OUT/feasibility.onnx and OUT/feasibility.json
(threshold, validation rates and, with --testset, the rates on an off-grid test set it never saw).

examples:
  mp-rbfn train-feasibility --data data/continuous --out runs/feasibility --testset tests/fixtures/offgrid.npz
  mp-rbfn testset --out data/calibration.npz --candidates 8000 --seed 2   # an off-grid draw, not the test set's
  mp-rbfn calibrate-feasibility runs/feasibility --calibration data/calibration.npz \
      --testset tests/fixtures/offgrid.npz               # the threshold from the planners' distribution
  mp-rbfn publish-feasibility runs/feasibility           # -> models/mp-rbfn-feasibility/<next>/
  mp-rbfn promote mp-rbfn-feasibility <next>              # the server's p_feasible switches to it
"""

PUBLISH_HELP = """\
Publish a trained classifier as the next version of its own model (default mp-rbfn-feasibility): every
trajectory version whose manifest pins no classifier gets p_feasible from that model's default version
(serve --feasibility-model). Publishing never changes the default; mp-rbfn promote does (a registry
where nothing was ever promoted serves the newest).
"""


def register(sub: Any) -> None:
    train = sub.add_parser(
        "train-feasibility", help="train the OCP-feasibility classifier behind p_feasible", description=TRAIN_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    train.add_argument("--data", type=Path, required=True, help="a dataset directory (mp-rbfn generate --out)")
    train.add_argument("--out", type=Path, required=True, help="the classifier directory to write")
    train.add_argument("--testset", type=Path, default=None, help="also measure on this off-grid test set (.npz)")
    train.add_argument("--epochs", type=int, default=30, help="epochs (default: %(default)s)")
    train.add_argument("--hidden", type=int, default=64, help="units per hidden layer (default: %(default)s)")
    train.add_argument("--layers", type=int, default=3, help="hidden layers (default: %(default)s)")
    train.add_argument("--batch-size", type=int, default=8192, help="minibatch size (default: %(default)s)")
    train.add_argument("--lr", type=float, default=5e-3, help="peak learning rate (default: %(default)s)")
    train.add_argument("--target-acceptance", type=float, default=0.99,
                       help="share of held-out feasible queries the threshold accepts (%(default)s)")  # fmt: skip
    train.add_argument("--synthetic-per-task", type=int, default=1500,
                       help="queries drawn per task beyond the flood fill's boundary (%(default)s)")  # fmt: skip
    train.add_argument("--screened-draws", type=int, default=200_000,
                       help="off-grid draws screened for certainly infeasible queries (%(default)s)")  # fmt: skip
    train.add_argument("--seed", type=int, default=0, help="seed (default: %(default)s)")
    train.add_argument("--threads", type=int, default=os.cpu_count() or 1, help="torch threads (default: all cores)")
    train.set_defaults(handler=run_train)

    cal = sub.add_parser(
        "calibrate-feasibility", help="set a trained classifier's threshold from an off-grid calibration set",
        description="Set the served threshold of a trained classifier to the largest that accepts "
        "--target-acceptance of the feasible queries of CALIBRATION (an off-grid set of mp-rbfn testset with a "
        "seed other than the test set's), and re-measure its rates.",
    )  # fmt: skip
    cal.add_argument("classifier", type=Path, help="a directory of mp-rbfn train-feasibility")
    cal.add_argument("--calibration", type=Path, nargs="+", required=True,
                     help="off-grid sets (mp-rbfn testset --seed S, S not the test set's)")  # fmt: skip
    cal.add_argument("--target-acceptance", type=float, default=0.995, help="(%(default)s)")
    cal.add_argument("--testset", type=Path, default=None, help="also measure on this test set")
    cal.set_defaults(handler=run_calibrate)

    pub = sub.add_parser(
        "publish-feasibility", help="publish a trained classifier as a model version", description=PUBLISH_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    pub.add_argument("classifier", type=Path, help="a directory of mp-rbfn train-feasibility")
    pub.add_argument("--models-dir", type=Path, default=REPO_MODELS_DIR, help="the registry (default: models/)")
    pub.add_argument(
        "--name",
        default=None,
        help="model name (default: mp-rbfn-feasibility for the paper vehicle, "
        "mp-rbfn-<profile>-feasibility for another)",
    )
    pub.set_defaults(handler=run_publish)


def run_train(args: argparse.Namespace) -> int:
    import torch

    from mp_rbfn.training.learning.feasibility import ClassifierConfig, FeasibilityError
    from mp_rbfn.training.learning.feasibility_artifact import train_and_write

    if args.threads < 1 or args.epochs < 1:
        raise FeasibilityError("--threads and --epochs must be >= 1")
    torch.set_num_threads(args.threads)
    config = ClassifierConfig(
        hidden=args.hidden, layers=args.layers, epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
        target_acceptance=args.target_acceptance, synthetic_per_task=args.synthetic_per_task,
        screened_draws=args.screened_draws, seed=args.seed,
    )  # fmt: skip

    def progress(epoch: int, epochs: int, figures: dict[str, float]) -> None:
        # One line per epoch, terminal or log file alike.
        print(f"epoch {epoch}/{epochs}: loss {figures['loss']:.4f}; held-out tasks at the calibrated threshold: "
              f"{figures['val_accepted']:.2%} feasible accepted, {figures['val_rejected']:.2%} infeasible rejected",
              flush=True)  # fmt: skip

    manifest = train_and_write(args.data, args.out, config, args.testset, progress)
    metrics = manifest["metrics"]
    val = metrics["validation"]
    print(f"threshold {metrics['threshold']:.4f}; held-out tasks: {val['feasible_accepted']:.2%} of feasible "
          f"accepted, {val['infeasible_rejected']:.2%} of infeasible rejected")  # fmt: skip
    if metrics.get("test"):
        t = metrics["test"]
        print(f"test set {t['testset']}: {t['feasible_accepted']:.2%} of {t['n_feasible']} feasible accepted, "
              f"{t['infeasible_rejected']:.2%} of {t['n_infeasible']} infeasible rejected")  # fmt: skip
    print(f"wrote {args.out}/ (feasibility.onnx, feasibility.json)", file=sys.stderr)
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    from mp_rbfn.training.learning.feasibility_artifact import recalibrate

    metrics = recalibrate(args.classifier, args.calibration, args.target_acceptance, args.testset)["metrics"]
    c = metrics["calibration"]
    print(f"threshold {metrics['threshold']:.4f}: calibration set {c['feasible_accepted']:.2%} of {c['n_feasible']} "
          f"feasible accepted, {c['infeasible_rejected']:.2%} of {c['n_infeasible']} infeasible rejected")  # fmt: skip
    if args.testset is not None:
        t = metrics["test"]
        print(f"test set: {t['feasible_accepted']:.2%} of {t['n_feasible']} feasible accepted, "
              f"{t['infeasible_rejected']:.2%} of {t['n_infeasible']} infeasible rejected")  # fmt: skip
    return 0


def run_publish(args: argparse.Namespace) -> int:
    from mp_rbfn.training.learning.feasibility_artifact import publish_classifier

    published = publish_classifier(args.classifier, args.models_dir, args.name)
    print(f"published {published.name} version {published.version} at {published.path} "
          f"(threshold {published.manifest['threshold']:.4f}); make it the default with: "
          f"mp-rbfn promote {published.name} {published.version}")  # fmt: skip
    return 0
