"""`kneecast train`, `kneecast experiment`, `kneecast adapt`, `kneecast data align|inspect|fetch`. Heavy imports happen inside the handlers.

Their data, window and training flags are generated from the config dataclasses (training/config.py
and gait.windows.WindowSpec), so a default is stated once, in the dataclass.
"""

from __future__ import annotations

import argparse

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"train": "train", "experiment": "train", "data": "train", "adapt": "train"}

WINDOW_HELP = {"seq_len": "input frames per window", "label_len": "decoder overlap: the last label_len input frames",
               "pred_len": "future target frames forecast (steps of the schema's clock)"}


def _train(args) -> int:
    import json
    import sys
    from dataclasses import replace

    from kneecast.gait.windows import WindowSpec
    from kneecast.training.config import DataConfig, TrainConfig, given
    from kneecast.training.data import load_trials
    from kneecast.training.evaluate import floor_table
    from kneecast.training.train import train_model

    from kneecast.provenance import provenance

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
    from kneecast.training.config import (
        DataConfig,
        ExperimentConfig,
        TrainConfig,
        given,
    )
    from kneecast.training.experiment import run_experiment

    config = ExperimentConfig.tiny() if args.tiny else ExperimentConfig()
    changes = {k: v for cls in (ExperimentConfig, DataConfig, WindowSpec, TrainConfig) for k, v in given(args, cls).items()}
    try:
        run_experiment(config.with_(**changes), args.out)
    except ValueError as error:  # bad data, format or architecture: the message names which
        raise SystemExit(f"kneecast experiment: {error}") from None
    return 0


def _adapt(args) -> int:
    import json
    import sys
    import time
    from dataclasses import replace
    from pathlib import Path

    from kneecast.gait.transforms import transform_trial
    from kneecast.provenance import provenance
    from kneecast.training.adapt import adapt, publish
    from kneecast.training.checkpoint import Checkpoint
    from kneecast.training.config import AdaptConfig, DataConfig, given
    from kneecast.training.data import load_trials

    started = time.perf_counter()
    try:
        manifest, checkpoint_path = base_version(Path(args.base))
        base = Checkpoint.load(checkpoint_path)
        data = replace(base.data or DataConfig(), **(given(args, DataConfig) | {"data": tuple(args.data), "emg_envelope": False}))
        trials = load_trials(data)
        if manifest.preprocessing:  # the base's own transforms, exactly as the service applies them to a stream
            trials = [transform_trial(t, manifest.preprocessing) for t in trials]
        adaptation = adapt(base, trials, replace(AdaptConfig(), **given(args, AdaptConfig)), args.subject)
    except ValueError as error:  # the message names the file, the wearer or the missing seconds
        raise SystemExit(f"kneecast adapt: {error}") from None
    print(adaptation.table(), file=sys.stderr)
    if not adaptation.improved_on_stop:
        raise SystemExit("kneecast adapt: no epoch beat the base on the stop part (the last --stop-frac of the adaptation "
                         "seconds); nothing written (a longer recording, or a higher --lr, may)")
    try:
        written = publish(adaptation, args.out, base_manifest=manifest, recording=[Path(p) for p in args.data], name=args.name,
                          force=args.force, command="kneecast " + " ".join(sys.argv[1:]))
    except ValueError as error:
        raise SystemExit(f"kneecast adapt: {error}") from None
    if args.publish:  # the server reads the version from its own repository: --out must be inside it
        from kneecast.clients.http import load_model
        from kneecast.clients.stream import KneecastError

        try:
            loaded = load_model(args.publish, written["name"], written["version"], token=args.auth_token)
        except KneecastError as error:
            raise SystemExit(f"kneecast adapt: written to {args.out}, but {args.publish} did not load it: {error}") from None
        print(f"{args.publish}: serving {loaded.name} v{loaded.version} ({loaded.state})", file=sys.stderr)
    print(json.dumps({"provenance": provenance(), "base": str(args.base), "out": str(args.out), "subject": adaptation.subject,
                      "seconds": adaptation.seconds, "mae_deg": adaptation.mae, "forced": written["adaptation"]["forced"],
                      "training": {k: adaptation.training[k] for k in ("best_run", "best_val_loss")} |
                                  {"epochs": adaptation.training["runs"][0]["epochs"], "stopped": adaptation.training["runs"][0]["stopped"]},
                      "elapsed_s": round(time.perf_counter() - started, 1)}, indent=1))
    return 0


def base_version(folder):
    """A version folder's manifest and the checkpoint beside it, its sha256 checked against the manifest."""
    from kneecast.manifest import MANIFEST_FILE, ManifestError, load_manifest, sha256_of

    if not (folder / MANIFEST_FILE).is_file():
        raise ValueError(f"{folder}: not a model version folder (no {MANIFEST_FILE}); give models/<name>/<version>")
    try:
        manifest = load_manifest(folder / MANIFEST_FILE)
    except ManifestError as error:
        raise ValueError(str(error)) from None
    if manifest.checkpoint is None:
        raise ValueError(f"{folder}: the manifest lists no checkpoint (exported before version folders kept one); "
                         f"export the model again with `kneecast export CHECKPOINT --out {folder.parent}/<new version>`")
    path = folder / manifest.checkpoint.path
    if not path.is_file() or sha256_of(path) != manifest.checkpoint.sha256:
        raise ValueError(f"{path}: missing, or not the checkpoint the manifest lists (sha256 differs)")
    return manifest, path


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
    from kneecast.training.config import (
        AdaptConfig,
        DataConfig,
        ExperimentConfig,
        TrainConfig,
        add_flags,
    )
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

    adapt = subparsers.add_parser("adapt", help="fine-tune a model version on one wearer's recording",
                                  description="Fine-tune models/<name>/<version> on the first --seconds of one wearer's "
                                              "recording, score it against the base and both floors on the rest, and "
                                              "write the adapted version (intervals recalibrated on the wearer) only "
                                              "if it is no worse than the base at every horizon.")
    adapt.add_argument("base", metavar="VERSION_DIR", help="the base model's version folder, models/<name>/<version>")
    adapt.add_argument("--data", nargs="+", required=True, metavar="FILE|DIR", help="the wearer's recording files or directories")
    adapt.add_argument("--out", required=True, help="models/<name>-<wearer>/<version>/ folder to write")
    adapt.add_argument("--name", default=None, help="model name (default: OUT's parent folder name)")
    adapt.add_argument("--subject", default=None, help="the wearer, when the recording holds several people")
    adapt.add_argument("--publish", metavar="URL", help="then ask the server at URL to load the new version "
                                                        "(POST /v2/repository/models/<name>/load; OUT must be in its "
                                                        "repository and it must run with --model-control explicit or poll)")
    adapt.add_argument("--auth-token", default=None, help="the server's --auth-token, for --publish")
    adapt.add_argument("--force", action="store_true", help="write the adapted version even where it is worse than "
                                                            "the base (the manifest records that)")
    reading = adapt.add_argument_group("data (default: as the base model's training data was read)")
    reading.add_argument("--format", default=argparse.SUPPRESS, help="FORMAT.json or a bundled name (biomechzoo, uci_lowerlimb)")
    reading.add_argument("--schema", default=argparse.SUPPRESS, help="SCHEMA.json or a bundled name; must give the base's channels")
    reading.add_argument("--knee-flexion", choices=("positive", "negative"), default=argparse.SUPPRESS,
                         help="sign of knee flexion in the recordings")
    add_flags(adapt.add_argument_group("adaptation"), AdaptConfig())
    adapt.set_defaults(handler=_adapt)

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
