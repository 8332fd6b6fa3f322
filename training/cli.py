"""`kneecast train` and `kneecast experiment`. Heavy imports happen inside the handlers."""

from __future__ import annotations

import argparse

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"train": "train", "experiment": "train"}


def _add_data_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", default="synthetic",
                        help="'synthetic' (fixed-seed benchmark), a Camargo-layout directory, or a recording file")
    parser.add_argument("--subjects", type=int, default=2, help="synthetic: subjects to generate")
    parser.add_argument("--minutes", type=float, default=2.0, help="synthetic: minutes of every mode per subject")
    parser.add_argument("--data-seed", type=int, default=0, help="synthetic: generator seed")
    parser.add_argument("--protocol", choices=("paper", "loso"), default="paper",
                        help="paper: one subject, chronological 80/20; loso: leave one subject out")
    parser.add_argument("--subject", default=None, help="paper: the subject used; loso: the one held out")
    parser.add_argument("--train-stride", type=int, default=1, help="frames between training windows")
    parser.add_argument("--eval-stride", type=int, default=1, help="frames between validation/test windows")


def _add_train_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="compact", help="model size preset: compact | paper")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--runs", type=int, default=1, help="independent seeds, best by validation (paper: 10)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lr", type=float, default=1e-4)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--max-train-windows", type=int, default=None, help="random windows per epoch (default all)")
    parser.add_argument("--max-val-windows", type=int, default=None, help="validation windows (default all)")
    parser.add_argument("--device", default="auto", help="auto (CUDA when present) | cpu | cuda")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _train_config(args):
    from kneecast.training.train import TrainConfig

    return TrainConfig(epochs=args.epochs, lr=args.lr, batch_size=args.batch_size, runs=args.runs, seed=args.seed,
                       max_train_windows=args.max_train_windows, max_val_windows=args.max_val_windows,
                       device=args.device, bf16=args.bf16, progress=not args.no_progress)


def _data_config(args):
    from kneecast.training.data import DataConfig

    return DataConfig(protocol=args.protocol, subject=args.subject, train_stride=args.train_stride,
                      eval_stride=args.eval_stride)


def _train(args) -> int:
    import json

    from kneecast.gait.windows import WindowSpec
    from kneecast.training.data import load_trials
    from kneecast.training.train import train_model

    trials = load_trials(args.data, args.subjects, args.minutes, args.data_seed)
    spec = WindowSpec(args.seq_len, args.label_len, args.pred_len)
    checkpoint = train_model(args.arch, trials, spec, args.preset, _train_config(args), _data_config(args),
                             out_checkpoint=args.out, source=args.data)
    print(json.dumps({"checkpoint": args.out, "test_at_step_h": checkpoint.metrics["test"]["at"]}, indent=1))
    return 0


def _experiment(args) -> int:
    from kneecast.training.experiment import ExperimentConfig, run_experiment

    config = ExperimentConfig.tiny() if args.tiny else ExperimentConfig()
    overrides = {k: v for k, v in {"epochs": args.epochs, "runs": args.runs, "train_stride": args.train_stride,
                                   "eval_stride": args.eval_stride,
                                   "max_train_windows": args.max_train_windows, "preset": args.preset,
                                   "lr": args.lr, "threads": args.threads,
                                   "archs": args.archs.split(",") if args.archs else None}.items() if v is not None}
    run_experiment(config.with_(data=args.data, **overrides), args.out)
    return 0


def register(subparsers) -> None:
    train = subparsers.add_parser("train", help="train one architecture by the paper's protocol",
                                  description="Train one model of the zoo and write a checkpoint (resumes from <out>.state).")
    train.add_argument("arch", help="architecture name (see training/zoo.py)")
    train.add_argument("--out", required=True, help="checkpoint path to write")
    train.add_argument("--seq-len", type=int, default=128)
    train.add_argument("--label-len", type=int, default=64)
    train.add_argument("--pred-len", type=int, default=100)
    _add_data_args(train)
    _add_train_args(train)
    train.set_defaults(handler=_train)

    experiment = subparsers.add_parser("experiment", help="the paper's comparison: every model x every horizon",
                                       description="Train and evaluate every model of the zoo, write tables, figures, JSON.")
    experiment.add_argument("--out", required=True, help="report directory")
    experiment.add_argument("--tiny", action="store_true", help="a seconds-long configuration (the test suite runs it)")
    experiment.add_argument("--data", default="synthetic", help="'synthetic', a Camargo-layout directory, or a recording file")
    experiment.add_argument("--archs", default=None, help="comma-separated subset of architectures")
    experiment.add_argument("--preset", default=None)
    experiment.add_argument("--epochs", type=int, default=None)
    experiment.add_argument("--runs", type=int, default=None)
    experiment.add_argument("--train-stride", type=int, default=None)
    experiment.add_argument("--eval-stride", type=int, default=None)
    experiment.add_argument("--max-train-windows", type=int, default=None)
    experiment.add_argument("--lr", type=float, default=None, help="initial learning rate (paper: 1e-4)")
    experiment.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    experiment.set_defaults(handler=_experiment)
