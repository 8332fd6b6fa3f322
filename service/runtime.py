"""What one running service holds: settings, the served models (each with its engine), metrics, sessions.

Also the request rules that streaming and the HTTP routes share (model choice, horizons, channel
mapping), so every transport refuses the same things with the same codes.
"""

from __future__ import annotations

import asyncio
import math

import numpy as np

from kneecast.gait.transforms import StreamTransform, build_stream_transform
from kneecast.manifest import MANIFEST_FILE
from kneecast.protocol import DEFAULT_HORIZONS_MS, Limits, ProtocolError

from .engine import InferenceEngine, Inferred, load_model
from .metrics import Metrics
from .repository import LoadedModel, ModelArtifactError, ModelRepository
from .settings import BUNDLED_DEFAULT_MODEL, Settings, parse_model_ref, resolve_serving


def load_models(settings: Settings) -> list[LoadedModel]:
    """The models `--model` names (each NAME[:VERSION]), else every model of the repository at its
    highest version; raises ModelArtifactError for the first one that cannot be served."""
    try:
        refs = [parse_model_ref(ref) for ref in settings.model]
    except ValueError as error:
        raise ModelArtifactError(f"--model: {error}") from None
    if not refs:
        refs = [(name, None) for name in ModelRepository(settings.model_repository).names()]
        if not refs:
            raise ModelArtifactError(f"{settings.model_repository}: the model repository holds no model")
    return [load_model(settings, name, version) for name, version in refs]


class ModelRuntime:
    """One served model: the verified artifact, its engine and metrics, and its request rules."""

    def __init__(self, model: LoadedModel, settings: Settings, metrics: Metrics):
        self.model = model
        self.serving = resolve_serving(settings, model.serving)
        self.metrics = metrics.for_model(model.name, model.version, model.variant, model.runtime)
        serving = self.serving
        self.preprocessing = model.manifest.preprocessing
        self.new_transform()  # a bad preprocessing spec refuses the start, like any bad artifact
        self.engine = InferenceEngine(model, self.metrics, serving.max_batch, serving.max_queue_delay_ms / 1000, serving.inference_workers)

    def __str__(self) -> str:
        return f"{self.model.name!r} version {self.model.version}"

    def new_transform(self) -> StreamTransform | None:
        """A fresh instance of the manifest's `preprocessing` (the transform training applied to the
        recordings), for one stream; None when the model takes raw frames."""
        if not self.preprocessing:
            return None
        try:
            return build_stream_transform(self.preprocessing, self.model.channel_names)
        except (ValueError, KeyError, TypeError) as error:
            raise ModelArtifactError(f"{self.model.path.parent / MANIFEST_FILE}: invalid preprocessing: {error}") from None

    async def infer(self, windows: np.ndarray) -> Inferred:
        """Whole windows from /predict or KServe: each passes the preprocessing on its own (filters
        started at its first frame, as after a stream's reset), off the event loop, then the engine."""
        if self.preprocessing:
            windows = await asyncio.to_thread(self.preprocess_windows, windows)
        return await self.engine.infer(windows)

    def preprocess_windows(self, windows: np.ndarray) -> np.ndarray:
        transform = self.new_transform()
        filtered = []
        for window in windows:
            transform.reset()
            filtered.append(transform.apply(window))
        return np.stack(filtered)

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
                    loc=["horizons_ms"],
                )
            indices.append(match[0])
        return [float(available[i]) for i in indices], np.asarray(indices, dtype=np.intp)

    def interval_half_widths(self, coverages: list[float] | None, columns: np.ndarray) -> np.ndarray:
        """The manifest's calibrated half widths [coverages, horizons] at these output columns; a
        coverage the manifest did not calibrate is refused, naming those it did."""
        if not coverages:
            return np.zeros((0, len(columns)))
        intervals = self.model.manifest.intervals
        calibrated = intervals.half_width_deg if intervals else {}
        rows = []
        for c in coverages:
            key = f"{c:g}"
            if key not in calibrated:
                have = ", ".join(calibrated) or "none (exported before intervals were calibrated)"
                raise ProtocolError("unsupported_interval", f"{self.model.name} has no calibrated {c:g} interval; it has {have}",
                                    loc=["intervals"])  # fmt: skip
            rows.append(np.asarray(calibrated[key])[columns])
        return np.stack(rows)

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


class Runtime:
    def __init__(self, settings: Settings, models: list[LoadedModel]):
        self.settings = settings
        self.metrics = Metrics()
        self.models = [ModelRuntime(model, settings, self.metrics) for model in models]
        self.default = self.find_default()
        self.sessions: set = set()  # stream.Session objects
        self.draining = False
        self.limits = Limits(
            max_message_bytes=settings.max_message_bytes,
            max_frames_per_message=settings.max_frames_per_message,
            idle_timeout_s=settings.idle_timeout_s,
            max_gap_frames=settings.max_gap_frames,
            max_sessions=settings.max_sessions,
        )

    def find_default(self) -> ModelRuntime | None:
        """`--default-model`, else the only model, else the bundled demonstration model when it is among
        those served (so `make serve` answers unnamed requests); None otherwise (requests must name one)."""
        if self.settings.default_model is None:
            if len(self.models) == 1:
                return self.models[0]
            bundled = [s for s in self.models if s.model.name == BUNDLED_DEFAULT_MODEL]
            return max(bundled, key=lambda s: s.model.version) if bundled else None
        try:
            return self.pick(*parse_model_ref(self.settings.default_model))
        except (ValueError, ProtocolError) as error:
            raise ModelArtifactError(f"--default-model {self.settings.default_model}: {error}") from None

    def pick(self, name: str | None = None, version: int | None = None) -> ModelRuntime:
        """The served model a request names (the highest served version of `name` when no version);
        the default when it names none. ProtocolError("unknown_model") lists what is served."""
        if name is None:
            if self.default is None:
                raise ProtocolError("unknown_model", f"this server serves several models and has no default; name one of {self.served()}")
            name = self.default.model.name
            version = self.default.model.version if version is None else version
        matches = [s for s in self.models if s.model.name == name and version in (None, s.model.version)]
        if not matches:
            at = f" version {version}" if version is not None else ""
            raise ProtocolError("unknown_model", f"model {name!r}{at} is not served; this server serves {self.served()}")
        return max(matches, key=lambda s: s.model.version)

    def served(self) -> str:
        return ", ".join(str(s) for s in self.models)

    @property
    def ready(self) -> bool:
        return all(self.model_ready(s) for s in self.models)

    def model_ready(self, served: ModelRuntime) -> bool:
        return served.engine.ready and not self.draining

    def startup(self) -> None:
        """Warm every model up, then start its workers: only then is the service ready."""
        for served in self.models:
            served.engine.warmup(self.settings.warmup_runs)
            served.engine.start()

    def stop(self) -> None:
        for served in self.models:
            served.engine.stop()

    async def drain(self) -> None:
        """Graceful shutdown of the streaming side: every session sends what is in flight, then closes 1001."""
        self.draining = True
        sessions = list(self.sessions)
        if sessions:
            await asyncio.gather(*(s.close_going_away(self.settings.shutdown_grace_s) for s in sessions), return_exceptions=True)
