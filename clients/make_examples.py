"""Write `clients/examples/windows.json` (a POST /predict body) and `kserve_infer.json` (the same
request in the Open Inference Protocol), from a synthetic walking trial so the values look real.

    python -m kneecast.clients.make_examples            # rewrites clients/examples/ (deterministic)
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from kneecast.gait.schema import paper_schema
from kneecast.gait.synth import generate_trials

EXAMPLES = Path(__file__).with_name("examples")
INPUT_NAME = "window"  # the bundled model's input (manifest io.input.name)


def example_windows(n: int = 2, seq_len: int = 128, seed: int = 0) -> np.ndarray:
    """`n` raw windows [n, seq_len, 40] half a stride apart, rounded to 5 decimals."""
    data = generate_trials(subjects=1, minutes=0.1, seed=seed, modes=("levelground",))[0].data
    starts = [1000 + i * 500 for i in range(n)]
    return np.round(np.stack([data[s:s + seq_len] for s in starts]).astype(np.float64), 5)


def main() -> None:
    windows = example_windows()
    assert windows.shape[2] == paper_schema().n_channels
    EXAMPLES.mkdir(exist_ok=True)
    predict = {"windows": windows.tolist(), "horizons_ms": [20, 60, 100]}
    (EXAMPLES / "windows.json").write_text(json.dumps(predict, separators=(",", ":")) + "\n")
    kserve = {"id": "example-1", "inputs": [{"name": INPUT_NAME, "shape": list(windows.shape), "datatype": "FP32",
                                             "data": windows.reshape(-1).tolist()}]}
    (EXAMPLES / "kserve_infer.json").write_text(json.dumps(kserve, separators=(",", ":")) + "\n")
    print(f"wrote {EXAMPLES}/windows.json and kserve_infer.json ({windows.shape})")


if __name__ == "__main__":
    main()
