"""Protocol v1.1 sub-streams (docs/PROTOCOL.md §7) against a real uvicorn server and a real WebSocket client."""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest
import websockets

from kneecast.gait.alignment import StreamSpec, align_offline
from kneecast.protocol import encode_binary_frames, encode_json_frames
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS, walking_frames

TIMEOUT = 10.0
MAX_GAP = 20


@pytest.fixture(scope="module")
def trial(reference):
    return walking_frames(3, 1000)


@pytest.fixture(scope="module")
def server():
    settings = Settings(model_repository=MODELS, max_gap_frames=MAX_GAP, max_frames_per_message=200, warmup_runs=2)
    with BackgroundServer(settings) as running:
        yield running


def split(reference, trial):
    """The trial as two sub-streams: EMG + goniometers at 1 kHz, the IMU at 200 Hz (every 5th frame)."""
    names = reference.channel_names
    imu = [n for n in names if "_Accel_" in n or "_Gyro_" in n]
    fast = [n for n in names if n not in imu]
    columns = lambda chosen: [names.index(n) for n in chosen]  # noqa: E731
    streams = [{"name": "emg", "rate_hz": 1000.0, "channels": fast}, {"name": "imu", "rate_hz": 200.0, "channels": imu}]
    return streams, trial[:, columns(fast)], trial[::5, columns(imu)]


async def recv(ws) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))


async def start(ws, **fields) -> dict:
    await ws.send(json.dumps({"type": "start", **fields}))
    return await recv(ws)


async def send_rounds(ws, fast, slow, encoding, skip_slow=range(0)) -> list[dict]:
    """Per 10 ms round: the IMU's 2 samples, then the fast stream's 10 (so the IMU is up to 6 ms ahead:
    the sessions set max_wait_ms to the 10 ms a message spans); returns every server message until the last window's forecast (or a quiet second)."""
    messages = []

    async def reader():
        while True:
            try:
                messages.append(await asyncio.wait_for(ws.recv(), 1.0))
            except (asyncio.TimeoutError, websockets.ConnectionClosed):
                return

    task = asyncio.create_task(reader())
    for r in range(len(fast) // 10):
        for stream, name, seq, frames in ((1, "imu", 2 * r, slow[2 * r : 2 * r + 2]), (0, "emg", 10 * r, fast[10 * r : 10 * r + 10])):
            if stream == 1 and r in skip_slow:
                continue
            await ws.send(encode_binary_frames(seq, frames, stream) if encoding == "binary" else encode_json_frames(seq, frames, name))
        await asyncio.sleep(0.003)  # paced, so that few windows are replaced as stale
    await task
    return [json.loads(m) for m in messages]


def expected_windows(reference, streams, fast, slow, ends):
    """Each forecast's window from the offline interpolation of the two sub-streams onto the 1 kHz clock."""
    specs = [StreamSpec(s["name"], s["rate_hz"], len(s["channels"])) for s in streams]
    recorded = [(np.arange(len(fast)) / 1000.0, fast), (np.arange(len(slow)) / 200.0, slow)]
    aligned = align_offline(recorded, specs, 1000.0, 0, int(max(ends)) + 1)
    order = [[*streams[0]["channels"], *streams[1]["channels"]].index(n) for n in reference.channel_names]
    return np.stack([aligned[e - reference.seq_len + 1 : e + 1][:, order] for e in ends])


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_two_sub_streams_are_aligned_and_forecast_like_offline_interpolation(server, reference, trial, encoding):
    streams, fast, slow = split(reference, trial)

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            ready = await start(ws, streams=streams, encoding=encoding, trajectory=True, max_wait_ms=10)
            assert ready["type"] == "ready", ready
            assert ready["channels"] == [*streams[0]["channels"], *streams[1]["channels"]]
            return await send_rounds(ws, fast, slow, encoding)

    messages = asyncio.run(main())
    assert not [m for m in messages if m["type"] in ("gap", "error")], messages
    predictions = [m for m in messages if m["type"] == "prediction"]
    assert len(predictions) >= 20  # of 88 windows: the real-time policy may replace some on a busy machine
    ends = np.array([p["seq"] for p in predictions])
    assert ends[0] >= reference.seq_len - 1 and np.all((ends - ends[0]) % 10 == 0)
    expected = reference.run(expected_windows(reference, streams, fast, slow, ends))
    np.testing.assert_allclose(np.array([p["trajectory"] for p in predictions]), expected, atol=1e-4, rtol=0)


def test_one_stream_at_the_model_rate_is_the_v1_stream(server, reference, trial):
    streams = [{"name": "all", "rate_hz": 1000.0, "channels": reference.channel_names}]

    async def main(**fields):
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, encoding="binary", **fields)
            replies = []
            for seq in range(0, 400, 10):
                await ws.send(encode_binary_frames(seq, trial[seq : seq + 10]))
                replies.append(await recv(ws))
            return replies

    v11, v1 = asyncio.run(main(streams=streams)), asyncio.run(main())
    strip = lambda m: {k: v for k, v in m.items() if k not in ("latency_ms", "batch_size")}  # noqa: E731
    assert [strip(m) for m in v11] == [strip(m) for m in v1]


def test_a_silent_sub_stream_is_held_then_reset_past_max_gap_frames(server, reference, trial):
    streams, fast, slow = split(reference, trial)

    async def main(skip):
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, streams=streams, encoding="binary", max_wait_ms=10)
            return await send_rounds(ws, fast, slow, "binary", skip_slow=skip)

    held = [m for m in asyncio.run(main(range(30, 32))) if m["type"] == "gap"]  # 20 ms without IMU samples: past its
    # newest sample's period (5 ms) and the 10 ms wait, so some frames hold it
    assert [(g["stream"], g["action"]) for g in held] == [("imu", "held")]
    assert 0 < held[0]["frames"] <= MAX_GAP and held[0]["seq"] == held[0]["expected_seq"] + held[0]["frames"]
    reset = [m for m in asyncio.run(main(range(30, 36))) if m["type"] == "gap"]  # 60 ms: past max_gap_frames
    assert reset[0]["stream"] == "imu" and reset[0]["action"] == "reset" and reset[0]["frames"] == MAX_GAP
    assert reset[1]["action"] == "reset" and "stream" not in reset[1]  # the aligned seq jumped: the buffer restarts


def test_a_catch_up_releasing_more_frames_than_a_message_may_hold_is_forecast(server, reference, trial):
    streams, fast, slow = split(reference, trial)

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, streams=streams, encoding="binary", max_wait_ms=1000)
            for seq in range(0, 1000, 200):  # 1 s of the fast stream, waiting for the IMU
                await ws.send(encode_binary_frames(seq, fast[seq : seq + 200], 0))
            await ws.send(encode_binary_frames(0, slow[:180], 1))  # the IMU's 900 ms at once: 896 frames released
            replies = []
            try:
                while True:
                    replies.append(json.loads(await asyncio.wait_for(ws.recv(), 2.0)))
            except asyncio.TimeoutError:
                return replies

    replies = asyncio.run(main())
    assert replies and {r["type"] for r in replies} == {"prediction"}, replies  # fed to the buffer in slices it holds
    assert all(b["seq"] > a["seq"] for a, b in zip(replies, replies[1:])) and replies[-1]["seq"] >= 397


def test_bad_sub_stream_input_gets_its_code_and_the_session_keeps_working(server, reference, trial):
    streams, fast, slow = split(reference, trial)

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            refused = [
                await start(ws, streams=streams, channels=reference.channel_names),
                await start(ws, streams=[streams[0], {**streams[1], "name": "emg"}]),
                await start(ws, streams=[streams[0]]),
                await start(ws, streams=[{**streams[0], "rate_hz": 0}, streams[1]]),
            ]
            assert (await start(ws, streams=streams, encoding="json"))["type"] == "ready"
            await ws.send(encode_json_frames(0, slow[:2], "gyro"))
            refused.append(await recv(ws))
            await ws.send(encode_json_frames(0, fast[:2], "imu"))  # fast-stream frames under the IMU's name
            refused.append(await recv(ws))
            await ws.send(encode_json_frames(0, slow[:40], "imu"))
            await ws.send(encode_json_frames(0, fast[:200], "emg"))
            after = await recv(ws)
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, streams=streams, encoding="binary")
            await ws.send(encode_binary_frames(0, slow[:2], stream=2))
            refused.append(await recv(ws))
            await ws.send(encode_binary_frames(0, slow[:2, :5], stream=1))
            refused.append(await recv(ws))
        async with websockets.connect(server.ws_url) as ws:
            await start(ws)
            await ws.send(encode_json_frames(0, trial[:2], "emg"))
            refused.append(await recv(ws))
        return refused, after

    refused, after = asyncio.run(main())
    codes = [m.get("code") for m in refused]
    assert codes == ["invalid_message", "invalid_message", "missing_channel", "invalid_message", "unknown_stream",
                     "wrong_channel_count", "unknown_stream", "wrong_channel_count", "unknown_stream"], refused
    assert "either `channels` or `streams`" in refused[0]["message"] and "['emg']" in refused[1]["message"]
    assert "rate_hz" in refused[3]["message"] and "'gyro'" in refused[4]["message"]
    assert after["type"] == "prediction" and after["seq"] == 197, after  # the refused messages changed nothing
