"""Prometheus metrics, one registry per app (so tests can run several apps in one process).

Latency buckets resolve 0.5-10 ms finely: that is where the paper's 2.98 ms claim is checked.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from .protocol import ERROR_CODES, PREDICT_ERROR_CODES

LATENCY_BUCKETS = (
    0.0001, 0.00025, 0.0005, 0.00075, 0.001, 0.00125, 0.0015, 0.00175, 0.002, 0.0025, 0.003, 0.0035, 0.004,
    0.005, 0.006, 0.007, 0.008, 0.01, 0.0125, 0.015, 0.02, 0.03, 0.05, 0.1, 0.25, 0.5, 1.0,
)  # fmt: skip
BATCH_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64, 128, 256)


class Metrics:
    def __init__(self, model: str, version: int, variant: str):
        self.registry = registry = CollectorRegistry()
        labels = ["model"]
        self.inference = Histogram(
            "kneecast_inference_seconds", "onnxruntime time per batch", labels, buckets=LATENCY_BUCKETS, registry=registry
        )
        self.queue_wait = Histogram(
            "kneecast_queue_wait_seconds", "Time a window waits in the batcher before its batch starts", labels,
            buckets=LATENCY_BUCKETS, registry=registry,
        )  # fmt: skip
        self.end_to_end = Histogram(
            "kneecast_end_to_end_seconds", "Streaming: message completing a window received -> prediction sent", labels,
            buckets=LATENCY_BUCKETS, registry=registry,
        )  # fmt: skip
        self.batch_size = Histogram(
            "kneecast_batch_size", "Windows per inference batch", labels, buckets=BATCH_BUCKETS, registry=registry
        )
        self.frames = Counter("kneecast_frames_received", "Sensor frames received over WebSocket", labels, registry=registry)
        self.predictions = Counter(
            "kneecast_predictions_sent", "Forecast windows answered", labels + ["source"], registry=registry
        )
        self.stale = Counter(
            "kneecast_stale_windows_replaced", "Windows dropped by the freshest-window-wins policy", labels, registry=registry
        )
        self.errors = Counter("kneecast_errors", "Errors sent to clients, by stable code", labels + ["code"], registry=registry)
        self.http = Counter(
            "kneecast_http_requests", "HTTP requests by route, method and status", labels + ["route", "method", "status"], registry=registry
        )
        self.sessions = Gauge("kneecast_active_sessions", "Open WebSocket sessions", labels, registry=registry)
        self.info = Gauge("kneecast_model_info", "The served model (value 1)", ["model", "version", "variant"], registry=registry)
        self.info.labels(model, str(version), variant).set(1)
        # Bind the model label once: the hot path then calls .inc()/.observe() directly.
        self.inference_m, self.queue_wait_m, self.end_to_end_m = (h.labels(model) for h in (self.inference, self.queue_wait, self.end_to_end))
        self.batch_size_m, self.frames_m, self.stale_m, self.sessions_m = (
            m.labels(model) for m in (self.batch_size, self.frames, self.stale, self.sessions)
        )
        self.stream_predictions_m = self.predictions.labels(model, "stream")
        self.predict_predictions_m = self.predictions.labels(model, "predict")
        self.model = model
        for code in (*ERROR_CODES, *PREDICT_ERROR_CODES):  # every code exported from the start, so rate() sees 0 -> 1
            self.errors.labels(model, code)

    def error(self, code: str) -> None:
        self.errors.labels(self.model, code).inc()
