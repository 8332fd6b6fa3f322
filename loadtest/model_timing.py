"""`kneecast bench`: model inference time on this CPU, the one place models are timed.

It checks the paper's 2.98 ms at batch 1. Two models side by side in one run: the `paper` preset
(d_model 512, 8 heads, 3+2 layers, d_ff 2048; untrained weights, which cost exactly what trained ones
do) and the bundled model. Each runs under every runtime and precision the service can serve
(`served`: onnxruntime fp32 and int8; with the openvino extra, OpenVINO fp32, bf16 and int8; the
paper preset is exported and quantised in a temp folder with the export package's own functions, so
it is the same graph the service would serve) and as peers the service does not serve (PyTorch eager,
what the paper's code does; onnxruntime's transformer optimizer; dynamic int8; OpenVINO int8 from
NNCF; with `int8_sweep`, the static int8 options export/quantize.py chose between). Every variant
computes the same thing: raw window in, degrees out, normalisation included. Each row also has the
floor its precision allows (loadtest/roofline.py: the time this machine's GEMM kernels take for the
model's matrix products alone, at the model's own shapes). `archs` adds zoo architectures (untrained,
at `preset`) as PyTorch eager and onnxruntime fp32.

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

from kneecast.loadtest.report import cpu_label, fmt, machine, write_json
from kneecast.loadtest.roofline import FLOOR_KERNELS, FLOOR_REPEATS, GEMM_SHAPE, floors_ms, flops_per_window, gemm_peaks

PAPER_CLAIM_MS = 2.98  # FocalGatedNet's average inference time in the paper (a desktop GPU)
BLOCK = 50  # timed runs per variant per round
DEFAULT_BATCHES = (8,)  # docs/performance.md's batch-8 throughput column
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
    precision: str = "fp32"  # what its matrix products compute in: fp32, int8 or bf16 (picks its floor's kernels)
    served: bool = True  # whether `kneecast serve` can serve it (False: a peer, for comparison)
    graph: Path | None = None  # the model's fp32 ONNX file: its FLOPs and its matrix products' shapes
    gflop: float | None = None  # FLOPs per window from the graph, GFLOP
    floor_ms: float | None = None  # its matrix products alone, at its shapes, in its precision (roofline.py)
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
    variants = [Variant(label, runtime, torch_runner(graph, threads), params, served=False)]
    if threads > 1:
        variants.append(Variant(label, "pytorch eager fp32, 1 thread", torch_runner(graph, 1), params, served=False))
    return variants


def openvino_runner(path: Path, variant: str, threads: int):
    """OpenVINO exactly as `kneecast serve --runtime openvino` runs it (one engine worker)."""
    from kneecast.service.backends import OpenVINOBackend

    return OpenVINOBackend(path, variant, threads, workers=1).run


def openvino_variants(label: str, params: int, fp32: Path, int8: Path | None, threads: int) -> list[Variant]:
    """The variants `--runtime openvino` serves (fp32, bf16 where the CPU has it, the int8 file); none
    without the openvino extra."""
    try:
        import openvino as ov
    except ImportError:
        return []
    variants = [Variant(label, "openvino fp32", openvino_runner(fp32, "fp32", threads), params)]
    if "BF16" in ov.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES"):
        variants.append(Variant(label, "openvino bf16", openvino_runner(fp32, "bf16", threads), params, precision="bf16"))
    if int8 is not None:
        variants.append(Variant(label, "openvino int8 (static)", openvino_runner(int8, "int8", threads), params, precision="int8"))
    return variants


def peer_variants(tmp: Path, label: str, params: int, fp32: Path, heads: int, d_model: int, threads: int,
                  calibration: np.ndarray, int8_sweep: bool) -> list[Variant]:
    """What the service does not serve, for comparison: onnxruntime's transformer optimizer on the fp32
    graph (attention, LayerNorm and GELU fusion), dynamic int8 (batch-dependent), OpenVINO int8 from
    NNCF (transformer preset); with `int8_sweep`, the static QDQ options export/quantize.py chose between."""
    from kneecast.export.quantize import quantize_int8

    stem = tmp / fp32.stem
    fused = stem.with_suffix(".fused.onnx")
    fuse_transformer(fp32, fused, heads, d_model)
    dynamic = stem.with_suffix(".dynamic.onnx")
    quantize_int8(fp32, dynamic, method="dynamic")
    peers = [Variant(label, "onnxruntime fp32, transformer optimizer", ort_runner(fused, threads, "fp32", "all"), params, served=False),
             Variant(label, "onnxruntime dynamic int8 (batch-dependent)", ort_runner(dynamic, threads, "int8"), params,
                     precision="int8", served=False)]
    if int8_sweep:
        for i, (name, options) in enumerate(int8_sweep_options().items()):
            path = stem.with_suffix(f".sweep{i}.onnx")
            quantize_int8(fp32, path, "static", calibration, options)
            peers.append(Variant(label, f"onnxruntime static int8, {name}", ort_runner(path, threads, "int8"), params,
                                 precision="int8", served=False))
    nncf_int8 = nncf_quantize(fp32, stem.with_suffix(".nncf.xml"), calibration)
    if nncf_int8 is not None:
        peers.append(Variant(label, "openvino int8 (NNCF, transformer preset)", openvino_runner(nncf_int8, "int8", threads),
                             params, precision="int8", served=False))
    return peers


def int8_sweep_options() -> dict:
    """The static QDQ design points around the shipped one (export/int8_sweep.py has their accuracy)."""
    from kneecast.export.int8_sweep import OPTIONS, SHIPPED

    return {name: options for name, options in OPTIONS.items() if name != SHIPPED}  # the shipped one is a served row


def fuse_transformer(fp32: Path, out: Path, heads: int, d_model: int) -> None:
    """onnxruntime's transformer optimizer (BERT rules: Attention, SkipLayerNormalization, BiasGelu)."""
    from onnxruntime.transformers import optimizer

    optimizer.optimize_model(str(fp32), model_type="bert", num_heads=heads, hidden_size=d_model, opt_level=1).save_model_to_file(str(out))


def nncf_quantize(fp32: Path, out: Path, calibration: np.ndarray) -> Path | None:
    """OpenVINO int8 by NNCF's post-training quantization (transformer preset); None without nncf."""
    try:
        import nncf
        import openvino as ov
    except ImportError:
        return None
    model = ov.Core().read_model(str(fp32))
    dataset = nncf.Dataset([window[None] for window in calibration])
    quantized = nncf.quantize(model, dataset, model_type=nncf.ModelType.TRANSFORMER, subset_size=len(calibration))
    ov.save_model(quantized, str(out))
    return out


def served_variants(label: str, params: int, fp32: Path, int8: Path | None, threads: int, graph_level: str | None,
                    served_level: str | None = None) -> list[Variant]:
    """Every runtime and precision `kneecast serve` can serve this model with."""
    variants = [Variant(label, "onnxruntime fp32", ort_runner(fp32, threads, "fp32", graph_level or served_level), params)]
    if int8 is not None:
        variants.append(Variant(label, "onnxruntime int8 (static)", ort_runner(int8, threads, "int8", graph_level or served_level),
                                params, precision="int8"))
    return variants + openvino_variants(label, params, fp32, int8, threads)


def exported_variants(tmp: Path, arch: str, preset: str, threads: int, graph_level: str | None,
                      calibration: np.ndarray | None = None, int8_sweep: bool = False) -> list[Variant]:
    """An untrained `arch` at `preset` on the paper's window shape, as PyTorch eager and as onnxruntime
    fp32 exported by the export package; with `calibration`, also int8 (the export's static method),
    every other served runtime and the unserved peers."""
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
    if calibration is None:
        return with_graph([*eager_variants(label, graph, params, threads),
                           Variant(label, "onnxruntime fp32", ort_runner(fp32, threads, "fp32", graph_level), params)], fp32)
    int8 = fp32.with_suffix(".int8.onnx")
    quantize_int8(fp32, int8, "static", calibration)
    config = graph.model.config
    variants = [*eager_variants(label, graph, params, threads), *served_variants(label, params, fp32, int8, threads, graph_level),
                *peer_variants(tmp, label, params, fp32, config.n_heads, config.d_model, threads, calibration, int8_sweep)]
    return with_graph(variants, fp32)


def find_bundled(models_root: Path, name: str = "focalgatednet") -> Path | None:
    versions = [p for p in (models_root / name).glob("*/manifest.json") if p.parent.name.isdigit()]
    return max(versions, key=lambda p: int(p.parent.name)).parent if versions else None


def bundled_variants(tmp: Path, folder: Path, threads: int, graph_level: str | None, calibration: np.ndarray,
                     int8_sweep: bool = False) -> list[Variant]:
    """The bundled model's files as shipped, under every served runtime, and its unserved peers."""
    manifest = json.loads((folder / "manifest.json").read_text())
    names = [c["name"] for c in manifest["channels"]]
    config = manifest.get("config") or {}
    overrides = {k: v for k, v in config.items() if k not in SHAPE_FIELDS}
    graph, params = raw_units(manifest["architecture"], manifest["preset"], overrides, len(names),
                              names.index(manifest["target"]["channel"]), manifest["seq_len"], manifest["label_len"],
                              manifest["pred_len"])
    label = (f"bundled {manifest['name']} v{manifest['version']} ({manifest['preset']} preset, "
             f"{manifest['parameters'] / 1e6:.2f} M params)")
    served_level = (manifest.get("serving") or {}).get("graph_optimization")  # the manifest's policy, as serve reads it
    fp32 = folder / manifest["files"]["fp32"]["path"]
    int8 = folder / manifest["files"]["int8"]["path"] if "int8" in manifest["files"] else None
    model_config = graph.model.config
    variants = [*eager_variants(label, graph, params, threads, "pytorch eager fp32 (same architecture, untrained)"),
                *served_variants(label, params, fp32, int8, threads, graph_level, served_level),
                *peer_variants(tmp, label, params, fp32, model_config.n_heads, model_config.d_model, threads, calibration,
                               int8_sweep)]
    return with_graph(variants, fp32)


def with_graph(variants: list[Variant], fp32: Path) -> list[Variant]:
    """`variants` of the model whose fp32 graph is `fp32`, with its FLOPs per window."""
    gflop = flops_per_window(fp32) / 1e9
    for v in variants:
        v.graph, v.gflop = fp32, gflop
    return variants


def measure_floors(tmp: Path, variants: list[Variant], threads: int) -> dict[str, dict[str, float]]:
    """Each model's floor (ms) per precision its variants compute in, measured once per model and set on
    every variant; {model: {precision: ms}}."""
    models: dict[str, tuple[Path, set[str]]] = {}
    for v in variants:
        models.setdefault(v.model, (v.graph, set()))[1].add(v.precision)
    floors = {model: floors_ms(tmp, graph, threads, tuple(sorted(precisions))) for model, (graph, precisions) in models.items()}
    for v in variants:
        v.floor_ms = floors[v.model].get(v.precision)
    return floors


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
    """One row per variant: latency, batch throughput, ratios to its model's PyTorch eager row and to its
    floor (its matrix products alone, at its precision)."""
    rows = []
    eager = {}
    for v in variants:
        t = np.asarray(v.times_ms)
        per_window = {b: float(np.median(ms)) for b, ms in v.ms_per_window.items()}
        row = {"model": v.model, "runtime": v.runtime, "served": v.served, "precision": v.precision, "params": v.params,
               "gflop_per_window": v.gflop, "runs": int(len(t)),
               "mean_ms": float(t.mean()), "p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
               "min_ms": float(t.min()), "max_ms": float(t.max()), "floor_ms": v.floor_ms,
               "ms_per_window_by_batch": {str(b): ms for b, ms in per_window.items()},
               "batch8_windows_per_s": 1e3 / per_window[8] if 8 in per_window else None}
        base = eager.setdefault(v.model, row)  # each model's first variant: PyTorch eager, `threads` threads
        row["p50_ratio_to_eager"] = row["p50_ms"] / base["p50_ms"]
        row["p99_ratio_to_eager"] = row["p99_ms"] / base["p99_ms"]
        row["p50_ratio_to_floor"] = row["p50_ms"] / v.floor_ms if v.floor_ms else None
        row["vs_paper_2.98ms"] = "faster" if row["p50_ms"] < PAPER_CLAIM_MS else "slower"
        rows.append(row)
    return rows


def verdict(rows: list[dict], cpu: str, threads: int) -> str:
    paper = [r for r in rows if r["model"].startswith("paper preset")]
    served = [r for r in paper if r["served"]] or paper
    best, fastest = min(served, key=lambda r: r["p50_ms"]), min(paper, key=lambda r: r["p50_ms"])
    eager = next(r for r in paper if r["runtime"].startswith("pytorch eager"))
    line = (f"Paper preset at batch 1 on {cpu} ({threads} threads): PyTorch eager p50 {eager['p50_ms']:.2f} ms "
            f"({eager['p50_ms'] / PAPER_CLAIM_MS:.1f}x the paper's {PAPER_CLAIM_MS} ms); the fastest the service serves is "
            f"{best['runtime']} at p50 {best['p50_ms']:.2f} ms / p99 {best['p99_ms']:.2f} ms, "
            + ("within" if best["p50_ms"] <= PAPER_CLAIM_MS else "NOT within") + f" {PAPER_CLAIM_MS} ms")
    if fastest is not best:
        line += f" (fastest peer: {fastest['runtime']}, p50 {fastest['p50_ms']:.2f} ms)"
    floors = {r["precision"]: r["floor_ms"] for r in paper if r["floor_ms"]}
    if floors and best["floor_ms"]:
        precision, floor = min(floors.items(), key=lambda kv: kv[1])
        line += (f". Floor: the paper preset's matrix products alone ({best['gflop_per_window']:.2f} GFLOP per window, at its "
                 f"own shapes) take {floor:.2f} ms in {FLOOR_KERNELS[precision]} on {threads} threads, the fastest kernels "
                 f"measured, so {PAPER_CLAIM_MS} ms is " + ("above that floor: reachable in principle" if floor <= PAPER_CLAIM_MS
                                                             else "below what these kernels reach on this CPU")
                 + f"; the served best is {best['p50_ms'] / best['floor_ms']:.1f}x its own floor ({best['floor_ms']:.2f} ms)")
    line += "."
    bundled = [r for r in rows if r["model"].startswith("bundled") and r["served"]]
    if bundled:
        b = min(bundled, key=lambda r: r["p50_ms"])
        line += (f" The bundled model's fastest served ({b['runtime']}) is p50 {b['p50_ms']:.2f} ms / p99 {b['p99_ms']:.2f} ms, "
                 + ("within" if b["p99_ms"] <= PAPER_CLAIM_MS else "NOT within") + f" {PAPER_CLAIM_MS} ms at p99.")
    return line


def markdown(report: dict) -> str:
    m = report["machine"]
    batches = report["batches"]
    peaks = ", ".join(f"{p} {v / 1e9:.0f} GFLOP/s" for p, v in report["gemm_peaks_flops"].items())
    kernels = ", ".join(f"{p}: {k}" for p, k in report["floor"]["kernels"].items())
    lines = [f"Batch-1 inference, {report['threads']} threads, {report['runs']} timed runs per variant after "
             f"{report['warmup']} warm-up; ms per window at batch {', '.join(map(str, batches))} is the median of "
             f"{report['batch_runs']} interleaved rounds. CPU: {cpu_label(m)}. Floor = {report['floor']['what']} ({kernels}); "
             f"for scale, one {'x'.join(map(str, GEMM_SHAPE))} GEMM runs at {peaks}.", "",
             "| model | runtime | served | p50 ms | p99 ms | mean ms | min ms | p50 / eager | p99 / eager | floor ms | "
             "p50 / floor | batch-8 windows/s |" + "".join(f" ms/window @{b} |" for b in batches),
             "|---|---|:---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|" + "---:|" * len(batches)]
    for r in report["results"]:
        lines.append(f"| {r['model']} | {r['runtime']} | {'yes' if r['served'] else 'no'} | {r['p50_ms']:.2f} | "
                     f"{r['p99_ms']:.2f} | {r['mean_ms']:.2f} | {r['min_ms']:.2f} | {r['p50_ratio_to_eager']:.2f} | "
                     f"{r['p99_ratio_to_eager']:.2f} | {fmt(r['floor_ms'])} | {fmt(r['p50_ratio_to_floor'], 1)} | "
                     f"{fmt(r['batch8_windows_per_s'], 0)} |"
                     + "".join(f" {r['ms_per_window_by_batch'][str(b)]:.2f} |" for b in batches))
    gflop = {r["model"]: r["gflop_per_window"] for r in report["results"] if r["gflop_per_window"]}
    lines += ["", "FLOPs per window (from the graph): " + "; ".join(f"{k}: {v:.3f} GFLOP" for k, v in gflop.items()),
              "", f"Verdict: {report['verdict']}"]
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
          graph_level: str | None = None, int8_sweep: bool = False) -> dict:
    if runs < 1 or warmup < 0 or batch_runs < 1 or threads < 1 or not batches or min(batches) < 1:
        raise SystemExit("kneecast bench: --runs, --batch-runs, --threads and every --batches size must be >= 1, "
                         "--warmup >= 0")
    if graph_level is not None and graph_level not in GRAPH_LEVELS:
        raise SystemExit(f"kneecast bench: --graph-level must be one of {', '.join(GRAPH_LEVELS)}, got {graph_level!r}")
    out_dir.mkdir(parents=True, exist_ok=True)
    windows = sample_windows(64)
    folder = find_bundled(models_root)
    with tempfile.TemporaryDirectory() as tmp:
        # 16 calibration windows: ranges only shift the int8 accuracy, never its speed.
        calibration = windows[:16]
        variants = exported_variants(Path(tmp), "focalgatednet", "paper", threads, graph_level, calibration, int8_sweep)
        if folder is None:
            print(f"note: no bundled model under {models_root}/focalgatednet/; timing the paper preset only")
        else:
            variants += bundled_variants(Path(tmp), folder, threads, graph_level, calibration, int8_sweep)
        for arch in archs:
            variants += exported_variants(Path(tmp), arch, preset, threads, graph_level)
        peaks = gemm_peaks(Path(tmp), threads)
        floors = measure_floors(Path(tmp), variants, threads)
        time_batch_one(variants, windows, runs, warmup)
        time_batches(variants, windows, tuple(batches), batch_runs)
    m = machine()
    rows = results(variants)
    report = {"paper_claim_ms": PAPER_CLAIM_MS, "threads": threads, "runs": runs, "warmup": warmup,
              "batch_runs": batch_runs, "batches": list(batches), "graph_level": graph_level or "as kneecast serve",
              "machine": m, "gemm_peaks_flops": peaks, "floor": {
                  "what": f"the model's matrix products alone, at its own batch-1 shapes, as one graph of GEMMs, best of "
                          f"{FLOOR_REPEATS} runs on {threads} threads",
                  "kernels": {p: FLOOR_KERNELS[p] for p in sorted({p for f in floors.values() for p in f})}, "ms": floors},
              "bundled_model": str(folder) if folder else None,
              "results": rows, "verdict": verdict(rows, m["cpu_model"], threads)}
    write_json(report, out_dir / "bench.json")
    (out_dir / "bench.md").write_text(markdown(report))
    print(markdown(report))
    print(f"reports in {out_dir}/")
    return report
