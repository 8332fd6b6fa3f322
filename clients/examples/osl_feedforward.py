"""An Open Source Leg knee controller fed kneecast's forecast (docs/closed-loop.md, "On an Open Source Leg").

The `opensourceleg` SDK's soft-real-time loop runs at the recording's rate. Each iteration reads the
wearer's sensors, hands the frame to kneecast (a session on a thread of its own, so the loop never
waits on the network), and commands the knee actuator's output position with the feedforward: the
newest forecast that has arrived, read at the step that covers the actuator's lag from now (the
frames since the forecast's window ended count, so the service's latency is paid for). Until the
first forecast arrives, and whenever none is newer than `--max-age-ms`, the command is the measured
angle.

    python -m kneecast.clients.examples.osl_feedforward synthetic --url ws://127.0.0.1:8000/v1/stream --offline

`--offline` runs without a leg: the actuator is the SDK's own `DephyActuator(offline=True)` (its
OfflineMixin stubs the hardware calls; the control-mode checks, gear ratio and loop are the SDK's),
and the sensors are a recording played one frame per iteration (`RecordedSensors`, an SDK
`SensorBase`). On a leg, replace `RecordedSensors` with the amplifier and encoders the model reads and
drop `--offline`. Since an offline actuator does not move, the report tracks the commands with the
stated actuator model of `kneecast closed-loop` (a transport delay and a second-order position loop).

`opensourceleg` 3.5.0 pins numpy < 2, which the training tools cannot share: install it beside the
serving package in an environment of its own (`pip install 'kneecast[osl]'`; `make osl-example`).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np
from opensourceleg.actuators.base import CONTROL_MODES
from opensourceleg.actuators.dephy import DephyActuator
from opensourceleg.logging import LOGGER, LogLevel
from opensourceleg.sensors.base import SensorBase
from opensourceleg.utilities import SoftRealtimeLoop

from kneecast.clients.closed_loop import Actuator, model_frames
from kneecast.clients.replay import load_recording
from kneecast.clients.stream import KneecastError, Prediction, StreamClient, read_messages
from kneecast.provenance import provenance, record_command

KNEE_GEAR_RATIO = 41.4  # the Open Source Leg knee's belt-and-pulley reduction (the SDK's examples use it)


class RecordedSensors(SensorBase):
    """The wearer's sensors on a bench: a recording's frames (the model's channels), one per update()."""

    def __init__(self, frames: np.ndarray, knee: np.ndarray, tag: str = "recording"):
        super().__init__(tag=tag, offline=False)
        self.frames, self.knee, self.index, self.streaming = frames, knee, -1, False

    def start(self) -> None:
        self.streaming = True

    def stop(self) -> None:
        self.streaming = False

    def update(self) -> None:
        self.index += 1

    @property
    def done(self) -> bool:
        return self.index >= len(self.frames) - 1

    @property
    def data(self) -> np.ndarray:
        return self.frames[self.index]

    @property
    def knee_deg(self) -> float:
        return float(self.knee[self.index])

    @property
    def is_streaming(self) -> bool:
        return self.streaming


class ForecastLink:
    """A kneecast session on its own thread and event loop: `send(seq, frame)` never blocks the control
    loop, `latest` is the newest forecast that has arrived (a Prediction with its trajectory), and
    `channels` the model's, in the order frames are sent (from the session's `ready`)."""

    def __init__(self, url: str, stride: int, model: str | None, token: str | None):
        self.url, self.stride, self.model, self.token = url, stride, model, token
        self.channels: list[str] = []
        self.latest: Prediction | None = None
        self.received, self.errors = 0, {}
        self.started = threading.Event()
        self.failure: BaseException | None = None
        self.thread = threading.Thread(target=self._thread, name="kneecast-link", daemon=True)

    def start(self, timeout_s: float = 30.0) -> None:
        self.thread.start()
        if not self.started.wait(timeout_s) or self.failure is not None:
            raise RuntimeError(f"no kneecast session at {self.url}: {self.failure or 'timed out'}")

    def send(self, seq: int, frame: np.ndarray) -> None:
        self.loop.call_soon_threadsafe(self.queue.put_nowait, (seq, frame))

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.queue.put_nowait, None)
        self.thread.join(10.0)

    def _thread(self) -> None:
        try:
            asyncio.run(self._run())
        except BaseException as error:  # reported by start() or close()
            self.failure = error
            self.started.set()

    async def _run(self) -> None:
        self.loop, self.queue = asyncio.get_running_loop(), asyncio.Queue()
        async with StreamClient(self.url, token=self.token) as client:
            ready = await client.start(stride=self.stride, encoding="binary", trajectory=True, model=self.model)
            self.channels = list(ready.channels)
            reader = asyncio.create_task(read_messages(client, self._on_message, self._on_error))
            self.started.set()
            done = False
            while not done:
                batch = [await self.queue.get()]
                while not self.queue.empty():
                    batch.append(self.queue.get_nowait())
                done = batch[-1] is None  # close() puts None after the last frame
                frames = [item for item in batch if item is not None]
                if frames:
                    await client.send_frames(np.stack([frame for _, frame in frames]), seq=frames[0][0])
            await asyncio.sleep(0.3)  # the last forecasts
            reader.cancel()

    def _on_message(self, message) -> None:
        if isinstance(message, Prediction):
            self.latest = message
            self.received += 1

    def _on_error(self, error: KneecastError) -> None:
        self.errors[error.code] = self.errors.get(error.code, 0) + 1


def feedforward(latest: Prediction | None, seq: int, measured: float, horizon: int, max_age: int) -> tuple[float, bool]:
    """(command in degrees, whether it came from a forecast): the forecast's trajectory at the step that
    covers `horizon` frames from `seq`, its last step when that is beyond its reach."""
    if latest is None or seq - latest.seq > max_age:
        return measured, False
    step = min(seq - latest.seq + horizon, len(latest.trajectory))
    return latest.trajectory[step - 1], True


def run(recording: str, url: str, *, lag_ms: float = 40.0, seconds: float | None = None, stride: int = 10,
        model: str | None = None, token: str | None = None, offline: bool = True, max_age_ms: float = 100.0,
        fmt: str | None = None, seed: int = 11) -> dict:
    """The controller over one recording; the figures of the run."""
    # The SDK logs to ./logger_<time>.log at DEBUG by default, and its offline stubs log every call:
    # 5 MB for 30 s at 1 kHz. INFO keeps the file to what a run says once.
    LOGGER.set_file_level(LogLevel.INFO)
    trial = load_recording(recording, fmt=fmt, seconds=seconds, seed=seed)
    link = ForecastLink(url, stride, model, token)
    link.start()
    frames, knee = model_frames(trial, link.channels), trial.target.astype(np.float64)
    rate = trial.sample_rate_hz
    if seconds is not None:
        frames, knee = frames[: int(seconds * rate)], knee[: int(seconds * rate)]
    actuator_model = Actuator(lag_ms)
    horizon = int(round((lag_ms + actuator_model.group_delay_ms) * rate / 1e3))
    sensors = RecordedSensors(frames, knee)
    commanded, from_forecast, periods = np.empty(len(frames)), np.zeros(len(frames), bool), []
    with DephyActuator(tag="knee", gear_ratio=KNEE_GEAR_RATIO, frequency=int(rate), offline=offline) as joint, sensors:
        joint.set_control_mode(CONTROL_MODES.POSITION)
        joint.set_position_gains()
        last = time.monotonic()
        for _ in SoftRealtimeLoop(dt=1.0 / rate, report=False, maintain_original_phase=True):  # n iterations take n * dt
            sensors.update()
            joint.update()
            seq = sensors.index
            link.send(seq, sensors.data)
            command, fed = feedforward(link.latest, seq, sensors.knee_deg, horizon, int(max_age_ms * rate / 1e3))
            joint.set_output_position(math.radians(command))
            commanded[seq], from_forecast[seq] = command, fed
            now = time.monotonic()
            periods.append(now - last)
            last = now
            if sensors.done:
                break
        mode = joint.mode.name
    link.close()
    if link.failure is not None:
        raise RuntimeError(f"the kneecast session failed: {link.failure}")
    start = int(np.argmax(from_forecast)) + int(0.3 * rate) if from_forecast.any() else len(knee)
    tracked = {name: actuator_model.track(command, rate)[start:] - knee[start:]
               for name, command in (("hold", knee), ("kneecast", commanded))}  # fmt: skip
    rms = {name: float(np.sqrt(np.mean(error**2))) if len(error) else float("nan") for name, error in tracked.items()}
    period_ms = np.asarray(periods[1:]) * 1e3
    return {"recording": trial.name, "offline": offline, "actuator": "DephyActuator", "control_mode": mode,
            "lag_ms": lag_ms, "horizon_ms": horizon * 1e3 / rate, "frames": len(frames), "iterations": len(periods),
            "forecasts_received": link.received, "errors": link.errors,
            "commands_from_forecast": float(from_forecast[start:].mean()) if start < len(knee) else 0.0,
            "loop_period_ms": {"p50": float(np.median(period_ms)), "p99": float(np.percentile(period_ms, 99))},
            "tracking_rms_deg": rms, "rms_reduction_vs_hold": 1.0 - rms["kneecast"] / rms["hold"]}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="osl_feedforward", description=__doc__.splitlines()[0])
    parser.add_argument("recording", help="'synthetic', or a recording kneecast replay reads")
    parser.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream")
    parser.add_argument("--lag-ms", type=float, default=40.0, help="the actuator's transport delay (default 40)")
    parser.add_argument("--seconds", type=float, help="run on the first SECONDS of the recording")
    parser.add_argument("--stride", type=int, default=10)
    parser.add_argument("--model", help="served model (default: the server's default)")
    parser.add_argument("--format", dest="fmt", help="the recording's format, as `kneecast replay --format`")
    parser.add_argument("--seed", type=int, default=11, help="synthetic: the person's seed (default 11, one the bundled model never saw)")
    parser.add_argument("--token")
    parser.add_argument("--offline", action="store_true", help="no leg: the SDK's offline actuator")
    parser.add_argument("--json", type=Path, help="write the figures to this file")
    args = parser.parse_args(argv)
    record_command(sys.argv[1:] if argv is None else argv, program=("python", "-m", "kneecast.clients.examples.osl_feedforward"))
    figures = run(args.recording, args.url, lag_ms=args.lag_ms, seconds=args.seconds, stride=args.stride, model=args.model,
                  token=args.token, offline=args.offline, fmt=args.fmt, seed=args.seed)  # fmt: skip
    print(json.dumps(figures, indent=1))
    if args.json:  # with the CPU, date, commit and command, as every kneecast report
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"provenance": provenance(), **figures}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
