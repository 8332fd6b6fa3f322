"""Parameter counts and batch-1 CPU latency of the attention models, eager PyTorch and onnxruntime.

    python -m training.models.bench [--preset compact] [--threads 2] [--runs 300] [ARCH ...]

Median and minimum over `--runs` calls on the paper's window shape (128 in, 64 label, 100 out, 40 channels).
"""

from __future__ import annotations

import argparse
import io
import statistics
import time
import warnings

import torch

from kneecast.gait.windows import WindowSpec
from kneecast.training.zoo import ABLATIONS, ModelShape, build

ATTENTION_MODELS = (*ABLATIONS, "informer", "autoformer")


def latency_ms(fn, runs: int) -> tuple[float, float]:
    """(median, minimum) in ms; on a shared machine the minimum is the closest to the unloaded cost."""
    for _ in range(max(5, runs // 20)):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times), 1e3 * min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("arch", nargs="*", default=list(ATTENTION_MODELS))
    parser.add_argument("--preset", default="compact")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--runs", type=int, default=300)
    parser.add_argument("--no-onnx", action="store_true", help="eager PyTorch only")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    shape = ModelShape(WindowSpec(), n_channels=40, target_index=39)
    x = torch.randn(1, shape.spec.seq_len, shape.n_channels)
    print(f"{'arch':<24} {'preset':<8} {'params':>11}  eager ms median/min  ort ms median/min")
    for name in args.arch:
        model = build(name, shape, preset=args.preset).eval()
        params = sum(p.numel() for p in model.parameters())
        with torch.inference_mode():
            eager = latency_ms(lambda: model(x), args.runs)
        ort = (float("nan"), float("nan"))
        if not args.no_onnx:
            import onnxruntime as ort

            buffer = io.BytesIO()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                torch.onnx.export(model, x, buffer, opset_version=17, dynamo=False, input_names=["x"],
                                  dynamic_axes={"x": {0: "batch"}})
            options = ort.SessionOptions()
            options.intra_op_num_threads = args.threads
            session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])
            feed = {"x": x.numpy()}
            ort = latency_ms(lambda: session.run(None, feed), args.runs)
        print(f"{name:<24} {args.preset:<8} {params:>11,}  {eager[0]:>8.2f} / {eager[1]:<8.2f}  {ort[0]:>7.3f} / {ort[1]:<7.3f}",
              flush=True)


if __name__ == "__main__":
    main()
