"""What every model is built from: the data's shape and a config made of shape, preset and overrides.

Its own module so that the models and the zoo both import it and the zoo imports no model eagerly.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from kneecast.gait.windows import WindowSpec


@dataclass(frozen=True)
class ModelShape:
    """What a model must know about the data: window lengths and which channel is the target."""

    spec: WindowSpec
    n_channels: int
    target_index: int


# Sizes that no architecture scales: the parameter-free floors and the single-size linear models.
UNSIZED_PRESETS = {"compact": {}, "paper": {}}


def make_config(config_cls, shape: ModelShape, presets: dict, preset: str, overrides: dict, **fixed):
    """A model config from the window shape (the fields the config declares), a named preset and field
    overrides, with errors that name the unknown preset or field."""
    if preset not in presets:
        raise ValueError(f"unknown preset {preset!r} for {config_cls.__name__}; known: {', '.join(presets)}")
    known = {f.name for f in fields(config_cls)}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"unknown {config_cls.__name__} field(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    from_shape = dict(seq_len=shape.spec.seq_len, label_len=shape.spec.label_len, pred_len=shape.spec.pred_len,
                      n_channels=shape.n_channels, target_index=shape.target_index)
    config = config_cls(**{k: v for k, v in from_shape.items() if k in known}, **fixed, **presets[preset])
    return replace(config, **overrides)
