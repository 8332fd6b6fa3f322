"""Markdown tables shaped like the paper's, PNG figures and the JSON of every number.

Tables: one per horizon, models as rows, MAE / RMSE / MAPE / R^2 as columns, best in bold (as in the
paper), for both horizon conventions; the ablation table (horizons as rows, MAE/RMSE per variant);
the inference-time table. Figures: predicted vs true per horizon, MAPE per model and horizon,
batch-1 inference time.
"""

from __future__ import annotations

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLUMNS = (("mae", "MAE (deg)", min), ("rmse", "RMSE (deg)", min), ("mape", "MAPE", min), ("r2", "R² (%)", max))
CONVENTIONS = {
    "avg": "averaged over forecast steps 1..h (the thuml convention the paper's code uses)",
    "at": "at forecast step h only (the angle h ms ahead)",
}


def _fmt(value: float, key: str) -> str:
    return f"{value:.2f}" if key == "r2" else f"{value:.3f}"


def horizon_table(results: dict, horizon: str, convention: str) -> str:
    models = results["models"]
    rows = ["| Model | " + " | ".join(label for _, label, _ in COLUMNS) + " |", "|---|" + "---:|" * len(COLUMNS)]
    best = {key: pick(m["metrics"][convention][horizon][key] for m in models.values()) for key, _, pick in COLUMNS}
    for arch, m in models.items():
        values = m["metrics"][convention][horizon]
        cells = [f"**{_fmt(values[k], k)}**" if values[k] == best[k] else _fmt(values[k], k) for k, _, _ in COLUMNS]
        name = f"{arch} (floor)" if arch in results["floors"] else arch
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def summary_table(results: dict, convention: str = "at", key: str = "mae") -> str:
    """Every model x every horizon for one metric; the best per horizon in bold (the headline view)."""
    horizons = list(map(str, results["horizons_ms"]))
    rows = ["| Model | " + " | ".join(f"{h} ms" for h in horizons) + " |", "|---|" + "---:|" * len(horizons)]
    pick = {k: p for k, _, p in COLUMNS}[key]
    best = {h: pick(m["metrics"][convention][h][key] for m in results["models"].values()) for h in horizons}
    for arch, m in results["models"].items():
        values = [m["metrics"][convention][h][key] for h in horizons]
        cells = [f"**{_fmt(v, key)}**" if v == best[h] else _fmt(v, key) for v, h in zip(values, horizons)]
        rows.append(f"| {arch}{' (floor)' if arch in results['floors'] else ''} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def ablation_table(results: dict, convention: str = "avg") -> str:
    variants = results["ablations"]
    head = "| Horizon (ms) | " + " | ".join(f"{v} MAE | {v} RMSE" for v in variants) + " |"
    rows = [head, "|---:|" + "---:|" * (2 * len(variants))]
    for h in map(str, results["horizons_ms"]):
        values = {v: results["models"][v]["metrics"][convention][h] for v in variants}
        cells = []
        for key in ("mae", "rmse"):
            best = min(values[v][key] for v in variants)
            cells.append({v: (f"**{values[v][key]:.3f}**" if values[v][key] == best else f"{values[v][key]:.3f}")
                          for v in variants})
        rows.append(f"| {h} | " + " | ".join(f"{cells[0][v]} | {cells[1][v]}" for v in variants) + " |")
    return "\n".join(rows)


def ranking(results: dict, convention: str = "at", key: str = "mae") -> dict[str, list[str]]:
    """Per horizon, architectures from best to worst."""
    return {h: sorted(results["models"], key=lambda a: results["models"][a]["metrics"][convention][h][key])
            for h in map(str, results["horizons_ms"])}


def _figures(results: dict, out: Path) -> list[str]:
    models, horizons = results["models"], list(map(str, results["horizons_ms"]))
    names = list(models)
    colours = {a: plt.cm.tab20(i / max(1, len(names) - 1)) for i, a in enumerate(names)}

    fig, axes = plt.subplots(len(horizons), 1, figsize=(10, 2.2 * len(horizons)), sharex=True)
    for ax, h in zip(axes, horizons):
        true = next(iter(models.values()))["plot"][h]["true"]
        ax.plot(true, color="black", linewidth=2.0, label="True")
        for arch in names:
            ax.plot(models[arch]["plot"][h]["pred"], color=colours[arch], linewidth=0.9, label=arch)
        ax.set_ylabel("knee (deg)")
        ax.set_title(f"{h} ms ahead", fontsize=9)
    axes[-1].set_xlabel("forecast index (every 5 ms along one test stretch)")
    axes[0].legend(ncol=4, fontsize=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(out / "pred_vs_true.png", dpi=56)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(10, 4))
    width = 0.8 / len(names)
    for i, arch in enumerate(names):
        ax.bar([j + i * width for j in range(len(horizons))], [models[arch]["metrics"]["at"][h]["mape"] for h in horizons],
               width, color=colours[arch], label=arch)
    ax.set_xticks([j + 0.4 - width / 2 for j in range(len(horizons))], [f"{h} ms" for h in horizons])
    ax.set_ylabel("MAPE (fraction, at step h)")
    ax.set_yscale("log")
    ax.legend(ncol=4, fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "mape.png", dpi=80)
    plt.close(fig)

    trained = [a for a in names if a not in results["floors"]]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    ax.barh(trained, [models[a]["inference"]["median_ms"] for a in trained], color=[colours[a] for a in trained])
    ax.set_xlabel(f"batch-1 inference, median ms (PyTorch eager, {results['machine']['threads']} thread(s))")
    fig.tight_layout()
    fig.savefig(out / "inference_time.png", dpi=80)
    plt.close(fig)
    return ["pred_vs_true.png", "mape.png", "inference_time.png"]


def write_report(results: dict, out_dir: str | Path) -> Path:
    """Write results.json, report.md and the figures into `out_dir`; returns the Markdown path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, separators=(",", ":")))  # compact: docs/ keeps it
    figures = _figures(results, out)
    data = results["data"]
    lines = [
        f"# kneecast experiment: {data['source']}",
        "",
        f"Data: {data['source']} ({results['schema']} schema), protocol `{data['protocol']}`, subjects "
        f"{', '.join(data['subjects'])}; windows train/val/test {data['windows']['train']}/{data['windows']['val']}/"
        f"{data['windows']['test']}. Machine: {results['machine']['cpu']}, torch {results['machine']['torch']}, "
        f"{results['machine']['threads']} thread(s). This invocation took {results['wall_seconds_this_invocation'] / 60:.1f} min.",
        "",
        "## What was reduced against the paper",
        "",
        *[f"- {r}" for r in results["reductions"]],
        "",
        f"Floors (no parameters): {', '.join(results['floors']) or 'none'}. MAPE is a fraction with the "
        "denominator guarded at 1 degree (training/evaluate.py).",
        "",
    ]
    lines += ["## Headline: MAE (deg) at forecast step h", "", summary_table(results, "at", "mae"), "",
              "## MAE (deg) averaged over steps 1..h", "", summary_table(results, "avg", "mae"), ""]
    for convention, words in CONVENTIONS.items():
        lines += [f"## Results per horizon, {words}", ""]
        for h in map(str, results["horizons_ms"]):
            lines += [f"### {h} ms", "", horizon_table(results, h, convention), ""]
    if len(results["ablations"]) > 1:
        lines += ["## Ablation (MAE / RMSE in degrees, averaged over steps 1..h, as the paper's ablation table)", "",
                  ablation_table(results, "avg"), ""]
    lines += ["## Training and inference", "", "| Model | Params | Epochs | Best val MSE | Train (s) | Batch-1 median (ms) |",
              "|---|---:|---:|---:|---:|---:|"]
    for arch, m in results["models"].items():
        best_run = m["training"]["runs"][m["training"]["best_run"]]
        lines.append(f"| {arch} | {m['params']} | {best_run['epochs']} | {m['training']['best_val_loss']:.4f} | "
                     f"{m['train_seconds']:.0f} | {m['inference']['median_ms']:.2f} |")
    lines += ["", "## Figures", "", *[f"![{f}]({f})" for f in figures], ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
