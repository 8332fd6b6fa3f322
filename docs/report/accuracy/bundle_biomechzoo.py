"""Train the winning variant on the biomechZoo EMG + knee recordings and export it into the model
repository: `models/focalgatednet-biomechzoo/2/`.

The EMG is preprocessed offline by the same streaming transform the service must apply per session
(gait/transforms.py `emg_envelope`); the specs go into the manifest's `preprocessing` field, which
the service applies to streamed raw EMG, and into `training_data.preprocessing`.

People (docs/report/accuracy.md, "Protocol"): the test people HC003, HC034 and HC042 were drawn before
any run of this round (a seeded draw among the people no earlier report had scored) and are used by no
choice; the validation people HC030, HC038 and HC044 choose the variant and stop the training; the
other seven train. So the manifest's test accuracy is what three people the model never saw, in any
step, get.

    python docs/report/accuracy/bundle_biomechzoo.py --out models/focalgatednet-biomechzoo/2
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import torch

from kneecast.export.artifact import export_checkpoint, windows_from_dataset
from kneecast.gait.transforms import emg_envelope, transform_trial
from kneecast.gait.windows import WindowSpec
from kneecast.training.config import DataConfig
from kneecast.training.data import build_dataset, load_trials
from kneecast.training.evaluate import evaluate
from kneecast.training.train import TrainConfig, train_model
from kneecast.training.zoo import FLOORS, build

DATA = "data/biomechzoo"  # where `kneecast data fetch biomechzoo data/biomechzoo` (make model-biomechzoo) puts the files
HORIZONS = (1, 10, 20, 40, 60, 80, 100)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=DATA, help=f"the sample study's C3D files (default {DATA})")
    p.add_argument("--arch", default="focalgatednet-anchored-slope",
                   help="default: the served variant, chosen on validation data (docs/report/accuracy.md)")
    p.add_argument("--name", default="focalgatednet-biomechzoo")
    p.add_argument("--test-people", default="HC003,HC034,HC042")
    p.add_argument("--val-people", default="HC030,HC038,HC044")
    p.add_argument("--epochs", type=int, default=4)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--max-train-windows", type=int, default=3200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="models/focalgatednet-biomechzoo/2")
    p.add_argument("--card", default="docs/results/models/focalgatednet-biomechzoo-2.json",
                   help="the model card's figures: people per split, test MAE beside both floors, provenance")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from kneecast.provenance import provenance

    origin = provenance()  # taken before training: the code that made the model

    # strides prime to the held 100 Hz knee's 10-frame period, so every phase of it trains and is scored
    data = DataConfig(data=(args.data,), format="biomechzoo", protocol="loso", subject=args.test_people, val_subjects=args.val_people,
                      train_stride=1, eval_stride=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legs used are listed in the data summary instead
        trials = load_trials(data)
    schema = trials[0].schema
    specs = emg_envelope([c.name for c in schema.by_group("emg")], schema.sample_rate_hz)
    trials = [transform_trial(t, specs) for t in trials]
    spec = WindowSpec(128, 64, 100)
    config = TrainConfig(epochs=args.epochs, lr=args.lr, lr_decay=0.5, patience=3, budget_min=0, keep_untrained=False, seed=args.seed,
                         max_train_windows=args.max_train_windows,
                         max_val_windows=512, progress=False)
    checkpoint = train_model(args.arch, trials, spec, "compact", config, data, source="biomechzoo sample study (C3D)")
    dataset = build_dataset(trials, spec, data, source="biomechzoo")
    model = checkpoint.build_model().eval()
    metrics, _, _ = evaluate(model, dataset, "test", horizons_ms=HORIZONS)
    checkpoint.metrics = {"test": metrics}
    checkpoint.data_summary = checkpoint.data_summary | {
        "preprocessing": specs,
        "trials_used": sorted(t.name for t in trials),
        "legs": "one trial per leg whose four EMG channels are connected (gait/c3d.py)",
    }
    manifest = export_checkpoint(checkpoint, args.out, windows_from_dataset(dataset), name=args.name,
                                 recipe={"command": "python " + " ".join(sys.argv), "preprocessing": specs}, preprocessing=specs)
    at = manifest["metrics"]["test"]["at"]
    print(json.dumps({h: round(v["mae"], 3) for h, v in at.items()}))
    floors = {}
    for floor in FLOORS:
        module = build(floor, dataset.shape, "compact").eval()
        floors[floor] = {h: m["mae"] for h, m in evaluate(module, dataset, "test", horizons_ms=HORIZONS)[0]["at"].items()}
    summary = dataset.summary
    card = {"provenance": origin, "model": f"{args.name}/{Path(args.out).name}", "architecture": args.arch,
            "people": {"train": sorted(set(summary["subjects"]) - set(summary["held_out"]) - set(summary["validation_people"])),
                       "validation": summary["validation_people"], "test": summary["held_out"]},
            "never_seen": summary["held_out"], "test_windows": summary["windows"]["test"],
            "test_mae_deg": {h: v["mae"] for h, v in at.items()}, "floors_test_mae_deg": floors,
            "intervals": {k: manifest["intervals"][k] for k in ("method", "calibrated_on", "test")}}
    Path(args.card).parent.mkdir(parents=True, exist_ok=True)
    Path(args.card).write_text(json.dumps(card, indent=1) + "\n")


if __name__ == "__main__":
    main()
