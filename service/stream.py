"""`/v1/stream`: one Session per WebSocket, the WebSocket transport of docs/PROTOCOL.md §1.

The receive loop never waits for inference: a completed window is offered to the session's slot in
its model's engine (service.slots, which owns the real-time policy) and a delivery task sends the
prediction when its future resolves and the slot allows it.
"""

from __future__ import annotations

import asyncio
import logging
import secrets
import time

from fastapi import WebSocket
from pydantic import ValidationError

from kneecast.protocol import (
    ChannelNotice, ClientMessage, Error, Frames, Gap, Interval, IntervalAccuracy, Latency, Prediction, ProtocolError, Ready,
    SessionAccuracy, SessionInfo, Start, Warming, decode_binary_frames,
)  # fmt: skip

from .alignment import SubStreams, require_v1
from .auth import UNAUTHORIZED, websocket_subprotocol, websocket_token_ok
from .engine import WindowContext, WorkItem
from .degradation import ERROR_S, FLAT_S, FlatChannels, RunningError
from .frames import FrameBuffer
from .live_accuracy import LiveAccuracy
from .observers import Mirrored, Observer
from .runtime import ModelRuntime, Runtime
from .slots import CLIENT_LAG_EXTENSION, StreamSlot, never_lagging
from .tensors import check_finite, decode_json_frames

log = logging.getLogger("kneecast.stream")

IDLE_SLACK_S = 1.0  # how late an idle timeout may fire, at most (a tenth of the timeout when that is shorter)


def client_message_error(error: ValidationError) -> ProtocolError:
    """The protocol's code for a text message pydantic refused (bad JSON, unknown type, bad field)."""
    first = error.errors(include_url=False)[0]
    if first["type"] == "json_invalid":
        return ProtocolError("invalid_json", f"message is not JSON: {first['msg']}")
    if first["type"] == "union_tag_invalid":
        return ProtocolError("unknown_message_type", f"unknown message type; expected 'start' or 'frames' ({first['msg']})")
    if first["type"] in ("dict_type", "union_tag_not_found"):
        return ProtocolError("invalid_message", "a message must be a JSON object with a 'type' field")
    where = ".".join(str(part) for part in first["loc"])  # e.g. "frames.seq", "start.stride"
    return ProtocolError("invalid_message", f"{where}: {first['msg']}")


class Session:
    """One WebSocket: parses and validates messages, keeps the frame buffer, sends what the slot forecasts."""

    def __init__(self, ws: WebSocket, runtime: Runtime):
        self.id = secrets.token_hex(4)
        self.ws, self.rt = ws, runtime
        self.served: ModelRuntime | None = None  # the model chosen by `start`
        self.slot: StreamSlot | None = None  # the session's place in that model's engine
        self.buffer: FrameBuffer | None = None
        self.substreams: SubStreams | None = None  # v1.1: the start's sub-streams and their aligner
        self.start: Start | None = None
        self.ready: Ready | None = None
        self.started_at = 0.0  # time.monotonic() of the successful start
        self.frames_received = 0
        self.live: LiveAccuracy | None = None  # the forecasts waiting for their truth, the session's intervals
        self.flat: FlatChannels | None = None  # with `notices`: which input channels read a flat line
        self.running_error: RunningError | None = None  # with `notices` and a calibrated model: error far above validation
        self.observers: set[Observer] = set()  # read-only mirrors (service.sessions_api)
        self.deliveries: set[asyncio.Task] = set()
        self.send_lock = asyncio.Lock()
        self.closed = False
        self.moving = False  # an unload is moving the session to another version: windows wait in `held`
        self.held: tuple | None = None  # the newest window completed during a move, offered once it is done

    # --- sending ---------------------------------------------------------------------------------

    async def send(self, text: str) -> None:
        self.mirror(text)
        async with self.send_lock:
            if self.closed:
                return
            try:
                await self.ws.send_text(text)
            except Exception:  # the client went away mid-send; the receive loop sees the disconnect
                self.closed = True

    def mirror(self, message: Mirrored) -> None:
        for observer in self.observers:
            observer.offer(message)

    def info(self) -> SessionInfo:
        age = time.monotonic() - self.started_at
        return SessionInfo(id=self.id, model=self.served.model.name, version=self.served.model.version, age_s=age,
                           frames_per_s=self.frames_received / age if age > 0 else 0.0, observers=len(self.observers),
                           accuracy=self.running_accuracy())  # fmt: skip

    def running_accuracy(self) -> SessionAccuracy | None:
        live = self.live
        if live is None:
            return None
        n = live.scored

        def per_horizon(values) -> list[float | None]:
            return [float(v) for v in values] if n else [None] * len(self.horizons_ms)

        intervals = [IntervalAccuracy(coverage=c, observed_coverage=per_horizon(1.0 - live.misses[i] / max(n, 1)),
                                      half_width_deg=live.half[i].tolist())
                     for i, c in enumerate(self.start.intervals)] if self.start.intervals else None  # fmt: skip
        return SessionAccuracy(horizons_ms=self.horizons_ms, forecasts_scored=n, mae_deg=per_horizon(live.error_sum / max(n, 1)), intervals=intervals)

    async def report(self, error: ProtocolError) -> None:
        """Send an error message; close the socket if the code is a closing one."""
        (self.served.metrics if self.served else self.rt.metrics).error(error.code)
        await self.send(Error(code=error.code, message=error.message, seq=error.seq).model_dump_json())
        if error.close_code is not None:
            async with self.send_lock:
                if not self.closed:
                    self.closed = True
                    try:
                        await self.ws.close(error.close_code)
                    except Exception:  # already gone
                        pass

    # --- the receive loop ------------------------------------------------------------------------

    async def run(self) -> None:
        """Receive until the client leaves, or sends nothing for idle_timeout_s. The idle deadline moves
        at most once per `slack` of traffic, not once per message (a timer per message cost more than
        decoding the message), so it fires between idle_timeout_s and idle_timeout_s + slack of silence."""
        idle = self.rt.settings.idle_timeout_s
        slack = min(IDLE_SLACK_S, idle / 10)
        loop = asyncio.get_running_loop()
        try:
            async with asyncio.timeout(idle + slack) as idle_deadline:
                while not self.closed:
                    message = await self.ws.receive()
                    received = time.perf_counter()
                    if idle_deadline.when() < loop.time() + idle:
                        idle_deadline.reschedule(loop.time() + idle + slack)
                    if message["type"] == "websocket.disconnect":
                        return
                    try:
                        if message.get("text") is not None:
                            await self.on_text(message["text"], received)
                        else:
                            await self.on_binary(message["bytes"], received)
                    except ProtocolError as error:
                        await self.report(error)
        except TimeoutError:
            await self.report(ProtocolError("idle_timeout", f"no message for {idle:g} s"))

    async def on_text(self, text: str, received: float) -> None:
        # (a message over max_message_bytes never gets here: service.uvicorn_server refuses it unread)
        try:
            message = ClientMessage.validate_json(text)
        except ValidationError as error:
            raise client_message_error(error) from None
        if isinstance(message, Frames):
            self.require("json", message.seq)
            if self.substreams is not None:
                return await self.on_substream(*self.substreams.decode_json(message, self.rt.settings.max_frames_per_message), received)
            require_v1(message)
            data = decode_json_frames(message.data, message.seq, self.served.model.n_channels, self.rt.settings.max_frames_per_message)
            await self.on_frames(message.seq, data, received)
        else:
            await self.on_start(message)

    async def on_binary(self, payload: bytes, received: float) -> None:
        self.require("binary", None)
        if self.substreams is not None:
            return await self.on_substream(*self.substreams.decode_binary(payload, self.rt.settings.max_frames_per_message), received)
        seq, frames = decode_binary_frames(payload, self.served.model.n_channels, self.rt.settings.max_frames_per_message)
        await self.on_frames(seq, frames, received)

    def require(self, encoding: str, seq: int | None) -> None:
        if self.start is None:
            raise ProtocolError("not_started", "send a 'start' message before frames", seq)
        if self.start.encoding != encoding:
            raise ProtocolError(
                "wrong_encoding", f"{encoding} frames in a session started with encoding {self.start.encoding!r}", seq
            )

    async def on_start(self, start: Start) -> None:
        if self.start is not None:
            raise ProtocolError("already_started", f"session {self.id} is already started; the second start is ignored")
        served, settings = self.rt.pick(start.model, start.version), self.rt.settings
        model = served.model
        substreams = SubStreams.open(start, model.sample_rate_hz, settings.max_gap_frames)
        channels = substreams.channels if substreams else start.channels
        order = served.channel_order(channels)
        self.horizons_ms, self.horizon_index = served.horizon_indices(start.horizons_ms)
        half_widths = served.interval_half_widths(start.intervals, self.horizon_index)
        self.channels, self.substreams = channels or model.channel_names, substreams
        if start.notices:
            self.flat = FlatChannels(len(self.channels), round(FLAT_S * model.sample_rate_hz))
        if settings.live_scoring or start.intervals:
            self.live = LiveAccuracy(list(self.horizon_index + 1), start.intervals or [], half_widths, settings.max_frames_per_message)
            self.knee_column = self.channels.index(model.manifest.target.channel)
            self.accuracy = served.metrics.accuracy(self.horizons_ms, start.intervals or [])
            if start.notices and model.manifest.intervals and "0.9" in model.manifest.intervals.half_width_deg:
                window = max(1, round(ERROR_S * model.sample_rate_hz / start.stride))
                self.running_error = RunningError(served.interval_half_widths([0.9], self.horizon_index)[0], window)
        self.buffer = FrameBuffer(
            model.seq_len, model.n_channels, start.stride, settings.max_frames_per_message, settings.max_gap_frames, order,
            served.new_transform(),
        )
        client_lag_s = (self.ws.scope.get("extensions") or {}).get(CLIENT_LAG_EXTENSION, never_lagging)
        self.served, self.slot, self.start = served, StreamSlot(served.engine, client_lag_s, settings.max_client_lag_s, settings.probation_s), start
        served.metrics.sessions.inc()
        ready = Ready(
            session=self.id, model=model.name, version=model.version, variant=model.variant, channels=self.channels,
            sample_rate_hz=model.sample_rate_hz, seq_len=model.seq_len, pred_len=model.pred_len, stride=start.stride,
            horizons_ms=self.horizons_ms, trajectory=start.trajectory, encoding=start.encoding, limits=self.rt.limits,
            intervals=start.intervals,
        )  # fmt: skip
        self.ready, self.started_at = ready, time.monotonic()
        await self.send(ready.model_dump_json())

    async def on_frames(self, seq: int, frames, received: float) -> None:
        """The session's one frame path: validated frames -> buffer -> completed window -> slot."""
        check_finite(frames, self.channels, seq)
        last = seq + len(frames) - 1
        if self.live is not None:
            scored = self.live.frames(seq, frames[:, self.knee_column])
            self.score(scored)
            if scored is not None and self.running_error is not None:
                code = self.running_error.scored(scored.abs_error_deg)
                if code is not None:
                    await self.notify(last, code, [self.knee_column], "error")
        if self.flat is not None:
            went_flat, recovered = self.flat.frames(frames)
            if went_flat or recovered:  # almost every message has nothing to say: no coroutine for it
                await self.notify(last, "forecast_degraded", went_flat, "flat")
                await self.notify(last, "forecast_recovered", recovered, "flat")
        self.served.metrics.frames.inc(len(frames))
        self.frames_received += len(frames)
        self.mirror((seq, frames))  # not copied: nothing writes into a decoded message's frames
        result = self.buffer.append(seq, frames)
        if result.gap is not None:
            action, expected, count = result.gap
            await self.send(Gap(seq=seq, expected_seq=expected, frames=count, action=action).model_dump_json())
        if result.window is None:
            if result.frames_needed:
                await self.send(Warming(seq=result.last_seq, frames_needed=result.frames_needed).model_dump_json())
            return
        if self.rt.draining:  # shutting down: what is in flight is answered, nothing new starts
            return
        window = (result.window[None], WindowContext(result.window_seq, received), result.windows - 1)
        if self.moving:  # its model version is being unloaded: the newest window waits for the new one
            if self.held is not None:
                self.slot.count_stale(1 + self.held[2])
            self.held = window
            return
        self.offer(*window)

    def offer(self, window, context: WindowContext, superseded: int) -> None:
        """A completed window to the session's slot; its forecast is delivered when computed."""
        item = self.slot.offer(window, context, superseded=superseded)
        if item is not None:
            task = asyncio.create_task(self.deliver(item, self.slot))
            self.deliveries.add(task)
            task.add_done_callback(self.deliveries.discard)

    async def on_substream(self, index: int, seq: int, frames, received: float) -> None:
        """v1.1: one sub-stream's frames -> the session's aligner -> the frames it releases on the model's clock."""
        check_finite(frames, self.substreams.streams[index].channels, seq)
        aligned, gaps = self.substreams.push(index, seq, frames)
        for gap in gaps:
            await self.send(gap.model_dump_json())
        limit = self.rt.settings.max_frames_per_message  # what the buffer is sized for; a catch-up can release more
        for start in range(0, len(aligned.frames), limit):
            await self.on_frames(aligned.first_seq + start, aligned.frames[start : start + limit], received)

    async def deliver(self, item: WorkItem, slot: StreamSlot) -> None:
        """Wait for the item's forecast and send it if its slot still wants it; the item leaves the slot either way."""
        try:
            try:
                await item.future
            except Exception as error:
                seq = item.context.seq
                log.exception("inference failed for session %s", self.id)
                await self.report(ProtocolError("inference_failed", f"inference failed for the window ending at seq {seq}: {error}", seq))
                return
            if slot.in_order(item):
                await self.send_prediction(item)
        finally:
            slot.release(item)

    async def notify(self, seq: int, code: str, channels: list[int], reason: str) -> None:
        """One notice per channel (indices into the session's channels); a degraded one is counted."""
        if code == "forecast_degraded":
            self.served.metrics.degraded[reason].inc(len(channels))
        for c in channels:
            await self.send(ChannelNotice(code=code, seq=seq, channel=self.channels[c], reason=reason).model_dump_json())

    def score(self, scored) -> None:
        """The forecasts whose truth just arrived, into the session's series (kneecast_forecast_abs_error_deg, ...)."""
        if scored is None:
            return
        error, counted, missed, width = self.accuracy
        for j, histogram in enumerate(error):
            for value in scored.abs_error_deg[:, j]:
                histogram.observe(value)
        for i, coverage in enumerate(counted):
            for j, counter in enumerate(coverage):
                counter.inc(len(scored.missed))
                missed[i][j].inc(int(scored.missed[:, i, j].sum()))
                width[i][j].inc(2.0 * float(scored.half_width_deg[:, i, j].sum()))

    def intervals(self, forecast) -> list[Interval] | None:
        if not self.start.intervals:
            return None
        lower, upper = self.live.bounds(forecast)
        return [Interval(coverage=c, lower_deg=lower[i].tolist(), upper_deg=upper[i].tolist()) for i, c in enumerate(self.start.intervals)]

    async def send_prediction(self, item: WorkItem) -> None:
        outputs = item.outputs[0]
        total = time.perf_counter() - item.context.received
        forecast = outputs[self.horizon_index]
        intervals = self.intervals(forecast)
        if self.live is not None:
            self.live.forecast(item.context.seq, forecast)
        prediction = Prediction(
            seq=item.context.seq, horizons_ms=self.horizons_ms, knee_angle_deg=forecast.tolist(), intervals=intervals,
            trajectory=outputs.tolist() if self.start.trajectory else None,
            latency_ms=Latency(queue=item.queue_s * 1e3, inference=item.inference_s * 1e3, total=total * 1e3),
            batch_size=item.batch_size, stale_replaced=self.slot.take_stale(),
        )  # fmt: skip
        await self.send(prediction.model_dump_json(exclude_none=True))
        self.served.metrics.end_to_end.observe(total)
        self.served.metrics.stream_predictions.inc()

    # --- model versions unloaded under the session -----------------------------------------------

    def can_move_to(self, other: ModelRuntime) -> bool:
        """Whether the session may go on with `other` as it is: it pinned no version, and `other` reads the
        same channels, window, rate and preprocessing and forecasts what the session asked for."""
        old, new = self.served.model, other.model
        if self.start.version is not None or (old.channel_names, old.seq_len, old.sample_rate_hz) != (new.channel_names, new.seq_len, new.sample_rate_hz):
            return False
        if self.served.preprocessing != other.preprocessing or (self.start.trajectory and old.pred_len != new.pred_len):
            return False
        try:
            other.interval_half_widths(self.start.intervals, self.horizon_index)  # refuses a coverage it did not calibrate
            return other.horizon_indices(self.horizons_ms)[1].tolist() == self.horizon_index.tolist()
        except ProtocolError:
            return False

    async def move_to(self, other: ModelRuntime, grace_s: float) -> None:
        """Go on with `other`: the window, the filters' state and the live scoring stay; what is in flight
        on the old version is answered first, and the newest window completed meanwhile goes to `other`."""
        self.moving = True
        try:
            if self.deliveries:
                await asyncio.wait(list(self.deliveries), timeout=grace_s)
            old = self.slot
            self.slot = StreamSlot(other.engine, old.client_lag_s, old.max_client_lag_s)
            self.slot.last_sent_seq, self.slot.stale = old.last_sent_seq, old.stale
            self.served.metrics.sessions.dec()
            self.served = other
            other.metrics.sessions.inc()
            if self.live is not None:
                self.accuracy = other.metrics.accuracy(self.horizons_ms, self.start.intervals or [])
        finally:
            self.moving = False
        held, self.held = self.held, None
        if held is not None:
            self.offer(*held)

    # --- shutdown --------------------------------------------------------------------------------

    async def close_going_away(self, grace_s: float, why: ProtocolError | None = None) -> None:
        """Let in-flight predictions go out (up to grace_s), then close with 1001 (`why`: shutting_down)."""
        if self.deliveries:
            await asyncio.wait(list(self.deliveries), timeout=grace_s)
        await self.report(why or ProtocolError("shutting_down", "the server is shutting down"))

    def cleanup(self) -> None:
        if self.slot is not None:
            self.slot.close()
            self.served.metrics.sessions.dec()
        for task in self.deliveries:
            task.cancel()
        for observer in self.observers:
            observer.end()
        self.closed = True


async def stream_endpoint(ws: WebSocket) -> None:
    runtime: Runtime = ws.app.state.runtime
    await ws.accept(subprotocol=websocket_subprotocol(ws))
    session = Session(ws, runtime)
    if not websocket_token_ok(ws, runtime.settings.auth_token):
        await session.report(ProtocolError("unauthorized", UNAUTHORIZED))
        return
    if runtime.draining:
        await session.report(ProtocolError("shutting_down", "the server is shutting down"))
        return
    if len(runtime.sessions) >= runtime.settings.max_sessions:
        limit = runtime.settings.max_sessions
        await session.report(ProtocolError("too_many_sessions", f"{limit} sessions are open, the limit is {limit}; retry later"))
        return
    runtime.sessions.add(session)
    try:
        await session.run()
    except Exception:
        log.exception("session %s failed", session.id)
        await session.report(ProtocolError("internal_error", "internal server error; see the server log"))
    finally:
        session.cleanup()
        runtime.sessions.discard(session)
