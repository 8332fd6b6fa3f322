"""Checkpoints: everything export needs to rebuild a trained model without the training code's state.

A checkpoint holds the architecture name, preset and config overrides (enough to rebuild the module
through the zoo), the weights, the normaliser fitted on training frames, the channel schema, the window
spec, a summary of the training data and the evaluation metrics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from kneecast.gait.schema import ChannelSchema
from kneecast.gait.windows import Normalizer, WindowSpec
from kneecast.training.zoo import ModelShape, build


@dataclass
class Checkpoint:
    arch: str
    preset: str
    overrides: dict
    schema: ChannelSchema
    spec: WindowSpec
    normalizer: Normalizer
    state_dict: dict
    data_summary: dict = field(default_factory=dict)  # source, subjects, windows per split, seed
    metrics: dict = field(default_factory=dict)  # evaluation figures per horizon (degrees)

    @property
    def shape(self) -> ModelShape:
        return ModelShape(self.spec, self.schema.n_channels, self.schema.target_index)

    def build_model(self) -> torch.nn.Module:
        """The trained module in eval mode."""
        model = build(self.arch, self.shape, preset=self.preset, **self.overrides)
        model.load_state_dict(self.state_dict)
        return model.eval()

    def save(self, path: str | Path) -> None:
        payload = {
            "format": 1,
            "arch": self.arch,
            "preset": self.preset,
            "overrides": self.overrides,
            "schema": self.schema.to_dict(),
            "spec": asdict(self.spec),
            "normalizer": self.normalizer.to_dict(),
            "state_dict": self.state_dict,
            "data_summary": self.data_summary,
            "metrics": self.metrics,
        }
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        torch.save(payload, path)

    @classmethod
    def load(cls, path: str | Path) -> "Checkpoint":
        payload = torch.load(path, map_location="cpu", weights_only=False)
        if payload.get("format") != 1:
            raise ValueError(f"{path}: not a kneecast checkpoint (format {payload.get('format')!r})")
        return cls(
            arch=payload["arch"],
            preset=payload["preset"],
            overrides=payload["overrides"],
            schema=ChannelSchema.from_dict(payload["schema"]),
            spec=WindowSpec(**payload["spec"]),
            normalizer=Normalizer.from_dict(payload["normalizer"]),
            state_dict=payload["state_dict"],
            data_summary=payload["data_summary"],
            metrics=payload["metrics"],
        )
