"""`kneecast export` (checkpoint -> model-repository folder) and `kneecast model` (the bundled model)."""

from __future__ import annotations

import argparse

# The pyproject extra each subcommand needs (kneecast/cli.py hides a command whose extra is missing).
EXTRAS = {"export": "train", "model": "train"}


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("export", help="export a checkpoint to ONNX (fp32 + int8) with its manifest",
                              description="Write model.onnx, model.int8.onnx and manifest.json into OUT "
                                          "(models/<name>/<version>/), checked for parity on evaluation windows.")
    p.add_argument("checkpoint", help="checkpoint written by `kneecast train`")
    p.add_argument("--out", required=True, help="models/<name>/<version>/ folder to write")
    p.add_argument("--name", default=None, help="model name (default: the architecture)")
    p.add_argument("--version", type=int, default=None, help="version number (default: OUT's folder name)")
    p.add_argument("--int8", action=argparse.BooleanOptionalAction, default=True, help="also write the int8 variant")
    p.add_argument("--int8-method", choices=("dynamic", "static"), default="static",
                   help="dynamic (weights only) or static (activations calibrated on training windows)")
    p.add_argument("--int8-keep-fp32", default=None, metavar="RULES",
                   help="static int8: comma-separated rules whose nodes stay fp32 (default: all of "
                        "embeddings_and_head,concat_input,activation_product; 'none' for none; docs/performance.md)")
    p.add_argument("--strict", action="store_true",
                   help="refuse to export a model worse than a floor (persistence, constant velocity) at any horizon "
                        "on its own validation data (without it: a warning, recorded in the manifest's "
                        "metrics.validation.worse_than_floor)")
    p.add_argument("--exporter", choices=("dynamo", "torchscript"), default="dynamo")
    p.add_argument("--opset", type=int, default=18)
    p.add_argument("--data", nargs="+", default=None,
                   help="where the checkpoint's recordings are now, if they moved (default: as recorded at training; "
                        "every other data setting always comes from the checkpoint)")
    p.set_defaults(handler=_export)

    m = subparsers.add_parser("model", help="rebuild the bundled default model bit-for-bit",
                              description="Train FocalGatedNet (compact) on the fixed-seed synthetic benchmark "
                                          "and export it (fp32 + int8) with its manifest. Same output every run.")
    m.add_argument("--out", default="models/focalgatednet/1", help="folder to write (default models/focalgatednet/1)")
    m.add_argument("--checkpoint", default=None, help="also keep the trained checkpoint here")
    m.add_argument("--epochs", type=int, default=None, help="override the recipe (a quick development build)")
    m.add_argument("--max-train-windows", type=int, default=None, help="override the recipe's windows per epoch")
    m.add_argument("--no-progress", action="store_true")
    m.set_defaults(handler=_model)


def _export(args: argparse.Namespace) -> int:
    import sys
    from dataclasses import replace

    from kneecast.export.artifact import export_checkpoint, windows_from_dataset
    from kneecast.export.quantize import StaticOptions
    from kneecast.training.checkpoint import Checkpoint

    try:
        options = StaticOptions() if args.int8_keep_fp32 is None else StaticOptions(keep_fp32=tuple(
            r.strip() for r in args.int8_keep_fp32.split(",") if r.strip() and r.strip() != "none"))
    except ValueError as error:
        raise SystemExit(f"kneecast export: --int8-keep-fp32: {error}") from None

    checkpoint = Checkpoint.load(args.checkpoint)
    moved = replace(checkpoint.data, data=tuple(args.data)) if args.data and checkpoint.data else None
    try:  # the evaluation split the checkpoint was tested on, rebuilt from its data configuration
        dataset = checkpoint.rebuild_dataset(moved)
    except ValueError as error:
        raise SystemExit(f"kneecast export: {args.checkpoint}: {error}") from None
    if "validation" not in checkpoint.metrics:  # written before train compared with the floors: compare now
        from kneecast.training.evaluate import against_floors

        checkpoint.metrics["validation"] = against_floors(checkpoint.build_model(), dataset, "val", limit=1024)
    worse = checkpoint.metrics["validation"]["worse_than_floor"]
    for w in worse:
        print(f"WARNING: {checkpoint.arch} IS WORSE THAN {w['floor'].upper()} AT {w['horizon_ms']} MS ON ITS OWN VALIDATION "
              f"DATA ({w['model_mae_deg']:.3f} vs {w['floor_mae_deg']:.3f} deg MAE)", file=sys.stderr)
    if worse and args.strict:
        raise SystemExit(f"kneecast export: --strict: {args.checkpoint} is worse than a floor at "
                         f"{len(worse)} (horizon, floor) pair(s) on its validation data; nothing written")
    manifest = export_checkpoint(checkpoint, args.out, windows_from_dataset(dataset), name=args.name, version=args.version,
                                 int8=args.int8, int8_method=args.int8_method, int8_options=options, exporter=args.exporter, opset=args.opset)
    _print_summary(manifest, args.out)
    return 0


def _model(args: argparse.Namespace) -> int:
    import time

    from kneecast.export.bundled import build_bundled, recipe_from_args

    started = time.perf_counter()
    manifest = build_bundled(args.out, recipe_from_args(args), args.checkpoint, progress=not args.no_progress)
    _print_summary(manifest, args.out)
    print(f"built in {time.perf_counter() - started:.0f} s")
    return 0


def _print_summary(manifest: dict, out: str) -> None:
    files = ", ".join(f"{v}: {f['path']} {f['bytes'] / 1e6:.2f} MB sha256 {f['sha256'][:12]}" for v, f in manifest["files"].items())
    print(f"{manifest['name']} v{manifest['version']} -> {out}: {manifest['parameters']} parameters; {files}")
    print(f"parity: max |onnx - torch| = {manifest['parity']['max_abs_diff_deg']:.2e} deg on {manifest['parity']['windows']} windows")
    if "quantization" in manifest:
        deltas = {h: v["mae_delta_deg"] for h, v in manifest["quantization"]["accuracy"]["per_horizon_ms"].items()}
        print(f"int8 MAE - fp32 MAE per horizon (ms: deg): {deltas}")
