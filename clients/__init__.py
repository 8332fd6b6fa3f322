"""Clients for the kneecast service: an async streaming client, a sync /predict helper, `replay`.

numpy, websockets and httpx only (plus gait/ for recordings): never torch, never training/.
Names load lazily so that `kneecast --help` (which imports `clients.cli`) stays instant.
"""

import importlib

_EXPORTS = {
    "KneecastError": "kneecast.clients.stream", "Notice": "kneecast.clients.stream", "Prediction": "kneecast.clients.stream",
    "Ready": "kneecast.clients.stream", "StreamClient": "kneecast.clients.stream",
    "Backoff": "kneecast.clients.stream", "Reconnected": "kneecast.clients.stream", "ReconnectingStream": "kneecast.clients.stream",
    "PredictResult": "kneecast.clients.http", "predict": "kneecast.clients.http",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'clients' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
