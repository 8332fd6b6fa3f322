"""Sync helper for batch requests: `POST /predict` over httpx.

For scripts and notebooks that have whole windows already (no streaming session needed).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import httpx
import numpy as np
from pydantic import ValidationError

from kneecast.clients.stream import KneecastError, bad_server_message
from kneecast.protocol import ModelList, PredictResponse, RepositoryModel, SessionAccuracy, SessionList


@dataclass(frozen=True)
class PredictResult:
    """The answer to one /predict call: one row of knee angles (degrees) per window."""

    model: str
    version: int
    variant: str
    horizons_ms: list[float]
    predictions: list[list[float]]  # [B][len(horizons_ms)]
    latency_ms: dict
    trajectory: list[list[float]] | None = None  # [B][pred_len] when asked for
    raw: dict = field(default_factory=dict, repr=False)


def error_from_response(response: httpx.Response) -> KneecastError:
    """The server's error body as a KneecastError.

    FastAPI validation errors (`{"detail": [{"loc", "msg", "type"}]}`) give their first `type` as the
    code and every `msg` as the message; plain `{"detail": "..."}` and KServe's `{"error": "..."}`
    bodies give `http_<status>` (`unauthorized` for 401).
    """
    try:
        body = response.json()
    except ValueError:
        body = {"detail": response.text}
    code = "unauthorized" if response.status_code == 401 else f"http_{response.status_code}"
    detail = body.get("detail", body.get("error")) if isinstance(body, dict) else body
    if isinstance(detail, list) and detail and all(isinstance(d, dict) for d in detail):
        code = str(detail[0].get("type", code))
        message = "; ".join(str(d.get("msg", d)) for d in detail)
    else:
        message = str(detail)
    return KneecastError(code, message, status=response.status_code, raw=body)


def predict(url: str, windows: np.ndarray | Sequence, horizons_ms: Sequence[float] | None = None, *,
            model: str | None = None, version: int | None = None, trajectory: bool = False,
            token: str | None = None, timeout: float = 30.0) -> PredictResult:
    """Forecast a batch of raw-sensor windows [B, seq_len, N] (channel order of `GET /v1/models`).

    `url` is any URL of the server (`http://127.0.0.1:8000`, `.../predict`, `ws://.../v1/stream`).
    `model` and `version` pin the served model (`/predict?model=&version=`); a controller should pin
    the one it was validated with rather than rely on the server's default. Raises `KneecastError`
    carrying the server's code on any non-2xx answer (`unknown_model` for a name or version not served).
    """
    endpoint = f"{http_base(url)}/predict"
    params = {k: v for k, v in (("model", model), ("version", version)) if v is not None}
    body: dict[str, Any] = {"windows": np.asarray(windows, dtype=np.float32).tolist()}
    if horizons_ms is not None:
        body["horizons_ms"] = list(horizons_ms)
    if trajectory:
        body["trajectory"] = True
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        response = httpx.post(endpoint, params=params, json=body, headers=headers, timeout=timeout)
    except httpx.HTTPError as error:
        raise KneecastError("connection_failed", f"POST {endpoint}: {error}") from error
    if response.status_code >= 400:
        raise error_from_response(response)
    answer = parse_body(PredictResponse, response)
    return PredictResult(model=answer.model, version=answer.version, variant=answer.variant, horizons_ms=answer.horizons_ms,
                         predictions=answer.predictions, latency_ms=answer.latency_ms.model_dump(),
                         trajectory=answer.trajectory, raw=response.json())


def models(url: str, *, token: str | None = None, timeout: float = 10.0) -> list[dict]:
    """`GET /v1/models`: each served model with its `manifest` (channels, seq_len, horizons, ...)."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        response = httpx.get(f"{http_base(url)}/v1/models", headers=headers, timeout=timeout)
    except httpx.HTTPError as error:
        raise KneecastError("connection_failed", f"GET {http_base(url)}/v1/models: {error}") from error
    if response.status_code >= 400:
        raise error_from_response(response)
    return [served.model_dump() for served in parse_body(ModelList, response).models]


def load_model(url: str, name: str, version: int | None = None, *, token: str | None = None, timeout: float = 120.0) -> RepositoryModel:
    """`POST /v2/repository/models/{name}/load`: the server verifies, warms and serves `version` (default:
    the highest in its repository) beside what it serves; new sessions that pin no version take it.
    Raises `KneecastError` with the server's code (`model_control_disabled`, `model_load_failed`, ...)."""
    endpoint = f"{http_base(url)}/v2/repository/models/{name}/load"
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    body = {"parameters": {"version": version}} if version is not None else {}
    try:
        response = httpx.post(endpoint, json=body, headers=headers, timeout=timeout)
    except httpx.HTTPError as error:
        raise KneecastError("connection_failed", f"POST {endpoint}: {error}") from error
    if response.status_code >= 400:
        raise error_from_response(response)
    return parse_body(RepositoryModel, response)


async def session_accuracy(url: str, session: str, *, token: str | None = None, timeout: float = 10.0) -> SessionAccuracy | None:
    """`GET /v1/sessions`'s running accuracy of one open session (None: live scoring is off); a session
    the server no longer lists is `unknown_session`."""
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    try:
        async with httpx.AsyncClient(timeout=timeout) as client:
            response = await client.get(f"{http_base(url)}/v1/sessions", headers=headers)
    except httpx.HTTPError as error:
        raise KneecastError("connection_failed", f"GET {http_base(url)}/v1/sessions: {error}") from error
    if response.status_code >= 400:
        raise error_from_response(response)
    found = [s for s in parse_body(SessionList, response).sessions if s.id == session]
    if not found:
        raise KneecastError("unknown_session", f"session {session} is not open on {http_base(url)}")
    return found[0].accuracy


def parse_body(model, response: httpx.Response):
    """A 2xx body validated by the protocol's model; a missing or renamed field is `bad_server_message`."""
    try:
        return model.model_validate_json(response.content)
    except ValidationError as error:
        raise bad_server_message(error, f"the answer of {response.request.url}", response.status_code) from None


def http_base(url: str) -> str:
    """`http://host:port` of a server given any of its URLs (ws://host:port/v1/stream included)."""
    parts = httpx.URL(url)
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    port = f":{parts.port}" if parts.port else ""
    return f"{scheme}://{parts.host}{port}"
