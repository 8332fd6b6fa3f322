"""Does `kneecast adapt` pay? Held-out MAE per horizon of the base, the adapted model and both floors,
for each wearer and each number of adaptation seconds, by the product's own adapt() (training/adapt.py).

Sets:
- synthetic: base models/focalgatednet/1 (trained on one synthetic person); wearers are people of other
  generator seeds, level walking, `--minutes` each: adapt on the first 5 / 10 / 30 s, score on the rest.
  `--role validation` (seed 2) chooses the recipe; `--role test` (seed 1) is reported.
- biomechzoo: base models/focalgatednet-biomechzoo/2; its validation or its test people (who never
  trained it); each person holds 4-8 s of walking in two walks, a straight one and a turn, one or both
  legs each: each adapts on its straight walk and is scored on its turn.

    python docs/report/adaptation/measure.py --set synthetic --role test --out docs/results/adaptation/synthetic-test.json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from dataclasses import replace
from pathlib import Path

import torch

from kneecast.gait.synth import generate_trials
from kneecast.gait.transforms import transform_trial
from kneecast.manifest import load_manifest
from kneecast.provenance import provenance
from kneecast.training.adapt import adapt
from kneecast.training.config import AdaptConfig
from kneecast.training.checkpoint import Checkpoint
from kneecast.training.data import load_trials

BASES = {"synthetic": "models/focalgatednet/1", "biomechzoo": "models/focalgatednet-biomechzoo/2"}
SEEDS = {"validation": 2, "test": 1}


def wearers(name: str, role: str, base: Checkpoint, manifest, args) -> list[tuple[str, list, list[float]]]:
    """(wearer, trials, adaptation seconds to try) of one set and role."""
    if name == "synthetic":
        trials = generate_trials(subjects=args.people, minutes=args.minutes, seed=SEEDS[role], modes=("levelground",))
        return [(f"seed{SEEDS[role]}/{s}", [t for t in trials if t.subject == s], args.seconds)
                for s in sorted({t.subject for t in trials})]
    summary = base.data_summary
    people = summary["validation_people"] if role == "validation" else summary["held_out"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # unconnected EMG legs are skipped, as in training
        trials = load_trials(replace(base.data, data=(args.data,), emg_envelope=False))
    trials = [transform_trial(t, manifest.preprocessing) for t in trials]
    out = []
    for person in people:
        mine = sorted((t for t in trials if t.subject == person), key=lambda t: t.name)
        first = [t for t in mine if bout(t) == bout(mine[0])]  # its straight walk, each connected leg: adapts
        out.append((person, mine, [sum(len(t.data) for t in first) / mine[0].sample_rate_hz]))
    return out


def bout(trial) -> str:
    """A biomechZoo walk without its leg: Straight_HC030A05_L and _R are one walk."""
    return trial.name.rsplit("_", 1)[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--set", choices=sorted(BASES), required=True)
    p.add_argument("--role", choices=sorted(SEEDS), required=True, help="validation: choose the recipe; test: report it")
    p.add_argument("--data", default="data/biomechzoo", help="biomechzoo: the sample study's C3D files")
    p.add_argument("--people", type=int, default=3, help="synthetic: wearers")
    p.add_argument("--minutes", type=float, default=1.5, help="synthetic: minutes of level walking per wearer")
    p.add_argument("--seconds", type=float, nargs="+", default=[5.0, 10.0, 30.0], help="synthetic: adaptation seconds")
    p.add_argument("--lr", type=float, default=AdaptConfig.lr)
    p.add_argument("--budget-s", type=float, default=AdaptConfig.budget_s)
    p.add_argument("--threads", type=int, default=2, help="torch threads (2: the cores adapt runs on)")
    p.add_argument("--out", required=True)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    origin = provenance()
    folder = Path(BASES[args.set])
    manifest = load_manifest(folder / "manifest.json")
    base = Checkpoint.load(folder / manifest.checkpoint.path)
    rows = []
    for person, trials, seconds in wearers(args.set, args.role, base, manifest, args):
        for s in seconds:
            config = replace(AdaptConfig(), seconds=s, lr=args.lr, budget_s=args.budget_s)
            started = time.perf_counter()
            result = adapt(base, trials, config)
            elapsed = time.perf_counter() - started
            run = result.training["runs"][0]
            rows.append({"wearer": person, "adapt_s": round(result.seconds["adapt"], 3), "held_out_s": round(result.seconds["held_out"], 3),
                         "mae_deg": result.mae, "change": {h: result.mae["adapted"][h] / result.mae["base"][h] - 1.0 for h in result.mae["base"]},
                         "improved_on_stop": result.improved_on_stop, "epochs": run["epochs"], "stopped": run["stopped"],
                         "adapt_wall_s": round(elapsed, 1)})
            print(f"{person} {s:g} s:", ", ".join(f"{h} ms {v:+.1%}" for h, v in rows[-1]["change"].items()), f"({elapsed:.0f} s)", flush=True)
    document = {"provenance": origin, "set": args.set, "role": args.role, "base": str(folder),
                "recipe": {**{k: getattr(AdaptConfig(), k) for k in AdaptConfig.__dataclass_fields__}, "lr": args.lr, "budget_s": args.budget_s},
                "threads": args.threads, "runs": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(document, indent=1) + "\n")


if __name__ == "__main__":
    main()
