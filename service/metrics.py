"""Prometheus metrics, one registry per app (so tests can run several apps in one process).

`Metrics` holds the metric families of the whole server; `ModelMetrics` is one served model's series
of them, labelled `model` and `version` once, so the hot path calls `.inc()`/`.observe()` directly.
Latency buckets resolve 0.5-10 ms finely: that is where the paper's 2.98 ms claim is checked.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from kneecast.protocol import ERROR_CODES

LATENCY_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.00125, 0.0015, 0.00175, 0.002, 0.0025, 0.003, 0.0035, 0.004,
    0.005, 0.006, 0.007, 0.008, 0.01, 0.0125, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0,
)  # fmt: skip
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128, 256)
ERROR_DEG_BUCKETS = (0.1, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0)
MODEL = ["model", "version"]
NO_MODEL = ("", "")  # labels of errors refused before a model was chosen (bad JSON before `start`, ...)


class Metrics:
    def __init__(self):
        self.registry = registry = CollectorRegistry()
        self.inference_seconds = Histogram(
            "kneecast_inference_seconds", "onnxruntime time per batch", MODEL, buckets=LATENCY_BUCKETS, registry=registry
        )
        self.queue_wait_seconds = Histogram(
            "kneecast_queue_wait_seconds", "Time a window waits in the batcher before its batch starts", MODEL,
            buckets=LATENCY_BUCKETS, registry=registry,
        )  # fmt: skip
        self.end_to_end_seconds = Histogram(
            "kneecast_end_to_end_seconds", "Streaming: message completing a window received -> prediction sent", MODEL,
            buckets=LATENCY_BUCKETS, registry=registry,
        )  # fmt: skip
        self.batch_size = Histogram("kneecast_batch_size", "Windows per inference batch", MODEL, buckets=BATCH_BUCKETS, registry=registry)
        self.frames = Counter("kneecast_frames_received", "Sensor frames received over WebSocket", MODEL, registry=registry)
        self.predictions = Counter("kneecast_predictions_sent", "Forecast windows answered", MODEL + ["source"], registry=registry)
        self.stale = Counter(
            "kneecast_stale_windows_replaced", "Windows dropped by the freshest-window-wins policy", MODEL, registry=registry
        )
        self.errors = Counter("kneecast_errors", "Errors sent to clients, by stable code", MODEL + ["code"], registry=registry)
        self.http = Counter(
            "kneecast_http_requests", "HTTP requests by route, method and status", ["route", "method", "status"], registry=registry
        )
        accuracy = MODEL + ["horizon_ms"]
        self.forecast_abs_error = Histogram(
            "kneecast_forecast_abs_error_deg", "Streaming: |true knee angle - forecast| once the truth arrived, per horizon",
            accuracy, buckets=ERROR_DEG_BUCKETS, registry=registry,
        )  # fmt: skip
        self.interval_scored = Counter(
            "kneecast_interval_forecasts_scored", "Streaming: forecasts with an interval whose truth arrived", accuracy + ["coverage"],
            registry=registry,
        )  # fmt: skip
        self.interval_misses = Counter(
            "kneecast_interval_misses", "Streaming: of those, the truth outside the interval", accuracy + ["coverage"], registry=registry
        )
        self.interval_width = Counter(
            "kneecast_interval_width_deg", "Streaming: the summed width of those intervals (mean width: this rate over the scored rate)",
            accuracy + ["coverage"], registry=registry,
        )  # fmt: skip
        self.degraded = Counter(
            "kneecast_forecast_degraded", "Streaming (sessions with notices): degraded-forecast episodes, by reason (flat, error)",
            MODEL + ["reason"], registry=registry,
        )  # fmt: skip
        self.observer_dropped = Counter(
            "kneecast_observer_messages_dropped", "Messages an observer socket lost because it read slower than its session", MODEL,
            registry=registry,
        )  # fmt: skip
        self.connections_refused = Counter(
            "kneecast_connections_refused", "New connections refused before any HTTP parsing, by reason", ["reason"], registry=registry
        )
        self.connections_refused.labels("rate")
        self.sessions = Gauge("kneecast_active_sessions", "Open WebSocket sessions, by the model they stream to", MODEL, registry=registry)
        self.info = Gauge("kneecast_model_info", "A served model (value 1), with the runtime that computes it", ["model", "version", "variant", "runtime"],
                          registry=registry)  # fmt: skip
        self.export_error_codes(NO_MODEL)

    def forget(self, name: str, version: int) -> None:
        """Remove every series of one model version (an unloaded one): its children in every family
        labelled by model and version. prometheus_client keeps a family's children in `_metrics`."""
        labels = (name, str(version))
        for family in list(self.registry._collector_to_names):
            if getattr(family, "_labelnames", ())[:2] != ("model", "version"):
                continue
            for key in [k for k in list(family._metrics) if k[:2] == labels]:
                family.remove(*key)

    def export_error_codes(self, labels: tuple[str, str]) -> None:
        """Every code exported from the start, so rate() sees 0 -> 1."""
        for code in ERROR_CODES:
            self.errors.labels(*labels, code)

    def error(self, code: str, labels: tuple[str, str] = NO_MODEL) -> None:
        self.errors.labels(*labels, code).inc()

    def for_model(self, name: str, version: int, variant: str, runtime: str) -> ModelMetrics:
        return ModelMetrics(self, name, version, variant, runtime)


class ModelMetrics:
    """One model's series: what its engine and its sessions record."""

    def __init__(self, metrics: Metrics, name: str, version: int, variant: str, runtime: str):
        self.server, self.labels = metrics, (name, str(version))
        metrics.info.labels(name, str(version), variant, runtime).set(1)
        metrics.export_error_codes(self.labels)
        self.inference, self.queue_wait, self.end_to_end, self.batch_size, self.frames, self.stale, self.sessions = (
            family.labels(*self.labels)
            for family in (metrics.inference_seconds, metrics.queue_wait_seconds, metrics.end_to_end_seconds,
                           metrics.batch_size, metrics.frames, metrics.stale, metrics.sessions)
        )  # fmt: skip
        self.observer_dropped = metrics.observer_dropped.labels(*self.labels)
        self.degraded = {reason: metrics.degraded.labels(*self.labels, reason) for reason in ("flat", "error")}
        self.stream_predictions = metrics.predictions.labels(*self.labels, "stream")
        self.predict_predictions = metrics.predictions.labels(*self.labels, "predict")

    def error(self, code: str) -> None:
        self.server.error(code, self.labels)

    def accuracy(self, horizons_ms: list[float], coverages: list[float]) -> tuple[list, list[list], list[list], list[list]]:
        """One session's series: the abs-error histogram per horizon, and per coverage and horizon the
        scored, missed and summed-width counters (children looked up once per session, not per forecast)."""
        hs = [f"{h:g}" for h in horizons_ms]
        error = [self.server.forecast_abs_error.labels(*self.labels, h) for h in hs]
        scored = [[self.server.interval_scored.labels(*self.labels, h, f"{c:g}") for h in hs] for c in coverages]
        missed = [[self.server.interval_misses.labels(*self.labels, h, f"{c:g}") for h in hs] for c in coverages]
        width = [[self.server.interval_width.labels(*self.labels, h, f"{c:g}") for h in hs] for c in coverages]
        return error, scored, missed, width
