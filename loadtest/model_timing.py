"""`kneecast bench`: model inference time on this CPU, the one place models are timed.

It checks the paper's 2.98 ms at batch 1. Two models side by side in one run: the `paper` preset
(d_model 512, 8 heads, 3+2 layers, d_ff 2048; untrained weights, which cost exactly what trained ones
do) and the bundled model. Each runs as PyTorch eager fp32 (what the paper's code does) and as the
onnxruntime variants we ship (fp32, int8; the paper preset is exported and quantised in a temp folder
with the export package's own functions, so it is the same graph the service would serve). Every variant computes the same thing: raw window in,
degrees out, normalisation included. `archs` adds zoo architectures (untrained, at `preset`) as
PyTorch eager and onnxruntime fp32, exported the same way.

Timing: `threads` intra-op threads everywhere, warm-up first, then the timed batch-1 runs round-robin
in blocks over all variants, so that background load on a shared machine hits every variant alike;
then the cost per window at each of `batches`, in rounds interleaved over sizes and variants.
onnxruntime runs with the options `kneecast serve` uses by default (no spinning, sequential, the
variant's graph optimisation level), built here from those plain values.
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
DEFAULT_BATCHES = (8,)  # the README's batch-8 throughput column
SHAPE_FIELDS = ("seq_len", "label_len", "pred_len", "n_channels", "target_index")
GRAPH_LEVELS = ("disable", "basic", "extended", "all")
# `kneecast serve`'s default level per variant: the extended/all fusions made the fp32 model slower,
# int8 needs them to turn its quantize/dequantize pairs into int8 kernels.
SERVED_GRAPH_LEVEL = {"fp32": "basic", "int8": "all"}
ATTENTION_BASELINES = ("informer", "autoformer")  # with the zoo's ablations: what `--arch attention` times


@dataclass
class Variant:
    model: str  # which model ("paper preset", "bundled focalgatednet v1")
    runtime: str  # "pytorch eager fp32", "onnxruntime fp32", ...
    run: Callable[[np.ndarray], np.ndarray]  # windows [B, seq_len, C] float32 -> forecast [B, pred_len]
    params: int  # parameter count of the model
    times_ms: list[float] = field(default_factory=list)
    ms_per_window: dict[int, list[float]] = field(default_factory=dict)  # batch size -> one figure per round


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


def session_options(threads: int, graph_level: str):
    """onnxruntime options as `kneecast serve` sets them: `threads` intra-op threads, one inter-op
    thread, sequential, no spinning (a spinning pool burns the core the event loop needs)."""
    import onnxruntime as ort

    levels = dict(zip(GRAPH_LEVELS, (ort.GraphOptimizationLevel.ORT_DISABLE_ALL, ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                                     ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED, ort.GraphOptimizationLevel.ORT_ENABLE_ALL)))
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = levels[graph_level]
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return options


def ort_runner(path: Path, threads: int, variant: str, graph_level: str | None = None):
    """onnxruntime on `path` with `graph_level`, by default the one `kneecast serve` uses for `variant`."""
    import onnxruntime as ort

    options = session_options(threads, graph_level or SERVED_GRAPH_LEVEL[variant])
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
    return RawUnitsModel(model, identity, target_index).eval(), sum(p.numel() for p in model.parameters())


def eager_variants(label: str, graph, params: int, threads: int, runtime: str = "pytorch eager fp32") -> list[Variant]:
    """PyTorch eager on `threads` threads, and on 1 thread as well: on a busy 2-core machine torch's
    OpenMP team of 2 waits at every op for a descheduled thread (measured: p50 48 ms vs 2.3 ms on
    1 thread, same model), so that row shows what the thread setting, not the model, costs."""
    variants = [Variant(label, runtime, torch_runner(graph, threads), params)]
    if threads > 1:
        variants.append(Variant(label, "pytorch eager fp32, 1 thread", torch_runner(graph, 1), params))
    return variants


def exported_variants(tmp: Path, arch: str, preset: str, threads: int, graph_level: str | None,
                      int8_method: str | None = None, calibration: np.ndarray | None = None) -> list[Variant]:
    """An untrained `arch` at `preset` on the paper's window shape, as PyTorch eager and as onnxruntime
    fp32 exported by the export package (and int8, quantised by `int8_method`, when given)."""
    import logging

    from kneecast.export.onnx_export import export_onnx
    from kneecast.export.quantize import quantize_int8
    from kneecast.gait.schema import paper_schema

    logging.getLogger("torch.onnx").setLevel(logging.ERROR)  # exporter chatter about torchvision ops
    schema = paper_schema()
    graph, params = raw_units(arch, preset, {}, schema.n_channels, schema.target_index, 128, 64, 100)
    label = f"{'paper preset' if (arch, preset) == ('focalgatednet', 'paper') else f'{arch} {preset} preset'} " \
            f"({params / 1e6:.2f} M params, untrained)"
    fp32 = tmp / f"{arch}.{preset}.onnx"
    export_onnx(graph, fp32, 128, schema.n_channels)
    variants = [*eager_variants(label, graph, params, threads),
                Variant(label, "onnxruntime fp32", ort_runner(fp32, threads, "fp32", graph_level), params)]
    if int8_method:
        int8 = fp32.with_suffix(".int8.onnx")
        quantize_int8(fp32, int8, method=int8_method, calibration=calibration)
        variants.append(Variant(label, f"onnxruntime int8 ({int8_method})", ort_runner(int8, threads, "int8", graph_level),
                                params))
    return variants


def find_bundled(models_root: Path, name: str = "focalgatednet") -> Path | None:
    versions = [p for p in (models_root / name).glob("*/manifest.json") if p.parent.name.isdigit()]
    return max(versions, key=lambda p: int(p.parent.name)).parent if versions else None


def bundled_variants(folder: Path, threads: int, graph_level: str | None) -> list[Variant]:
    manifest = json.loads((folder / "manifest.json").read_text())
    names = [c["name"] for c in manifest["channels"]]
    config = manifest.get("config") or {}
    overrides = {k: v for k, v in config.items() if k not in SHAPE_FIELDS}
    graph, params = raw_units(manifest["architecture"], manifest["preset"], overrides, len(names),
                              names.index(manifest["target"]["channel"]), manifest["seq_len"], manifest["label_len"],
                              manifest["pred_len"])
    label = (f"bundled {manifest['name']} v{manifest['version']} ({manifest['preset']} preset, "
             f"{manifest['parameters'] / 1e6:.2f} M params)")
    variants = eager_variants(label, graph, params, threads, "pytorch eager fp32 (same architecture, untrained)")
    method = quantization_method(folder)
    served_level = (manifest.get("serving") or {}).get("graph_optimization")  # the manifest's policy, as serve reads it
    for variant, entry in manifest["files"].items():
        name = f"onnxruntime {variant}" + (f" ({method})" if variant == "int8" and method else "")
        runner = ort_runner(folder / entry["path"], threads, variant, graph_level or served_level)
        variants.append(Variant(label, name, runner, params))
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


def time_batch_one(variants: list[Variant], windows: np.ndarray, runs: int, warmup: int) -> None:
    """Batch-1 latency of every variant, timed runs round-robin in blocks of BLOCK."""
    for v in variants:
        for i in range(warmup):
            v.run(windows[i % len(windows)][None])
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


def time_batches(variants: list[Variant], windows: np.ndarray, batches: tuple[int, ...], rounds: int) -> None:
    """Cost per window at each batch size: every round runs every (variant, size) on the same number
    of windows (the largest size), so a burst of background load hits all sizes alike."""
    inputs = {b: np.ascontiguousarray(np.resize(windows, (b, *windows.shape[1:]))) for b in batches}
    for v in variants:
        for b in batches:
            v.run(inputs[b])  # first call at a new batch size allocates
    for _ in range(rounds):
        for v in variants:
            for b in batches:
                calls = max(1, max(batches) // b)
                t0 = time.perf_counter()
                for _ in range(calls):
                    v.run(inputs[b])
                v.ms_per_window.setdefault(b, []).append((time.perf_counter() - t0) * 1e3 / (calls * b))


def results(variants: list[Variant]) -> list[dict]:
    rows = []
    eager = {}
    for v in variants:
        t = np.asarray(v.times_ms)
        per_window = {b: float(np.median(ms)) for b, ms in v.ms_per_window.items()}
        row = {"model": v.model, "runtime": v.runtime, "params": v.params, "runs": int(len(t)),
               "mean_ms": float(t.mean()), "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
               "min_ms": float(t.min()), "max_ms": float(t.max()),
               "ms_per_window_by_batch": {str(b): ms for b, ms in per_window.items()},
               "batch8_windows_per_s": 1e3 / per_window[8] if 8 in per_window else None}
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
    batches = report["batches"]
    lines = [f"Batch-1 inference, {report['threads']} threads, {report['runs']} timed runs per variant after "
             f"{report['warmup']} warm-up; ms per window at batch {', '.join(map(str, batches))} is the median of "
             f"{report['batch_runs']} interleaved rounds. CPU: {m['cpu_model']} ({m['cores']} cores).", "",
             "| model | runtime | p50 ms | p99 ms | mean ms | min ms | p50 / eager | p99 / eager | batch-8 windows/s |"
             + "".join(f" ms/window @{b} |" for b in batches),
             "|---|---|---:|---:|---:|---:|---:|---:|---:|" + "---:|" * len(batches)]
    for r in report["results"]:
        lines.append(f"| {r['model']} | {r['runtime']} | {r['p50_ms']:.2f} | {r['p99_ms']:.2f} | {r['mean_ms']:.2f} | "
                     f"{r['min_ms']:.2f} | {r['p50_ratio_to_eager']:.2f} | {r['p99_ratio_to_eager']:.2f} | "
                     f"{fmt(r['batch8_windows_per_s'], 0)} |"
                     + "".join(f" {r['ms_per_window_by_batch'][str(b)]:.2f} |" for b in batches))
    lines += ["", f"Verdict: {report['verdict']}"]
    return "\n".join(lines) + "\n"


def parse_archs(text: str | None) -> tuple[str, ...]:
    """`--arch` value: comma-separated zoo names; `attention` stands for the paper's attention models
    (the zoo's ablations and the Informer/Autoformer baselines). Unknown names are refused here."""
    from kneecast.training.zoo import ABLATIONS, ARCHITECTURES

    names = [n.strip() for n in (text or "").split(",") if n.strip()]
    archs = tuple(dict.fromkeys(a for n in names for a in ((*ABLATIONS, *ATTENTION_BASELINES) if n == "attention" else (n,))))
    unknown = [a for a in archs if a not in ARCHITECTURES]
    if unknown:
        raise SystemExit(f"kneecast bench: unknown --arch {', '.join(unknown)}; known: {', '.join(ARCHITECTURES)}, attention")
    return archs


def bench(runs: int, warmup: int, batch_runs: int, threads: int, models_root: Path, out_dir: Path,
          batches: tuple[int, ...] = DEFAULT_BATCHES, archs: tuple[str, ...] = (), preset: str = "compact",
          graph_level: str | None = None) -> dict:
    if runs < 1 or warmup < 0 or batch_runs < 1 or threads < 1 or not batches or min(batches) < 1:
        raise SystemExit("kneecast bench: --runs, --batch-runs, --threads and every --batches size must be >= 1, "
                         "--warmup >= 0")
    if graph_level is not None and graph_level not in GRAPH_LEVELS:
        raise SystemExit(f"kneecast bench: --graph-level must be one of {', '.join(GRAPH_LEVELS)}, got {graph_level!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    windows = sample_windows(64)
    folder = find_bundled(models_root)
    with tempfile.TemporaryDirectory() as tmp:
        # 16 calibration windows: ranges only shift the int8 accuracy, never its speed. The paper
        # preset's int8 uses the bundled model's method, so the two int8 rows are alike.
        variants = exported_variants(Path(tmp), "focalgatednet", "paper", threads, graph_level,
                                     quantization_method(folder) or "static", windows[:16])
        if folder is None:
            print(f"note: no bundled model under {models_root}/focalgatednet/; timing the paper preset only")
        else:
            variants += bundled_variants(folder, threads, graph_level)
        for arch in archs:
            variants += exported_variants(Path(tmp), arch, preset, threads, graph_level)
        time_batch_one(variants, windows, runs, warmup)
        time_batches(variants, windows, tuple(batches), batch_runs)
    m = machine()
    rows = results(variants)
    report = {"paper_claim_ms": PAPER_CLAIM_MS, "threads": threads, "runs": runs, "warmup": warmup,
              "batch_runs": batch_runs, "batches": list(batches), "graph_level": graph_level or "as kneecast serve",
              "machine": m, "bundled_model": str(folder) if folder else None,
              "results": rows, "verdict": verdict(rows, m["cpu_model"], threads)}
    write_json(report, out_dir / "bench.json")
    (out_dir / "bench.md").write_text(markdown(report))
    print(markdown(report))
    print(f"reports in {out_dir}/")
    return report
