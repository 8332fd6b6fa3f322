"""The tables of docs/report/accuracy.md, from the committed summaries in docs/results/accuracy/, and the
rule that chose the served variant on validation data.

    python docs/report/accuracy/tables.py --write    # refresh every table block of accuracy.md and the README
    python docs/report/accuracy/tables.py --choose   # the variant the rule picks from the design runs

A block in accuracy.md is the lines between `<!-- tables.py BLOCK -->` and `<!-- end -->`, where BLOCK
is `design`, a results folder's name (its MAE table), `floors FOLDER ARCH` (the per-seed floor check),
`ablation SET` (the served variant with and without the sensors), `card PATH` (a bundled model's card),
`manifest FOLDER` (a bundled model's manifest metrics), `defaults PATH` (a `kneecast train` run with
no tuning flag), `experiment PATH` (a `kneecast experiment` run's results.json), `shift PATH` (the
intervals under shift, training/interval_shift.py), `running-error PATH` (its degraded-forecast check) or `readme` (the README's rows).

The rule, fixed before the design runs: on each set, a candidate's score is its MAE at each horizon
divided by the better floor's there, averaged over the seven horizons; the served variant has the lowest
mean score over the three sets. Only validation data (validation people, or the validation part of
one person's recording) enters it. tests/unit/test_accuracy_tables.py checks that accuracy.md holds exactly
these tables and that run_all.sh serves the chosen variant.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

REPO = Path(__file__).parents[3]
RESULTS = REPO / "docs" / "results" / "accuracy"
SETS = ("biomechzoo", "uci", "synthetic")
FLOORS = ("persistence", "constant-velocity")
HORIZONS = ("1", "10", "20", "40", "60", "80", "100")


def load(target: str) -> dict:
    return json.loads((RESULTS / target / "summary.json").read_text())


def better_floor(rows: dict) -> dict[str, float]:
    """At each horizon, the lower of the two floors' MAE."""
    return {h: min(rows[f][h]["mae"] for f in FLOORS) for h in HORIZONS}


def scores(summary: dict) -> dict[str, float]:
    """Each learned model's mean over horizons of MAE / the better floor's MAE (1: as good as the floors)."""
    rows = summary["summary"]
    floor = better_floor(rows)
    return {arch: sum(row[h]["mae"] / floor[h] for h in HORIZONS) / len(HORIZONS)
            for arch, row in rows.items() if arch not in FLOORS}


def choose() -> tuple[str, dict]:
    per_set = {name: scores(load(f"{name}-design")) for name in SETS}
    common = set.intersection(*(set(s) for s in per_set.values()))
    mean = {arch: sum(per_set[name][arch] for name in SETS) / len(SETS) for arch in common}
    return min(mean, key=mean.get), {"per_set": per_set, "mean": mean}


def design_table() -> str:
    chosen, table = choose()
    lines = ["| candidate | " + " | ".join(SETS) + " | mean |", "|---|" + "---:|" * (len(SETS) + 1)]
    for arch in sorted(table["mean"], key=table["mean"].get):
        cells = [f"{table['per_set'][name][arch]:.3f}" for name in SETS] + [f"{table['mean'][arch]:.3f}"]
        name = f"**{arch}** (chosen)" if arch == chosen else arch
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def mae_table(target: str) -> str:
    """Mean MAE over seeds at each horizon, ± the larger of the seed and fold spreads; floors once."""
    rows = load(target)["summary"]
    lines = ["| model | " + " | ".join(f"{h} ms" for h in HORIZONS) + " |", "|---|" + "---:|" * len(HORIZONS)]
    for arch, row in rows.items():
        cells = []
        for h in HORIZONS:
            v = row[h]
            spread = max(v["mae_seed_std"], v["mae_fold_std"])
            cells.append(f"{v['mae']:.3f}" + (f" ±{spread:.3f}" if spread > 0 else ""))
        label = f"{arch} (floor)" if arch in FLOORS else arch
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


README_SETS = {"biomechzoo": "biomechZoo, 3 untouched people", "uci": "UCI, one person (later 20 %)",
               "synthetic": "synthetic, one subject (later 20 %)"}
README_HORIZONS = ("1", "20", "60", "100")


def readme_table(served: str) -> str:
    """The README's accuracy rows: per set the served variant, the paper-faithful model and the floors."""
    lines = ["| data (test), mean of 3 seeds | model | " + " | ".join(f"{h} ms" for h in README_HORIZONS) + " |",
             "|---|---|" + "---:|" * len(README_HORIZONS)]
    for name, label in README_SETS.items():
        rows = load(name)["summary"]
        cell = lambda arch, h: f"{rows[arch][h]['mae']:.3f}"  # noqa: E731
        lines.append(f"| {label} | **{served}** | " + " | ".join(cell(served, h) for h in README_HORIZONS) + " |")
        lines.append("| | focalgatednet, paper-faithful | " + " | ".join(cell("focalgatednet", h) for h in README_HORIZONS) + " |")
        lines.append("| | persistence / constant velocity | "
                     + " | ".join(f"{cell('persistence', h)} / {cell('constant-velocity', h)}" for h in README_HORIZONS) + " |")
    return "\n".join(lines)


def ablation_table(name: str) -> str:
    """The served variant with every sensor against the knee alone, on one set's test data."""
    arch = served()
    full, knee = load(name)["summary"][arch], load(f"{name}-knee-only")["summary"][arch]
    lines = [f"| {arch} | " + " | ".join(f"{h} ms" for h in HORIZONS) + " |", "|---|" + "---:|" * len(HORIZONS)]
    lines.append("| knee + sensors | " + " | ".join(f"{full[h]['mae']:.3f}" for h in HORIZONS) + " |")
    lines.append("| knee alone | " + " | ".join(f"{knee[h]['mae']:.3f}" for h in HORIZONS) + " |")
    lines.append("| what the sensors add (knee alone - with them) | "
                 + " | ".join(f"{knee[h]['mae'] - full[h]['mae']:+.3f}" for h in HORIZONS) + " |")
    return "\n".join(lines)


def card_table(path: str) -> str:
    """A bundled model's card (bundle_biomechzoo.py --card): who it never saw, and its test MAE beside the floors."""
    card = json.loads((REPO / path).read_text())
    horizons = [h for h in HORIZONS if h in card["test_mae_deg"]]
    lines = [f"| `{card['model']}` on {', '.join(card['never_seen'])} ({card['test_windows']} windows) | "
             + " | ".join(f"{h} ms" for h in horizons) + " |", "|---|" + "---:|" * len(horizons)]
    lines.append(f"| {card['architecture']} (served) | " + " | ".join(f"{card['test_mae_deg'][h]:.3f}" for h in horizons) + " |")
    for floor, mae in card["floors_test_mae_deg"].items():
        lines.append(f"| {floor} (floor) | " + " | ".join(f"{mae[h]:.3f}" for h in horizons) + " |")
    lines += interval_rows(card["intervals"], horizons)
    people = card["people"]
    lines.append("")
    lines.append(f"Trained on {', '.join(people['train'])}; validation (early stopping) {', '.join(people['validation'])}; "
                 f"never seen in any step: {', '.join(people['test'])}. Measured on {card['provenance']['cpu']}, "
                 f"commit {card['provenance']['commit'][:12]} (the date and command are in the card's JSON).")
    return "\n".join(lines)


def interval_rows(intervals: dict, horizons: list[str], coverage: str = "0.9") -> list[str]:
    """Two table rows: the calibrated interval's empirical coverage on the test windows and its width."""
    test = intervals["test"]
    cov, width = test["coverage"][coverage], test["width_deg"][coverage]
    label = f"{float(coverage):.0%} interval ({intervals['calibrated_on']['windows']} validation windows)"
    return [f"| {label}: test coverage | " + " | ".join(f"{cov[h]:.1%}" if h in cov else "" for h in horizons) + " |",
            f"| {label}: width, deg | " + " | ".join(f"{width[h]:.2f}" if h in width else "" for h in horizons) + " |"]


def manifest_table(folder: str) -> str:
    """A bundled model's test metrics as its manifest records them (fp32, and int8's delta)."""
    manifest = json.loads((REPO / folder / "manifest.json").read_text())
    at = manifest["metrics"]["test"]["at"]
    horizons = [h for h in HORIZONS if h in at]
    lines = [f"| `{folder}` ({manifest['architecture']}), test split | " + " | ".join(f"{h} ms" for h in horizons) + " |",
             "|---|" + "---:|" * len(horizons)]
    lines.append("| fp32 (served) | " + " | ".join(f"{at[h]['mae']:.3f}" for h in horizons) + " |")
    delta = manifest["quantization"]["accuracy"]["per_horizon_ms"]  # on the first 1024 test windows
    lines.append("| int8 MAE - fp32 MAE (1024 test windows) | "
                 + " | ".join(f"{delta[h]['mae_delta_deg']:+.3f}" if h in delta else "" for h in horizons) + " |")
    lines += interval_rows(manifest["intervals"], horizons)
    return "\n".join(lines)


def defaults_table(path: str) -> str:
    """A `kneecast train` run with no tuning flag (its JSON output, committed): the model's test MAE
    beside both floors', and the issue's bar (never worse than a floor; 20% under constant velocity at
    60 and 100 ms)."""
    run = json.loads((REPO / path).read_text())
    test, data, origin = run["test_mae_at_step_h"], run["data"], run["provenance"]
    horizons = [h for h in HORIZONS if h in test["model"]]
    arch = run.get("arch") or "the default architecture"
    lines = [f"| test split, {data['windows']['test']} windows | " + " | ".join(f"{h} ms" for h in horizons) + " |",
             "|---|" + "---:|" * len(horizons)]
    for name, label in (("model", f"{arch} (served)"), ("persistence", "persistence (floor)"),
                        ("constant-velocity", "constant velocity (floor)")):
        lines.append(f"| {label} | " + " | ".join(f"{test[name][h]:.3f}" for h in horizons) + " |")
    lines.append("| served vs constant velocity | " + " | ".join(
        f"{100 * (test['model'][h] / test['constant-velocity'][h] - 1):+.0f}%" for h in horizons) + " |")
    worse = [h for h in horizons if any(test["model"][h] > test[f][h] + 1e-4 for f in FLOORS)]
    under = all(test["model"][h] <= 0.8 * test["constant-velocity"][h] for h in ("60", "100"))
    runs = data["training"]["runs"]
    stopped = ", ".join(f"{r.get('stopped', '?')} after {r['epochs']} epochs" for r in runs)
    per_split = data["trials_per_split"]
    if per_split["train"] == per_split["val"] == per_split["test"]:  # the paper protocol: each trial split in time
        splits = f"trials {', '.join(per_split['train'])}, each split in time"
    else:
        splits = "; ".join(f"{name}: {', '.join(trials)}" for name, trials in per_split.items())
    val_worse = sorted({w["horizon_ms"] for w in run["worse_than_floor"]}, key=int)
    lines += ["", f"Data: {data['source']}, protocol {data['protocol']}, people {', '.join(data['subjects'])}; {splits}. "
              f"Training stopped: {stopped}, {data['training']['seconds'] / 60:.1f} min. Never worse than a floor on "
              f"test: {'yes' if not worse else 'no (at ' + ', '.join(worse) + ' ms)'}; at least 20% under constant "
              f"velocity at 60 and 100 ms: {'yes' if under else 'no'}. On its own validation data ("
              f"{run['data']['windows']['val']} windows) `kneecast train` warned: "
              + (f"worse than a floor at {', '.join(val_worse)} ms" if val_worse else "nothing") + f". Measured on {origin['cpu']}, {origin['cores']} cores, "
              f"commit {(origin['commit'] or 'none')[:12]}: `{origin['command']}`."]
    return "\n".join(lines)


def experiment_table(path: str) -> str:
    """A `kneecast experiment` run with its defaults (its results.json, committed): every model's test
    MAE per horizon, how its training stopped, and the run's wall time."""
    run = json.loads((REPO / path).read_text())
    models, origin = run["models"], run["provenance"]
    horizons = [h for h in HORIZONS if h in next(iter(models.values()))["metrics"]["at"]]
    lines = ["| model | " + " | ".join(f"{h} ms" for h in horizons) + " | training |", "|---|" + "---:|" * len(horizons) + "---|"]
    for arch, m in models.items():
        runs = m["training"].get("runs", []) if isinstance(m["training"], dict) else []
        how = ", ".join(f"{r['epochs']} epochs, stopped by {r.get('stopped')}" for r in runs if r.get("stopped")) or "none (a floor)"
        lines.append(f"| {arch} | " + " | ".join(f"{m['metrics']['at'][h]['mae']:.2f}" for h in horizons) + f" | {how} |")
    lines += ["", f"Wall time {run['wall_seconds_this_invocation'] / 60:.1f} min for the whole experiment "
              f"(budget {run['config']['budget_min']:g} min). Measured on {origin['cpu']}, {origin['cores']} cores, "
              f"load average {origin['load_average'][1]} over the last 5 minutes, commit "
              f"{(origin['commit'] or 'none')[:12]}: `{origin['command']}`."]
    return "\n".join(lines)


def floor_check(target: str, arch: str) -> str:
    """Per seed: the horizons where `arch` is worse than the better floor (by more than float rounding)."""
    rows = load(target)["summary"]
    floor = better_floor(rows)
    lines = []
    for seed in sorted(rows[arch]["1"]["mae_per_seed"]):
        worse = [h for h in HORIZONS if rows[arch][h]["mae_per_seed"][seed] > floor[h] + 1e-6]
        lines.append(f"seed {seed}: " + ("never worse than a floor" if not worse else f"worse than a floor at {', '.join(worse)} ms"))
    return "; ".join(lines)


REPORT = Path(__file__).parents[1] / "accuracy.md"
README = REPO / "README.md"
MODELS_DOC = REPO / "docs" / "models.md"
INTERVALS = Path(__file__).parents[1] / "intervals.md"
RUN_ALL = Path(__file__).with_name("run_all.sh")


def shift_table(path: str) -> str:
    """Per scenario and interval rule: coverage of the whole stream, the worst 60 s stretch and the
    width, at each horizon the measurement reports."""
    report = json.loads((REPO / path).read_text())
    horizons = list(report["scenarios"][0]["rules"]["static"]["coverage"])
    lines = [f"| stream | rule | {' | '.join(f'{h} ms' for h in horizons)} |", "|---|---|" + "---:|" * len(horizons)]
    for scenario in report["scenarios"]:
        stream = f"{scenario['scenario']}, {scenario['seconds']:g} s"
        for rule, s in scenario["rules"].items():
            worst = s["stretches"]["worst"] if s["stretches"] else None
            cells = [f"{s['coverage'][h]:.1%}" + (f" ({worst[h]:.1%})" if worst else "") + f", {s['width_deg'][h]:.2f}"
                     for h in horizons]  # fmt: skip
            lines.append(f"| {stream} | {rule} | {' | '.join(cells)} |")
    return "\n".join(lines)


def running_error_table(path: str) -> str:
    """Per stream of the under-shift measurement: the running error's highest ratio and its notices."""
    report = json.loads((REPO / path).read_text())
    lines = ["| stream | people | highest running-error ratio | `error` notices | `flat` notices |", "|---|---|---:|---:|---:|"]
    for scenario in report["scenarios"]:
        r = scenario["running_error"]
        lines.append(f"| {scenario['scenario']}, {scenario['seconds']:g} s | {', '.join(scenario['people'])} | {r['max_ratio']:.2f} | {r['degraded_notices']} | {r['flat_notices']} |")
    return "\n".join(lines)


def served() -> str:
    """The variant run_all.sh's final targets train (its SERVED line)."""
    return re.search(r"^SERVED=(\S+)$", RUN_ALL.read_text(), re.MULTILINE).group(1)
BLOCK = re.compile(r"(<!-- tables\.py (?P<block>[^>]+?) -->\n)(?P<body>.*?)(<!-- end -->)", re.DOTALL)


def render(block: str) -> str:
    kind, *rest = block.split()
    if kind == "design":
        return design_table()
    if kind == "floors":
        return floor_check(*rest)
    if kind == "ablation":
        return ablation_table(*rest)
    if kind == "card":
        return card_table(*rest)
    if kind == "manifest":
        return manifest_table(*rest)
    if kind == "defaults":
        return defaults_table(*rest)
    if kind == "experiment":
        return experiment_table(*rest)
    if kind == "running-error":
        return running_error_table(*rest)
    if kind == "shift":
        return shift_table(*rest)
    if kind == "readme":
        return readme_table(served())
    return mae_table(kind)


def refreshed(text: str) -> str:
    """accuracy.md with every block's body rendered anew from the summaries."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group("block")) + "\n" + m.group(4), text)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--choose", action="store_true", help="print the variant the rule picks")
    p.add_argument("--write", action="store_true", help="refresh the table blocks of docs/report/accuracy.md")
    args = p.parse_args()
    if args.choose:
        print(choose()[0])
    elif args.write:
        for path in (REPORT, README, MODELS_DOC, INTERVALS):
            path.write_text(refreshed(path.read_text()))
    else:
        print(refreshed(REPORT.read_text()))


if __name__ == "__main__":
    main()
