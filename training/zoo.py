"""The model zoo: one name per architecture, one interface for all of them.

Every model maps a NORMALISED input window [B, seq_len, C] to the NORMALISED future of the target
channel [B, pred_len]. Models that need a decoder input build it from the window themselves (its last
label_len frames followed by pred_len zeros), so training, evaluation and ONNX export treat every
architecture alike. Builders are imported lazily so listing the zoo stays cheap; the models import
`training.models.config`, never the zoo, so there is no import cycle between them.
"""

from __future__ import annotations

import importlib

from kneecast.training.models.config import ModelShape

# name -> "module:builder". A builder is `build_x(shape: ModelShape, preset="compact", **overrides)
# -> torch.nn.Module`; the module exposes `.config` (a dataclass whose fields the overrides replace).
ARCHITECTURES: dict[str, str] = {
    # FocalGatedNet and its ablations (the paper's Table: GLU+DCF, DCF only, GLU only, neither).
    "focalgatednet": "kneecast.training.models.focalgatednet:build_focalgatednet",
    "focalgatednet-dcf-only": "kneecast.training.models.focalgatednet:build_dcf_only",
    "focalgatednet-glu-only": "kneecast.training.models.focalgatednet:build_glu_only",
    "transformer": "kneecast.training.models.focalgatednet:build_transformer",
    # FocalGatedNet as a correction over persistence plus a learned slope (training/models/anchored.py):
    # the variant chosen on validation data, the one served.
    "focalgatednet-anchored-slope": "kneecast.training.models.anchored:build_anchored_slope",
    # The paper's comparison set.
    "informer": "kneecast.training.models.informer:build_informer",
    "autoformer": "kneecast.training.models.autoformer:build_autoformer",
    "lstm": "kneecast.training.models.recurrent:build_lstm",
    "gru": "kneecast.training.models.recurrent:build_gru",
    "dlinear": "kneecast.training.models.linear:build_dlinear",
    "nlinear": "kneecast.training.models.linear:build_nlinear",
    # Floors every model must beat; no parameters.
    "persistence": "kneecast.training.models.floors:build_persistence",
    "constant-velocity": "kneecast.training.models.floors:build_constant_velocity",
}
# The variant the project serves, on every data set: chosen on validation people only, by a rule fixed
# before the runs (docs/report/accuracy.md, "Choosing the served variant"); `kneecast train`'s default.
SERVED = "focalgatednet-anchored-slope"
ABLATIONS = ("focalgatednet", "focalgatednet-dcf-only", "focalgatednet-glu-only", "transformer")
FLOORS = ("persistence", "constant-velocity")


def build(name: str, shape: ModelShape, preset: str = "compact", **overrides):
    """Construct architecture `name` for windows of `shape` (a torch.nn.Module)."""
    try:
        module_name, builder_name = ARCHITECTURES[name].split(":")
    except KeyError:
        raise ValueError(f"unknown architecture {name!r}; known: {', '.join(ARCHITECTURES)}") from None
    builder = getattr(importlib.import_module(module_name), builder_name)
    return builder(shape, preset=preset, **overrides)
