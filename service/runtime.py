"""What one running service holds: settings, the served model, its engine and metrics, the open sessions.

Also the request rules that streaming and /predict share (horizons, channel mapping), so both
routes refuse the same things with the same codes.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from .engine import InferenceEngine
from .metrics import Metrics
from .protocol import DEFAULT_HORIZONS_MS, Limits, ProtocolError
from .repository import LoadedModel
from .settings import Settings


class Runtime:
    def __init__(self, settings: Settings, model: LoadedModel):
        self.settings, self.model = settings, model
        self.metrics = Metrics(model.name, model.version, model.variant)
        self.engine = InferenceEngine(
            model, self.metrics, settings.max_batch, settings.max_queue_delay_ms / 1000, settings.inference_workers
        )
        self.sessions: set = set()  # stream.Session objects
        self.draining = False
        self.limits = Limits(
            max_message_bytes=settings.max_message_bytes,
            max_frames_per_message=settings.max_frames_per_message,
            idle_timeout_s=settings.idle_timeout_s,
            max_gap_frames=settings.max_gap_frames,
            max_sessions=settings.max_sessions,
        )

    @property
    def ready(self) -> bool:
        return self.engine.ready and not self.draining

    def startup(self) -> None:
        """Warm up, then start the worker: only then is the service ready."""
        self.engine.warmup(self.settings.warmup_runs)
        self.engine.start()

    async def drain(self) -> None:
        """Graceful shutdown of the streaming side: every session sends what is in flight, then closes 1001."""
        self.draining = True
        sessions = list(self.sessions)
        if sessions:
            await asyncio.gather(*(s.close_going_away(self.settings.shutdown_grace_s) for s in sessions), return_exceptions=True)

    def horizon_indices(self, horizons_ms: list[float] | None) -> tuple[list[float], np.ndarray]:
        """Requested horizons (or the default) -> (their ms values, output column indices)."""
        available = self.model.horizons_ms
        if horizons_ms is None:
            chosen = [h for h in DEFAULT_HORIZONS_MS if any(math.isclose(h, a) for a in available)] or [available[-1]]
        else:
            chosen = horizons_ms
        indices = []
        for h in chosen:
            match = [i for i, a in enumerate(available) if math.isclose(h, a, rel_tol=1e-9, abs_tol=1e-6)]
            if not match:
                raise ProtocolError(
                    "unsupported_horizon",
                    f"horizon {h:g} ms is not forecast by {self.model.name}; it has {available[0]:g}..{available[-1]:g} ms "
                    f"in steps of {1000 / self.model.sample_rate_hz:g} ms",
                )
            indices.append(match[0])
        return [float(available[i]) for i in indices], np.asarray(indices, dtype=np.intp)

    def channel_order(self, channels: list[str] | None) -> np.ndarray | None:
        """Client channel order -> index array mapping it to model order (None if already model order)."""
        names = self.model.channel_names
        if channels is None or channels == names:
            return None
        seen = set()
        for name in channels:
            if name not in names:
                raise ProtocolError("unknown_channel", f"unknown channel {name!r}; the model's channels are {names}")
            if name in seen:
                raise ProtocolError("duplicate_channel", f"channel {name!r} is listed twice")
            seen.add(name)
        missing = [n for n in names if n not in seen]
        if missing:
            raise ProtocolError("missing_channel", f"channels missing from start.channels: {missing}")
        position = {name: i for i, name in enumerate(channels)}
        return np.asarray([position[name] for name in names], dtype=np.intp)
