"""Async client for the streaming endpoint `/v1/stream` (see docs/PROTOCOL.md).

A session is: connect, `start()` (the server answers `ready`), send frames (JSON or binary), read
forecasts as they come, close. Sending and receiving are independent, so a controller can push
frames on its own clock and consume the freshest forecast whenever it wants.

Server error messages become `KneecastError` exceptions carrying the server's stable `code`.
Recoverable errors are raised by `recv()` and the session goes on: catch, log, keep iterating.
Every server message is parsed with the protocol's own models (kneecast.protocol, the ones the
service sends with): a missing or renamed field is a `bad_server_message` error, never a silent 0.
"""

from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from kneecast import protocol
from kneecast.protocol import BINARY_HEADER, ServerMessage  # noqa: F401  (BINARY_HEADER: part of this module's API)

# The frame codec is the protocol's (the service decodes with the same module).
encode_binary = protocol.encode_binary_frames
encode_json = protocol.encode_json_frames
# WebSocket close codes that mean "the session ended normally" rather than "something broke".
NORMAL_CLOSE_CODES = (1000, 1001)


class KneecastError(Exception):
    """An error reported by the server (or the connection), with the server's stable code.

    `code` is the protocol's error code (e.g. "unknown_channel", "non_finite"), `seq` the frame it
    concerns when the server says so, `status` the HTTP status for /predict errors, `close_code`
    the WebSocket close code when the server ended the session.
    """

    def __init__(self, code: str, message: str, *, seq: int | None = None, status: int | None = None,
                 close_code: int | None = None, raw: Any = None):
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message
        self.seq = seq
        self.status = status
        self.close_code = close_code
        self.raw = raw


@dataclass(frozen=True)
class Ready:
    """The server's answer to `start`: the session's id and what it will do."""

    session: str
    model: str
    version: int
    variant: str
    channels: list[str]  # the order the server expects values in
    sample_rate_hz: float
    seq_len: int
    pred_len: int
    stride: int
    horizons_ms: list[float]
    limits: dict  # max_message_bytes, max_frames_per_message, idle_timeout_s, max_gap_frames, ...
    raw: dict = field(repr=False)


@dataclass(frozen=True)
class Prediction:
    """One forecast: knee angles (degrees, flexion positive) at `horizons_ms` after frame `seq`.

    The forecast for horizon h is the knee angle at frame `seq + h * sample_rate_hz / 1000`.
    `received_at` is `time.perf_counter()` when the message arrived, so callers can measure latency
    against their own send clock. `stale_replaced` counts this session's windows that the server's
    freshest-window-wins policy dropped since the previous prediction.
    """

    seq: int
    horizons_ms: list[float]
    knee_angle_deg: list[float]
    latency_ms: dict  # queue, inference, total (server side)
    received_at: float
    batch_size: int = 1
    stale_replaced: int = 0
    trajectory: list[float] | None = None
    raw: dict = field(default_factory=dict, repr=False)


@dataclass(frozen=True)
class Notice:
    """Any other server message (`warming`, `gap`, ...): its type and the message as sent."""

    type: str
    raw: dict


Message = Prediction | Notice


def bad_server_message(error: ValidationError, what: str, status: int | None = None) -> KneecastError:
    """What the protocol's models refused in a server answer, as `bad_server_message`."""
    first = error.errors(include_url=False)[0]
    where = ".".join(str(part) for part in first["loc"])
    return KneecastError("bad_server_message", f"{what} does not match the protocol ({where}: {first['msg']})", status=status)


def error_from_message(message: protocol.Error) -> KneecastError:
    return KneecastError(message.code, message.message, seq=message.seq, raw=message.model_dump())


def parse_message(data: str | bytes, received_at: float) -> Ready | Prediction | Notice:
    """A server message, validated by the protocol's models, as the client's typed object; `error`
    messages raise `KneecastError`, malformed ones `KneecastError("bad_server_message")`."""
    if isinstance(data, bytes):
        raise KneecastError("bad_server_message", f"server sent a binary message of {len(data)} bytes; its messages are JSON text")
    try:
        message = ServerMessage.validate_json(data)
    except ValidationError as error:
        raise bad_server_message(error, f"server message {data[:80]!r}") from None
    raw = json.loads(data)
    if isinstance(message, protocol.Error):
        raise error_from_message(message)
    if isinstance(message, protocol.Prediction):
        return Prediction(**message.model_dump(exclude={"type"}), received_at=received_at, raw=raw)
    if isinstance(message, protocol.Ready):
        return Ready(**message.model_dump(exclude={"type", "trajectory", "encoding"}), raw=raw)
    return Notice(type=message.type, raw=raw)


class StreamClient:
    """One streaming session.

        async with StreamClient("ws://127.0.0.1:8000/v1/stream") as client:
            ready = await client.start(horizons_ms=[20, 60, 100], encoding="binary")
            await client.send_frames(frames)          # [n, C] float32, channel order of `ready`
            async for message in client:              # Prediction or Notice; errors raise
                ...

    Sequence numbers are tracked for you (`send_frames` continues where the last call ended) unless
    you pass `seq` explicitly, e.g. to replay a gap on purpose.
    """

    def __init__(self, url: str, *, token: str | None = None, open_timeout: float = 10.0,
                 max_size: int | None = 2**22):
        self.url = url
        self.token = token
        self.open_timeout = open_timeout
        self.max_size = max_size
        self.ready: Ready | None = None
        self.encoding = "json"
        self.next_seq = 0
        self._ws: ClientConnection | None = None

    async def __aenter__(self) -> "StreamClient":
        await self.connect()
        return self

    async def __aexit__(self, *exc_info) -> None:
        await self.close()

    async def connect(self) -> None:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else None
        try:
            self._ws = await connect(self.url, additional_headers=headers, open_timeout=self.open_timeout,
                                     max_size=self.max_size, compression=None)
        except (OSError, InvalidHandshake) as error:
            raise KneecastError("connection_failed", f"cannot connect to {self.url}: {error}") from error

    @property
    def ws(self) -> ClientConnection:
        if self._ws is None:
            raise RuntimeError("StreamClient is not connected; call connect() or use `async with`")
        return self._ws

    async def start(self, channels: Sequence[str] | None = None, *, stride: int | None = None,
                    horizons_ms: Sequence[float] | None = None, trajectory: bool = False,
                    encoding: str = "json", model: str | None = None, version: int | None = None,
                    **extra: Any) -> Ready:
        """Open the session; returns the server's `ready`. Unset options take the server's defaults."""
        if encoding not in ("json", "binary"):
            raise ValueError(f"encoding must be 'json' or 'binary', got {encoding!r}")
        request: dict[str, Any] = {"type": "start", "encoding": encoding}
        optional = {"channels": list(channels) if channels is not None else None, "stride": stride,
                    "horizons_ms": list(horizons_ms) if horizons_ms is not None else None,
                    "model": model, "version": version, **extra}
        request.update({k: v for k, v in optional.items() if v is not None})
        if trajectory:
            request["trajectory"] = True
        await self.send_raw(json.dumps(request))
        message = None
        while not isinstance(message, Ready):  # skipping any notice sent before the answer to `start`
            message = parse_message(await self._recv_data(), time.perf_counter())
        self.encoding = encoding
        self.ready = message
        return self.ready

    async def send_frames(self, frames: np.ndarray, seq: int | None = None) -> int:
        """Send frames [n, C] (or one frame [C]) in the session's encoding; returns their first seq."""
        frames = np.asarray(frames, dtype=np.float32)
        if frames.ndim == 1:
            frames = frames[None, :]
        first = self.next_seq if seq is None else int(seq)
        await self.send_raw(encode_binary(first, frames) if self.encoding == "binary" else encode_json(first, frames))
        self.next_seq = first + len(frames)
        return first

    async def send_raw(self, message: str | bytes) -> None:
        """Send a message as is (for tools and tests that exercise the protocol directly)."""
        try:
            await self.ws.send(message)
        except ConnectionClosed as error:
            raise await self._error_before_close(error) from error

    async def recv(self, timeout: float | None = None) -> Message:
        """The next server message. Raises `KneecastError` for server errors (the session usually
        survives them) and when the server closed the connection abnormally; `StopAsyncIteration`
        after a normal close."""
        data = await self._recv_data(timeout)
        message = parse_message(data, time.perf_counter())
        if isinstance(message, Ready):
            raise KneecastError("bad_server_message", "server sent a second `ready` in one session")
        return message

    def __aiter__(self) -> "StreamClient":
        return self

    async def __anext__(self) -> Message:
        return await self.recv()

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()
            self._ws = None

    async def _recv_data(self, timeout: float | None = None) -> str | bytes:
        try:
            return await asyncio.wait_for(self.ws.recv(), timeout) if timeout else await self.ws.recv()
        except ConnectionClosed as error:
            if error.rcvd is not None and error.rcvd.code in NORMAL_CLOSE_CODES:
                raise StopAsyncIteration from error
            raise self._closed_error(error) from error

    async def _error_before_close(self, error: ConnectionClosed) -> KneecastError:
        """A closing error (unauthorized, too_many_sessions, ...) arrives as a message just before
        the close; a send that hit the close reports that message rather than a bare close."""
        try:
            parse_message(await asyncio.wait_for(self.ws.recv(), 0.5), time.perf_counter())
        except KneecastError as closing:
            if closing.code == "bad_server_message":
                return self._closed_error(error)
            closing.close_code = error.rcvd.code if error.rcvd is not None else None
            return closing
        except (ConnectionClosed, asyncio.TimeoutError):
            pass
        return self._closed_error(error)

    def _closed_error(self, error: ConnectionClosed) -> KneecastError:
        code = error.rcvd.code if error.rcvd is not None else None
        reason = error.rcvd.reason if error.rcvd is not None else "no close frame"
        return KneecastError("connection_closed", f"server closed the session (code {code}): {reason}",
                             close_code=code)
