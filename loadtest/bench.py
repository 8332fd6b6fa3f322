"""`kneecast bench`: batch-1 inference time on this CPU, to check the paper's 2.98 ms.

Two models side by side in one run: the `paper` preset (d_model 512, 8 heads, 3+2 layers, d_ff 2048;
untrained weights, which cost exactly what trained ones do) and the bundled model. Each runs as
PyTorch eager fp32 (what the paper's code does) and as the onnxruntime variants we ship (fp32, int8;
the paper preset is exported and quantised in a temp folder with the export package's own functions,
so it is the same graph the service would serve). Every variant computes the same thing: raw window in,
degrees out, normalisation included.

Timing: `threads` intra-op threads everywhere, warm-up first, then the timed runs round-robin in
blocks over all variants, so that background load on a shared machine hits every variant alike.
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from kneecast.loadtest.report import fmt, machine, write_json

PAPER_CLAIM_MS = 2.98  # FocalGatedNet's average inference time in the paper (a desktop GPU)
BLOCK = 50  # timed runs per variant per round
BATCH = 8
SHAPE_FIELDS = ("seq_len", "label_len", "pred_len", "n_channels", "target_index")


@dataclass
class Variant:
    model: str  # which model ("paper preset", "bundled focalgatednet v1")
    runtime: str  # "pytorch eager fp32", "onnxruntime fp32", ...
    run: Callable[[np.ndarray], np.ndarray]  # windows [B, seq_len, C] float32 -> forecast [B, pred_len]
    times_ms: list[float] = field(default_factory=list)
    batch_s: float = 0.0
    batch_runs: int = 0


def torch_runner(module, threads: int):
    """PyTorch eager; the thread count is process-wide in torch, so each call sets its own."""
    import torch

    module = module.eval()

    def run(windows: np.ndarray) -> np.ndarray:
        if torch.get_num_threads() != threads:
            torch.set_num_threads(threads)
        with torch.inference_mode():
            return module(torch.from_numpy(windows)).numpy()

    return run


def ort_runner(path: Path, threads: int, variant: str):
    """onnxruntime configured exactly as the service configures it for `variant` (its own
    session_options: threads, no spinning, the variant's graph optimisation level)."""
    import onnxruntime as ort

    from kneecast.service.engine import session_options
    from kneecast.service.settings import Settings

    options = session_options(Settings(intra_op_threads=threads, variant=variant))
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    name = session.get_inputs()[0].name
    return lambda windows: session.run(None, {name: windows})[0]


def raw_units(arch: str, preset: str, overrides: dict, n_channels: int, target_index: int, seq_len: int,
              label_len: int, pred_len: int):
    """An untrained zoo model wrapped exactly as `kneecast export` wraps it (raw units in, degrees out)."""
    from kneecast.export.onnx_export import RawUnitsModel
    from kneecast.gait.windows import Normalizer, WindowSpec
    from kneecast.training.zoo import ModelShape, build

    shape = ModelShape(WindowSpec(seq_len=seq_len, label_len=label_len, pred_len=pred_len), n_channels, target_index)
    model = build(arch, shape, preset=preset, **overrides).eval()
    identity = Normalizer(tuple([0.0] * n_channels), tuple([1.0] * n_channels))
    return RawUnitsModel(model, identity, target_index).eval(), model


def paper_variants(tmp: Path, threads: int, method: str, calibration: np.ndarray) -> list[Variant]:
    """The paper preset as PyTorch eager, onnxruntime fp32, and int8 quantised by `method` (the
    bundled model's, so the two int8 rows are alike), calibrated on `calibration` when static."""
    import logging

    from kneecast.export.onnx_export import export_onnx
    from kneecast.export.quantize import quantize_int8
    from kneecast.gait.schema import paper_schema

    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # exporter chatter about torchvision ops
    schema = paper_schema()
    graph, model = raw_units("focalgatednet", "paper", {}, schema.n_channels, schema.target_index, 128, 64, 100)
    label = f"paper preset ({sum(p.numel() for p in model.parameters()) / 1e6:.1f} M params, untrained)"
    fp32, int8 = tmp / "paper.onnx", tmp / "paper.int8.onnx"
    export_onnx(graph, fp32, 128, schema.n_channels)
    quantize_int8(fp32, int8, method=method, calibration=calibration)
    return [Variant(label, "pytorch eager fp32", torch_runner(graph, threads)),
            *single_thread_eager(label, graph, threads),
            Variant(label, "onnxruntime fp32", ort_runner(fp32, threads, "fp32")),
            Variant(label, f"onnxruntime int8 ({method})", ort_runner(int8, threads, "int8"))]


def single_thread_eager(label: str, graph, threads: int) -> list[Variant]:
    """PyTorch eager on 1 thread as well: on a busy 2-core machine torch's OpenMP team of 2 waits at
    every op for a descheduled thread (measured: p50 48 ms vs 2.3 ms on 1 thread, same model), so
    this row shows what the thread setting, not the model, costs."""
    return [Variant(label, "pytorch eager fp32, 1 thread", torch_runner(graph, 1))] if threads > 1 else []


def find_bundled(models_root: Path, name: str = "focalgatednet") -> Path | None:
    versions = [p for p in (models_root / name).glob("*/manifest.json") if p.parent.name.isdigit()]
    return max(versions, key=lambda p: int(p.parent.name)).parent if versions else None


def bundled_variants(folder: Path, threads: int) -> list[Variant]:
    manifest = json.loads((folder / "manifest.json").read_text())
    names = [c["name"] for c in manifest["channels"]]
    config = manifest.get("config") or {}
    overrides = {k: v for k, v in config.items() if k not in SHAPE_FIELDS}
    graph, _ = raw_units(manifest["architecture"], manifest["preset"], overrides, len(names),
                         names.index(manifest["target"]["channel"]), manifest["seq_len"], manifest["label_len"],
                         manifest["pred_len"])
    label = (f"bundled {manifest['name']} v{manifest['version']} ({manifest['preset']} preset, "
             f"{manifest['parameters'] / 1e6:.2f} M params)")
    variants = [Variant(label, "pytorch eager fp32 (same architecture, untrained)", torch_runner(graph, threads)),
                *single_thread_eager(label, graph, threads)]
    method = quantization_method(folder)
    for variant, entry in manifest["files"].items():
        name = f"onnxruntime {variant}" + (f" ({method})" if variant == "int8" and method else "")
        variants.append(Variant(label, name, ort_runner(folder / entry["path"], threads, variant)))
    return variants


def quantization_method(folder: Path | None) -> str | None:
    """How the bundled model's int8 file was made (manifest `quantization.method`)."""
    if folder is None:
        return None
    return (json.loads((folder / "manifest.json").read_text()).get("quantization") or {}).get("method")


def sample_windows(n: int, seq_len: int = 128, seed: int = 0) -> np.ndarray:
    """Real-looking raw windows [n, seq_len, 40] cut from a synthetic walking trial."""
    from kneecast.gait.synth import generate_trials

    data = generate_trials(subjects=1, minutes=0.2, seed=seed, modes=("levelground",))[0].data
    starts = np.linspace(0, len(data) - seq_len, n).astype(int)
    return np.ascontiguousarray(np.stack([data[s:s + seq_len] for s in starts]), dtype=np.float32)


def time_variants(variants: list[Variant], windows: np.ndarray, runs: int, warmup: int, batch_runs: int) -> None:
    for v in variants:
        for i in range(warmup):
            v.run(windows[i % len(windows)][None])
        v.run(windows[:BATCH])
    done = 0
    while done < runs:
        block = min(BLOCK, runs - done)
        for v in variants:
            for i in range(done, done + block):
                x = windows[i % len(windows)][None]
                t0 = time.perf_counter_ns()
                v.run(x)
                v.times_ms.append((time.perf_counter_ns() - t0) / 1e6)
        done += block
    batches = [np.ascontiguousarray(windows[(i * BATCH) % (len(windows) - BATCH):][:BATCH]) for i in range(batch_runs)]
    for v in variants:
        t0 = time.perf_counter()
        for x in batches:
            v.run(x)
        v.batch_s, v.batch_runs = time.perf_counter() - t0, batch_runs


def results(variants: list[Variant]) -> list[dict]:
    rows = []
    eager = {}
    for v in variants:
        t = np.asarray(v.times_ms)
        row = {"model": v.model, "runtime": v.runtime, "runs": int(len(t)), "mean_ms": float(t.mean()),
               "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
               "min_ms": float(t.min()), "max_ms": float(t.max()),
               "batch8_windows_per_s": BATCH * v.batch_runs / v.batch_s if v.batch_s else None}
        base = eager.setdefault(v.model, row)  # each model's first variant: PyTorch eager, `threads` threads
        row["p50_ratio_to_eager"] = row["p50_ms"] / base["p50_ms"]
        row["p99_ratio_to_eager"] = row["p99_ms"] / base["p99_ms"]
        row["vs_paper_2.98ms"] = "faster" if row["p50_ms"] < PAPER_CLAIM_MS else "slower"
        rows.append(row)
    return rows


def verdict(rows: list[dict], cpu: str, threads: int) -> str:
    paper = [r for r in rows if r["model"].startswith("paper preset")]
    best = min(paper, key=lambda r: r["p50_ms"])
    eager = next(r for r in paper if r["runtime"].startswith("pytorch eager"))
    line = (f"Paper preset at batch 1 on {cpu} ({threads} threads): PyTorch eager p50 {eager['p50_ms']:.2f} ms "
            f"({eager['p50_ms'] / PAPER_CLAIM_MS:.1f}x the paper's {PAPER_CLAIM_MS} ms); fastest is {best['runtime']} "
            f"at p50 {best['p50_ms']:.2f} ms / p99 {best['p99_ms']:.2f} ms, "
            + ("within" if best["p50_ms"] <= PAPER_CLAIM_MS else "NOT within") + f" {PAPER_CLAIM_MS} ms.")
    bundled = [r for r in rows if r["model"].startswith("bundled")]
    if bundled:
        b = min(bundled, key=lambda r: r["p50_ms"])
        line += (f" The bundled model's fastest ({b['runtime']}) is p50 {b['p50_ms']:.2f} ms / p99 {b['p99_ms']:.2f} ms, "
                 + ("within" if b["p99_ms"] <= PAPER_CLAIM_MS else "NOT within") + f" {PAPER_CLAIM_MS} ms at p99.")
    return line


def markdown(report: dict) -> str:
    m = report["machine"]
    lines = [f"Batch-1 inference, {report['threads']} threads, {report['runs']} timed runs per variant after "
             f"{report['warmup']} warm-up; batch-8 throughput over {report['batch_runs']} batches. "
             f"CPU: {m['cpu_model']} ({m['cores']} cores).", "",
             "| model | runtime | p50 ms | p99 ms | mean ms | min ms | p50 / eager | p99 / eager | batch-8 windows/s |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in report["results"]:
        lines.append(f"| {r['model']} | {r['runtime']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['mean_ms']:.2f} | "
                     f"{r['min_ms']:.2f} | "
                     f"{r['p50_ratio_to_eager']:.2f} | {r['p99_ratio_to_eager']:.2f} | {fmt(r['batch8_windows_per_s'], 0)} |")
    lines += ["", f"Verdict: {report['verdict']}"]
    return "\n".join(lines) + "\n"


def bench(runs: int, warmup: int, batch_runs: int, threads: int, models_root: Path, out_dir: Path) -> dict:
    if runs < 1 or warmup < 0 or batch_runs < 1 or threads < 1:
        raise SystemExit("kneecast bench: --runs, --batch-runs and --threads must be >= 1, --warmup >= 0")
    out_dir.mkdir(parents=True, exist_ok=True)
    windows = sample_windows(64)
    folder = find_bundled(models_root)
    with tempfile.TemporaryDirectory() as tmp:
        # 16 calibration windows: ranges only shift the int8 accuracy, never its speed
        variants = paper_variants(Path(tmp), threads, quantization_method(folder) or "static", windows[:16])
        if folder is None:
            print(f"note: no bundled model under {models_root}/focalgatednet/; timing the paper preset only")
        else:
            variants += bundled_variants(folder, threads)
        time_variants(variants, windows, runs, warmup, batch_runs)
    m = machine()
    rows = results(variants)
    report = {"paper_claim_ms": PAPER_CLAIM_MS, "threads": threads, "runs": runs, "warmup": warmup,
              "batch_runs": batch_runs, "batch": BATCH, "machine": m, "bundled_model": str(folder) if folder else None,
              "results": rows, "verdict": verdict(rows, m["cpu_model"], threads)}
    write_json(report, out_dir / "bench.json")
    (out_dir / "bench.md").write_text(markdown(report))
    print(markdown(report))
    print(f"reports in {out_dir}/")
    return report
