"""`kneecast train`, `kneecast experiment`, `kneecast data align|inspect|fetch`. Heavy imports happen inside the handlers.

Their data, window and training flags are generated from the config dataclasses (training/config.py
and gait.windows.WindowSpec), so a default is stated once, in the dataclass.
"""

from __future__ import annotations

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"train": "train", "experiment": "train", "data": "train"}

WINDOW_HELP = {"seq_len": "input frames per window", "label_len": "decoder overlap: the last label_len input frames",
               "pred_len": "future target frames forecast (steps of the schema's clock)"}


def _train(args) -> int:
    import json
    import sys
    from dataclasses import replace

    from kneecast.gait.windows import WindowSpec
    from kneecast.provenance import provenance
    from kneecast.training.config import DataConfig, TrainConfig, given
    from kneecast.training.data import load_trials
    from kneecast.training.evaluate import floor_table
    from kneecast.training.train import train_model

    data = replace(DataConfig(), **given(args, DataConfig))
    spec = replace(WindowSpec(), **given(args, WindowSpec))
    try:
        trials = load_trials(data)
    except ValueError as error:  # bad data or format: the message names the file and the column
        raise SystemExit(f"kneecast train: {error}") from None
    checkpoint = train_model(args.arch, trials, spec, args.preset, replace(TrainConfig(), **given(args, TrainConfig)),
                             data, out_checkpoint=args.out)
    validation = checkpoint.metrics["validation"]
    print(floor_table(validation), file=sys.stderr)
    for worse in validation["worse_than_floor"]:
        print(f"WARNING: {args.arch} IS WORSE THAN {worse['floor'].upper()} AT {worse['horizon_ms']} MS ON ITS OWN "
              f"VALIDATION DATA ({worse['model_mae_deg']:.3f} vs {worse['floor_mae_deg']:.3f} deg)", file=sys.stderr)
    print(json.dumps({"provenance": provenance(), "arch": args.arch, "checkpoint": args.out, "data": checkpoint.data_summary,
                      "validation_mae_at_step_h": validation["mae_at_deg"],
                      "worse_than_floor": validation["worse_than_floor"],
                      "test_mae_at_step_h": checkpoint.metrics["test_against_floors"]["mae_at_deg"],
                      "test_at_step_h": checkpoint.metrics["test"]["at"]}, indent=1))
    return 0


def _experiment(args) -> int:
    from kneecast.gait.windows import WindowSpec
    from kneecast.training.config import DataConfig, ExperimentConfig, TrainConfig, given
    from kneecast.training.experiment import run_experiment

    config = ExperimentConfig.tiny() if args.tiny else ExperimentConfig()
    changes = {k: v for cls in (ExperimentConfig, DataConfig, WindowSpec, TrainConfig) for k, v in given(args, cls).items()}
    try:
        run_experiment(config.with_(**changes), args.out)
    except ValueError as error:  # bad data, format or architecture: the message names which
        raise SystemExit(f"kneecast experiment: {error}") from None
    return 0


def _align(args) -> int:
    """Write what the model sees: each trial on the model's clock, through the loaders training uses."""
    from dataclasses import replace
    from pathlib import Path

    import numpy as np

    from kneecast.training.config import DataConfig, given
    from kneecast.training.data import load_trials

    data = replace(DataConfig(), **given(args, DataConfig), data=tuple(args.recordings))
    try:
        trials = load_trials(data)
    except ValueError as error:
        raise SystemExit(f"kneecast data align: {error}") from None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for trial in trials:
        path = out / f"{trial.name}.csv"
        table = np.column_stack([np.arange(len(trial.data)) / trial.sample_rate_hz, trial.data])
        np.savetxt(path, table, delimiter=",", fmt="%.9g", header=",".join(["time_s", *trial.schema.names]), comments="")
        print(f"{path}: {len(trial.data)} frames at {trial.sample_rate_hz:g} Hz, subject {trial.subject}")
    return 0


def _inspect(args) -> int:
    """Print each file's labels, rates, units and levels; write format and schema skeletons with --out."""
    import json
    from pathlib import Path

    from kneecast.gait.inspect import inspect, skeleton

    try:
        reports = inspect([Path(p) for p in args.recordings])
    except ValueError as error:
        raise SystemExit(f"kneecast data inspect: {error}") from None
    for report in reports:
        print(report.render())
    families = sorted({r.family for r in reports})
    if len(families) > 1:
        print(f"note: the files are of {len(families)} kinds ({', '.join(families)}); one format reads one kind")
    if args.out:
        out = Path(args.out)
        schema_path = out.with_name(f"{out.stem}.schema.json")
        fmt, schema = skeleton(reports, schema_path.name)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(fmt, indent=1) + "\n")
        schema_path.write_text(json.dumps(schema, indent=1) + "\n")
        print(f"wrote {out} and {schema_path}: check them (the format's description says what to fill in), then "
              f"`kneecast data align {args.recordings[0]} --format {out} --out aligned/` shows what a model would read")
    return 0


def _fetch(args) -> int:
    from kneecast.gait.fetch import fetch

    try:
        fetch(args.dataset, args.out_dir, base_url=args.base_url)
    except ValueError as error:
        raise SystemExit(f"kneecast data fetch: {error}") from None
    return 0


def register(subparsers) -> None:
    from kneecast.gait.windows import WindowSpec
    from kneecast.training.config import DataConfig, ExperimentConfig, TrainConfig, add_flags
    from kneecast.training.zoo import SERVED

    train = subparsers.add_parser("train", help="train one architecture by the paper's protocol",
                                  description="Train one model of the zoo and write a checkpoint (resumes from <out>.state). "
                                              "At the end it prints the model's validation MAE per horizon beside both "
                                              "floors', and warns where the model is worse.")
    train.add_argument("arch", nargs="?", default=SERVED,
                       help=f"architecture name (see training/zoo.py; default: {SERVED}, the served variant)")
    train.add_argument("--out", required=True, help="checkpoint path to write")
    train.add_argument("--preset", default="compact", help="model size preset: compact | paper (default: compact)")
    add_flags(train.add_argument_group("data"), DataConfig())
    add_flags(train.add_argument_group("windows"), WindowSpec(), skip=("stride",), helps=WINDOW_HELP)
    add_flags(train.add_argument_group("training"), TrainConfig())
    train.set_defaults(handler=_train)

    experiment = subparsers.add_parser("experiment", help="the paper's comparison: every model x every horizon",
                                       description="Train and evaluate every model of the zoo, write tables, figures, JSON. "
                                                   "Defaults shown are the full experiment's; --tiny starts from a "
                                                   "seconds-long configuration instead.")
    experiment.add_argument("--out", required=True, help="report directory")
    experiment.add_argument("--tiny", action="store_true", help="a seconds-long configuration (the test suite runs it)")
    defaults = ExperimentConfig()
    add_flags(experiment, defaults)
    add_flags(experiment.add_argument_group("data"), defaults.data_config)
    add_flags(experiment.add_argument_group("windows"), defaults.spec, skip=("stride",), helps=WINDOW_HELP)
    add_flags(experiment.add_argument_group("training"), defaults.train, skip=("budget_min",))
    experiment.set_defaults(handler=_experiment)

    data = subparsers.add_parser("data", help="recordings as the model sees them",
                                 description="Tools for recordings, through the same loaders as training, evaluation "
                                             "and serving.")
    commands = data.add_subparsers(dest="data_command", metavar="ACTION", required=True)
    align = commands.add_parser("align", help="write each trial on the model's clock as CSV (time_s + schema channels)",
                                description="Each trial, one CSV named after it: a time_s column and one column per "
                                            "schema channel on the model's clock, causally aligned (every slower "
                                            "channel held at its newest sample): exactly the frames training, "
                                            "evaluation and serving use.")
    align.add_argument("recordings", nargs="+", metavar="FILE|DIR", help="recording files or directories, as --data takes")
    align.add_argument("--out", required=True, help="directory to write the CSV files into")
    add_flags(align, DataConfig(), skip=("data", "subjects", "minutes", "data_seed", "protocol", "subject", "train_frac",
                                         "val_frac", "train_stride", "eval_stride"))
    align.set_defaults(handler=_align)
    inspect = commands.add_parser("inspect", help="what a format needs: each file's labels, rates, units, levels",
                                  description="For C3D and delimited-text files: each file's analog and point labels "
                                              "(or columns), rates, units, duration and level, flat or far-below-the-"
                                              "others channels flagged. --out writes a format skeleton (and its "
                                              "schema beside it) to fill in.")
    inspect.add_argument("recordings", nargs="+", metavar="FILE|DIR", help="recording files or directories")
    inspect.add_argument("--out", metavar="FORMAT.json", help="write a format skeleton here (and FORMAT.schema.json)")
    inspect.set_defaults(handler=_inspect)
    fetch = commands.add_parser("fetch", help="download a public data set and check every file's sha256",
                                description="Download a public data set named in gait/datasets/ into DIR and check "
                                            "each file against the sha256 the project lists (files already there "
                                            "and right are kept).")
    fetch.add_argument("dataset", help="data set name (biomechzoo)")
    fetch.add_argument("out_dir", metavar="DIR", help="directory to put the files in")
    fetch.add_argument("--base-url", help="a mirror laid out as BASE/<commit>/<path> (default: the data set's source)")
    fetch.set_defaults(handler=_fetch)
