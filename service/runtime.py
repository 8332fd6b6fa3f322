"""What one running service holds: settings, the served models (each with its engine), metrics, sessions.

Also the request rules that streaming and the HTTP routes share (model choice, horizons, channel
mapping), so every transport refuses the same things with the same codes.
"""

from __future__ import annotations

import asyncio
import logging
import math

import numpy as np

from kneecast.gait.transforms import StreamTransform, build_stream_transform
from kneecast.manifest import MANIFEST_FILE
from kneecast.protocol import DEFAULT_HORIZONS_MS, Limits, ProtocolError, RepositoryModel

from .engine import InferenceEngine, Inferred, load_model
from .metrics import Metrics
from .repository import LoadedModel, ModelArtifactError, ModelRepository
from .settings import BUNDLED_DEFAULT_MODEL, Settings, parse_model_ref, resolve_serving

log = logging.getLogger("kneecast.service")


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
        # The repository extension: (name, version) -> (state, reason) for what is not simply served or
        # not loaded: LOADING and UNLOADING while they last, UNAVAILABLE with the reason a load failed.
        self.changes: dict[tuple[str, int], tuple[str, str]] = {}
        self.limits = Limits(
            max_message_bytes=settings.max_message_bytes,
            max_frames_per_message=settings.max_frames_per_message,
            idle_timeout_s=settings.idle_timeout_s,
            max_gap_frames=settings.max_gap_frames,
            max_sessions=settings.max_sessions,
        )

    def find_default(self) -> tuple[str, int | None] | None:
        """(name, pinned version or None) for requests that name no model: `--default-model`, else the
        only model, else the bundled demonstration model when it is among those served (so `make serve`
        answers unnamed requests); None otherwise (requests must name one). Unpinned, the default is the
        name's highest served version, so a version loaded later takes the new sessions."""
        if self.settings.default_model is None:
            names = {s.model.name for s in self.models}
            if len(names) == 1:
                return names.pop(), None
            return (BUNDLED_DEFAULT_MODEL, None) if BUNDLED_DEFAULT_MODEL in names else None
        try:
            ref = parse_model_ref(self.settings.default_model)
            self.pick(*ref)
        except (ValueError, ProtocolError) as error:
            raise ModelArtifactError(f"--default-model {self.settings.default_model}: {error}") from None
        return ref

    def pick(self, name: str | None = None, version: int | None = None) -> ModelRuntime:
        """The served model a request names (the highest served version of `name` when no version);
        the default when it names none. ProtocolError("unknown_model") lists what is served."""
        if name is None:
            if self.default is None:
                raise ProtocolError("unknown_model", f"this server serves several models and has no default; name one of {self.served()}")
            name = self.default[0]
            version = self.default[1] if version is None else version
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

    # --- the model repository while serving (KServe v2 / Triton repository extension) ------------------

    def index(self, ready_only: bool = False) -> list[RepositoryModel]:
        """Every version in the repository, and every one served: READY, LOADING, UNLOADING or UNAVAILABLE."""
        served = {(s.model.name, s.model.version) for s in self.models}
        on_disk = {(name, v) for name, versions in ModelRepository(self.settings.model_repository).list() for v in versions}
        entries = []
        for name, version in sorted(served | on_disk | set(self.changes)):
            state, reason = ("READY", "") if (name, version) in served else self.changes.get((name, version), ("UNAVAILABLE", "not loaded"))
            if not ready_only or state == "READY":
                entries.append(RepositoryModel(name=name, version=str(version), state=state, reason=reason))
        return entries

    def check_control(self) -> None:
        if self.settings.model_control == "none":
            raise ProtocolError("model_control_disabled", "this server was started with --model-control none: its models "
                                "change only by a restart (start it with --model-control explicit to load and unload)")  # fmt: skip

    async def load(self, name: str, version: int | None = None) -> ModelRuntime:
        """Verify, open, warm up and start a version (default: the repository's highest), then serve it:
        new sessions that do not pin a version take it. A version that fails leaves what is served as it
        is and says why in the index (model_load_failed)."""
        self.check_control()
        try:
            versions = ModelRepository(self.settings.model_repository).versions(name)
        except ModelArtifactError as error:
            raise ProtocolError("unknown_model", str(error)) from None
        if not versions:
            raise ProtocolError("unknown_model", f"model {name!r} has no numbered version folder in the repository")
        version = max(versions) if version is None else version
        if version not in versions:
            raise ProtocolError("unknown_model", f"model {name!r} has no version {version} in the repository; it has {versions}")
        for served in self.models:
            if (served.model.name, served.model.version) == (name, version):
                return served  # loaded already: nothing to do
        if self.changes.get((name, version), ("",))[0] in ("LOADING", "UNLOADING"):
            raise ProtocolError("model_busy", f"model {name!r} version {version} is {self.changes[(name, version)][0].lower()} already")
        self.changes[(name, version)] = ("LOADING", "")
        try:
            served = await asyncio.to_thread(self.open_model, name, version)
        except ModelArtifactError as error:
            self.changes[(name, version)] = ("UNAVAILABLE", f"load failed: {error}")
            log.warning("load of %r version %s failed: %s", name, version, error)
            raise ProtocolError("model_load_failed", f"model {name!r} version {version} was not loaded: {error}") from None
        self.models.append(served)
        self.changes.pop((name, version), None)
        log.info("loaded %s", served)
        return served

    def open_model(self, name: str, version: int) -> ModelRuntime:
        """A version made servable off the event loop: verified, opened, warmed up, its workers started."""
        served = ModelRuntime(load_model(self.settings, name, version), self.settings, self.metrics)
        served.engine.warmup(self.settings.warmup_runs)
        served.engine.start()
        return served

    async def unload(self, name: str, version: int | None = None) -> list[ModelRuntime]:
        """Stop serving a version (default: every served version of the model). A session that pinned no
        version and fits the highest version left (same channels, window, rate, preprocessing and
        horizons) goes on with it, its window and filters kept; the others end as at a shutdown (their
        forecasts in flight sent, then model_unloaded and close 1001). Its engine stops and its metric
        series go. The model's last served version is refused (last_served_version):
        load another first, so that sessions which name the model keep something to stream to."""
        self.check_control()
        of_name = [s for s in self.models if s.model.name == name]
        going = [s for s in of_name if version in (None, s.model.version)]
        if not going:
            at = f" version {version}" if version is not None else ""
            raise ProtocolError("unknown_model", f"model {name!r}{at} is not served; this server serves {self.served()}")
        if len(going) == len(of_name):
            raise ProtocolError("last_served_version", f"{', '.join(str(s) for s in going)} is the last served version of {name!r}: "
                                "load another version first, so that its sessions have one to stream to")  # fmt: skip
        for served in going:
            key = (name, served.model.version)
            self.changes[key] = ("UNLOADING", "")
            self.models.remove(served)  # no new session picks it from here on
            sessions = [s for s in self.sessions if s.served is served]
            successor = self.pick(name)  # the highest version still served
            moving = [s for s in sessions if s.can_move_to(successor)]
            closing = [s for s in sessions if s not in moving]
            why = ProtocolError("model_unloaded", f"{served} was unloaded; a new session streams to the version served now")
            grace = self.settings.shutdown_grace_s
            await asyncio.gather(*(s.move_to(successor, grace) for s in moving), *(s.close_going_away(grace, why) for s in closing),
                                 return_exceptions=True)  # fmt: skip
            await asyncio.to_thread(served.engine.stop)
            self.metrics.forget(name, served.model.version)
            self.changes[key] = ("UNAVAILABLE", "unloaded")
            log.info("unloaded %s: %d sessions moved to %s, %d closed", served, len(moving), successor, len(closing))
        return going

    async def poll_repository(self) -> None:
        """--model-control poll: every repository_poll_s, load each served model's new highest version
        (a version that failed is not retried until its folder changes)."""
        tried: dict[tuple[str, int], float] = {}
        while True:
            await asyncio.sleep(self.settings.repository_poll_s)
            repository = ModelRepository(self.settings.model_repository)
            for name in {s.model.name for s in self.models}:
                newest = max(repository.versions(name), default=None)
                if newest is None or any(s.model.name == name and s.model.version >= newest for s in self.models):
                    continue
                stamp = (repository.root / name / str(newest)).stat().st_mtime
                if tried.get((name, newest)) == stamp:
                    continue
                tried[(name, newest)] = stamp
                try:
                    await self.load(name, newest)
                except ProtocolError as error:
                    log.warning("repository poll: %s", error.message)

    async def drain(self) -> None:
        """Graceful shutdown of the streaming side: every session sends what is in flight, then closes 1001."""
        self.draining = True
        sessions = list(self.sessions)
        if sessions:
            await asyncio.gather(*(s.close_going_away(self.settings.shutdown_grace_s) for s in sessions), return_exceptions=True)
