"""Checkpoints: everything export needs to rebuild a trained model without the training code's state.

A checkpoint holds the architecture name, preset and config overrides (enough to rebuild the module
through the zoo), the weights, the normaliser fitted on training frames, the channel schema, the window
spec, the data configuration it was trained on (enough to rebuild its test split), a summary of the
training data and the evaluation metrics.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch

from kneecast.gait.schema import ChannelSchema
from kneecast.gait.windows import Normalizer, WindowSpec
from kneecast.training.config import DataConfig
from kneecast.training.models.config import ModelShape
from kneecast.training.zoo import build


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
    data: DataConfig | None = None  # the data it was trained on; None in checkpoints written before it was kept

    @property
    def shape(self) -> ModelShape:
        return ModelShape(self.spec, self.schema.n_channels, self.schema.target_index)

    def build_model(self) -> torch.nn.Module:
        """The trained module in eval mode."""
        model = build(self.arch, self.shape, preset=self.preset, **self.overrides)
        model.load_state_dict(self.state_dict)
        return model.eval()

    def rebuild_dataset(self, data: DataConfig | None = None):
        """The training.data.Dataset this model was trained and tested on, rebuilt from the recorded data
        configuration (`data` replaces it, e.g. with the recordings' new location)."""
        from kneecast.training.data import build_dataset, load_trials

        data = data or self.data
        if data is None:
            raise ValueError("this checkpoint records no data configuration (it predates kneecast keeping one); "
                             "retrain it with `kneecast train`")
        dataset = build_dataset(load_trials(data), self.spec, data, source=self.data_summary.get("source", data.describe()))
        if dataset.schema.names != self.schema.names:
            raise ValueError(f"data {data.describe()!r} has channels {dataset.schema.names}, "
                             f"the checkpoint was trained on {self.schema.names}")
        return dataset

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
            "data": asdict(self.data) if self.data is not None else None,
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
            data=DataConfig(**payload["data"]) if payload.get("data") else None,
        )
