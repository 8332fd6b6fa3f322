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
import random
import time
from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake

from kneecast import protocol
from kneecast.protocol import BINARY_HEADER, Ready, ServerMessage  # noqa: F401  (BINARY_HEADER, Ready: part of this module's API)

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


class Prediction(protocol.Prediction):
    """One forecast as this client received it: knee angles (degrees, flexion positive) at
    `horizons_ms` after frame `seq` (horizon h is the knee angle at frame `seq + h * sample_rate_hz /
    1000`), with the protocol's fields, and `received_at`, `time.perf_counter()` when the message
    arrived, so callers can measure latency against their own send clock. `stale_replaced` counts this
    session's windows that the server's freshest-window-wins policy dropped since the previous one."""

    received_at: float


# Every other server message (`warming`, `gap`, v1.2 `notice`): the protocol's models, told apart by their `type`.
Notice = protocol.Warming | protocol.Gap | protocol.ChannelNotice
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
    if isinstance(message, protocol.Error):
        raise error_from_message(message)
    if isinstance(message, protocol.Prediction):
        return Prediction(**dict(message), received_at=received_at)
    return message


async def read_messages(stream, on_message: Callable[[Any], bool | None], on_error: Callable[[KneecastError], None],
                        ends_on: tuple[str, ...] = ("connection_closed",)) -> None:
    """The one receive loop of replay, the load generators and the LSL bridge: each message of `stream`
    (a StreamClient or a ReconnectingStream) goes to `on_message`, which returns True once it has what
    it waited for; each recoverable error goes to `on_error`, and the session goes on. Ends then, when
    the stream ends, or on an error whose code is in `ends_on`."""
    while True:
        try:
            message = await stream.recv()
        except StopAsyncIteration:
            return
        except KneecastError as error:
            on_error(error)
            if error.code in ends_on:
                return
            continue
        if on_message(message):
            return


async def drain(receiving: asyncio.Task, timeout_s: float) -> None:
    """Give a receive task `timeout_s` more to read the forecasts still in flight, then stop it."""
    try:
        await asyncio.wait_for(asyncio.shield(receiving), timeout_s)
    except asyncio.TimeoutError:
        receiving.cancel()
    await asyncio.gather(receiving, return_exceptions=True)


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
        except AssertionError as error:  # websockets on uvloop, when the peer answers and closes before the handshake is sent
            raise KneecastError("connection_failed", f"cannot connect to {self.url}: closed during the opening handshake") from error

    @property
    def ws(self) -> ClientConnection:
        if self._ws is None:
            raise RuntimeError("StreamClient is not connected; call connect() or use `async with`")
        return self._ws

    async def start(self, channels: Sequence[str] | None = None, *, stride: int | None = None,
                    horizons_ms: Sequence[float] | None = None, trajectory: bool = False,
                    encoding: str = "json", model: str | None = None, version: int | None = None,
                    intervals: Sequence[float] | None = None, notices: bool = False, **extra: Any) -> Ready:
        """Open the session; returns the server's `ready`. Unset options take the server's defaults.
        `intervals` (e.g. [0.9]): each prediction then carries `intervals[i].lower_deg` / `upper_deg`
        per horizon at coverage `intervals[i]`; `notices`: `recv()` also returns a `notice` when a
        channel goes flat or the session's error runs far above the model's validation error
        (`code == "forecast_degraded"`, `reason` "flat" or "error") and when it recovers (PROTOCOL.md 8)."""
        if encoding not in ("json", "binary"):
            raise ValueError(f"encoding must be 'json' or 'binary', got {encoding!r}")
        request: dict[str, Any] = {"type": "start", "encoding": encoding}
        optional = {"channels": list(channels) if channels is not None else None, "stride": stride,
                    "horizons_ms": list(horizons_ms) if horizons_ms is not None else None,
                    "model": model, "version": version,
                    "intervals": list(intervals) if intervals is not None else None, **extra}
        request.update({k: v for k, v in optional.items() if v is not None})
        if trajectory:
            request["trajectory"] = True
        if notices:
            request["notices"] = True
        await self.send_raw(json.dumps(request))
        message = None
        while not isinstance(message, Ready):  # skipping any notice sent before the answer to `start`
            message = parse_message(await self._recv_data(), time.perf_counter())
        self.encoding = encoding
        self.ready = message
        return self.ready

    async def accuracy(self) -> protocol.SessionAccuracy | None:
        """The session's running accuracy as the server scores it: forecasts scored, MAE per horizon
        and, per interval coverage asked for, the observed coverage and current half widths
        (`GET /v1/sessions`; None when the server's live scoring is off)."""
        from kneecast.clients.http import session_accuracy

        if self.ready is None:
            raise KneecastError("not_started", "start the session before asking for its accuracy")
        return await session_accuracy(self.url, self.ready.session, token=self.token, timeout=self.open_timeout)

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
        except RuntimeError:  # websockets' ConcurrencyError: another task is reading; it will see the message
            pass
        return self._closed_error(error)

    def _closed_error(self, error: ConnectionClosed) -> KneecastError:
        code = error.rcvd.code if error.rcvd is not None else None
        reason = error.rcvd.reason if error.rcvd is not None else "no close frame"
        return KneecastError("connection_closed", f"server closed the session (code {code}): {reason}",
                             close_code=code)


# Codes after which a new session on the same URL (another replica behind a balancer, or the same
# server restarted) can succeed; unauthorized and message_too_large would only fail again.
RECONNECT_CODES = frozenset({"connection_closed", "connection_failed", "shutting_down", "model_unloaded", "too_many_sessions",
                             "idle_timeout", "internal_error"})
PERMANENT_CLOSE_CODES = (1008, 1009)  # policy violation (token), message too big


def worth_reconnecting(error: KneecastError) -> bool:
    return error.code in RECONNECT_CODES and error.close_code not in PERMANENT_CLOSE_CODES


@dataclass(frozen=True)
class Backoff:
    """Reconnect delays: the first try at once, then `initial_s` doubling up to `max_s`, each with
    jitter (half to all of it) so that the clients of one crashed server do not return in lockstep;
    give up `give_up_s` after the connection was lost."""

    initial_s: float = 0.05
    max_s: float = 2.0
    give_up_s: float = 60.0

    def delays(self):
        yield 0.0
        delay = self.initial_s
        while True:
            yield random.uniform(0.5, 1.0) * delay
            delay = min(2 * delay, self.max_s)


@dataclass(frozen=True)
class Reconnected:
    """`ReconnectingStream.recv()` returns this once a lost session has been replaced: the new
    session's `ready`, the frames replayed into it (first seq and count), the connection attempts
    it took and how long the stream was down (loss noticed -> replay sent), in seconds."""

    ready: Ready
    error: str  # what ended the previous session, as a KneecastError message
    attempts: int
    down_s: float
    replayed_from: int | None
    replayed_frames: int


class FrameHistory:
    """The last frames sent, as one contiguous block, so a new session can be given a full window.

    Mirrors the server's buffer rules (PROTOCOL.md 1.4): a short gap is held (the last frame
    repeated), a long one restarts the history, late frames are not kept."""

    def __init__(self, keep: int, max_gap_frames: int):
        self.keep, self.max_gap_frames = keep, max_gap_frames
        self.first_seq: int | None = None  # seq of frames[0]
        self.frames: np.ndarray | None = None  # [n, C]

    @property
    def next_seq(self) -> int | None:
        return None if self.first_seq is None else self.first_seq + len(self.frames)

    def add(self, seq: int, frames: np.ndarray) -> None:
        expected = self.next_seq
        if expected is None or seq - expected > self.max_gap_frames:
            self.first_seq, self.frames = seq, frames[-self.keep:].copy()
            self.first_seq = seq + len(frames) - len(self.frames)
            return
        if seq < expected:  # late or duplicate: the server keeps only what is new
            frames = frames[expected - seq:]
            if len(frames) == 0:
                return
        elif seq > expected:
            frames = np.concatenate([np.repeat(self.frames[-1:], seq - expected, axis=0), frames])
        joined = np.concatenate([self.frames, frames])
        self.first_seq += len(joined) - min(len(joined), self.keep)
        self.frames = joined[-self.keep:]

    def since(self, seq: int) -> np.ndarray:
        """Frames from `seq` on (those the history still holds)."""
        return self.frames[max(0, seq - self.first_seq):]


class ReconnectingStream:
    """A streaming session that outlives its connection (docs/PROTOCOL.md 1.8).

        stream = ReconnectingStream(url, encoding="binary", horizons_ms=[20, 60])
        await stream.start()
        await stream.send_frames(frames)    # never blocks on an outage: frames go to the history
        message = await stream.recv()       # Prediction, Notice or Reconnected

    When the connection is lost (a crash, a restart, shutdown's `shutting_down` + 1001, a full
    server's `too_many_sessions`), it connects again with `backoff`, sends the same `start`, and
    replays the last seq_len frames with their own seq numbers, chosen so that the replayed window
    ends on the old session's stride phase: the new session's first forecast is the next one the
    old session would have made, at once, without warming. Frames sent during the outage are kept
    (the last seq_len + stride of them) and are in the replay. Predictions whose seq was already
    delivered (the old session forecast a window just before it died) are not returned twice.
    """

    def __init__(self, url: str, *, token: str | None = None, backoff: Backoff = Backoff(),
                 open_timeout: float = 5.0, **start_options: Any):
        self.url, self.token, self.backoff, self.open_timeout = url, token, backoff, open_timeout
        self.start_options = start_options
        self.client: StreamClient | None = None  # None while reconnecting
        self.ready: Ready | None = None
        self.history: FrameHistory | None = None
        self.next_seq = 0
        self.phase_seq: int | None = None  # seq of the first window of the stream: windows end at phase + j*stride
        self.last_prediction_seq = -1
        self.reconnects = 0
        self._reconnecting: asyncio.Task | None = None
        self._closed = False

    async def start(self) -> Ready:
        self.client, self.ready = await self._open()
        self.history = FrameHistory(self.ready.seq_len + self.ready.stride, self.ready.limits.max_gap_frames)
        return self.ready

    async def _open(self) -> tuple[StreamClient, Ready]:
        client = StreamClient(self.url, token=self.token, open_timeout=self.open_timeout)
        try:
            await client.connect()
            return client, await client.start(**self.start_options)
        except StopAsyncIteration:  # closed normally (1001) before `ready`: a server going away
            await quiet_close(client)
            raise KneecastError("connection_closed", "server closed the session before ready", close_code=1001) from None
        except BaseException:
            await quiet_close(client)
            raise

    async def send_frames(self, frames: np.ndarray, seq: int | None = None) -> int:
        """Send frames [n, C] in the session's encoding, or keep them for the replay while the
        connection is down; returns their first seq."""
        frames = np.asarray(frames, dtype=np.float32)
        if frames.ndim == 1:
            frames = frames[None, :]
        first = self.next_seq if seq is None else int(seq)
        self.next_seq = first + len(frames)
        if self.phase_seq is None:
            self.phase_seq = first + self.ready.seq_len - 1
        self.history.add(first, frames)
        client = self.client
        if client is not None:
            try:
                await client.send_frames(frames, seq=first)
            except KneecastError as error:
                self._lost(error, client)
        return first

    async def recv(self, timeout: float | None = None) -> "Message | Reconnected":
        """The next message; a lost connection is replaced (and reported as `Reconnected`) rather
        than raised. Recoverable server errors raise `KneecastError` as with `StreamClient`."""
        while True:
            if self._closed:
                raise StopAsyncIteration
            if self.client is None:
                return await asyncio.wait_for(asyncio.shield(self._reconnecting), timeout)
            client = self.client
            try:
                message = await client.recv(timeout)
            except StopAsyncIteration:
                if self._closed:
                    raise
                self._lost(KneecastError("connection_closed", "server closed the session (code 1001)", close_code=1001), client)
                continue
            except KneecastError as error:
                if not worth_reconnecting(error):
                    raise
                self._lost(error, client)
                continue
            if isinstance(message, Prediction):
                if message.seq <= self.last_prediction_seq:
                    continue  # the old session already delivered this window
                self.last_prediction_seq = message.seq
            return message

    def _lost(self, error: KneecastError, client: StreamClient) -> None:
        """`client` failed with `error`: replace it, unless it already is being (or was) replaced."""
        if not worth_reconnecting(error):
            raise error
        if client is not self.client:
            return
        self.client = None
        self._reconnecting = asyncio.create_task(self._reconnect(error, client))

    async def _reconnect(self, cause: KneecastError, old: StreamClient) -> Reconnected:
        lost_at = time.perf_counter()
        await quiet_close(old)
        attempts = 0
        for delay in self.backoff.delays():
            if time.perf_counter() + delay - lost_at > self.backoff.give_up_s:
                raise KneecastError("reconnect_failed", f"no new session on {self.url} within {self.backoff.give_up_s:g} s "
                                                        f"({attempts} attempts) after: {cause.message}")
            await asyncio.sleep(delay)
            attempts += 1
            try:
                client, ready = await self._open()
            except KneecastError as error:
                if not worth_reconnecting(error):
                    raise
                continue
            try:
                replayed_from, replayed = await self._replay(client)
            except KneecastError as error:
                await quiet_close(client)
                if not worth_reconnecting(error):
                    raise
                continue
            self.client, self.ready = client, ready  # no await since the replay's last send: nothing missed
            self.reconnects += 1
            return Reconnected(ready, str(cause), attempts, time.perf_counter() - lost_at, replayed_from, replayed)
        raise AssertionError("unreachable: Backoff.delays() never ends")

    async def _replay(self, client: StreamClient) -> tuple[int | None, int]:
        """Send the new session the history: seq_len frames ending on a window of the old session's
        phase, then the rest; again while the caller added frames meanwhile."""
        history, stride, seq_len = self.history, self.ready.stride, self.ready.seq_len
        if history.next_seq is None:
            return None, 0
        last = history.next_seq - 1
        window_end = last - (last - self.phase_seq) % stride if last >= self.phase_seq else last
        first = max(history.first_seq, window_end - seq_len + 1)
        replayed_from, sent_to = first, first
        while sent_to < history.next_seq:
            sent_to = max(sent_to, history.first_seq)  # the caller's own long gap restarted the history
            frames = history.since(sent_to)
            end = window_end + 1 if sent_to < window_end + 1 else sent_to + len(frames)
            await client.send_frames(frames[:end - sent_to], seq=sent_to)
            sent_to = end
        return replayed_from, sent_to - replayed_from

    async def close(self) -> None:
        self._closed = True
        if self._reconnecting is not None and not self._reconnecting.done():
            self._reconnecting.cancel()
            await asyncio.gather(self._reconnecting, return_exceptions=True)
        if self.client is not None:
            await self.client.close()
            self.client = None


async def quiet_close(client: StreamClient, timeout: float = 1.0) -> None:
    """Close a connection that may already be dead, without waiting long for its closing handshake."""
    try:
        await asyncio.wait_for(client.close(), timeout)
    except (asyncio.TimeoutError, ConnectionClosed, OSError):
        pass
