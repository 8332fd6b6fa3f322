"""/v1/stream against a real uvicorn server on 127.0.0.1 with a real `websockets` client (docs/PROTOCOL.md §1)."""

from __future__ import annotations

import asyncio
import gc
import json
import re
import struct
import threading
import time
import urllib.request

import numpy as np
import pytest
import websockets
from prometheus_client.parser import text_string_to_metric_families

from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import MODELS, REPO, walking_frames

TIMEOUT = 10.0


@pytest.fixture(scope="module")
def trial(reference):
    data = walking_frames(3)
    assert data.shape[1] == reference.n_channels
    return np.ascontiguousarray(data[:1200])


@pytest.fixture(scope="module")
def server():
    settings = Settings(model_repository=MODELS, max_sessions=12, max_frames_per_message=200, max_message_bytes=64 * 1024,
                        max_gap_frames=20, warmup_runs=2)  # fmt: skip
    with BackgroundServer(settings) as running:
        yield running


def metric_samples(url: str) -> dict[str, float]:
    text = urllib.request.urlopen(f"{url}/metrics", timeout=TIMEOUT).read().decode()
    samples = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            labels = ",".join(f"{k}={v}" for k, v in sorted(sample.labels.items()))
            samples[f"{sample.name}{{{labels}}}"] = sample.value
    return samples


def frames_message(seq: int, frames: np.ndarray, encoding: str):
    if encoding == "binary":
        return struct.pack("<QI", seq, len(frames)) + np.ascontiguousarray(frames, dtype="<f4").tobytes()
    return json.dumps({"type": "frames", "seq": seq, "data": frames.tolist()})


async def recv(ws) -> dict:
    return json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))


async def start(ws, **fields) -> dict:
    await ws.send(json.dumps({"type": "start", **fields}))
    return await recv(ws)


async def stream_closed_loop(url, data, reference, encoding="json", channels=None, chunk=10, first_seq=0, **start_fields):
    """Stream `data` in `chunk`-frame messages, reading each reply before the next send (no stale windows).

    Returns (ready, predictions, warmings) and checks every forecast against onnxruntime run directly.
    """
    order = None if channels is None else [channels.index(name) for name in reference.channel_names]
    async with websockets.connect(url) as ws:
        ready = await start(ws, encoding=encoding, channels=channels, **start_fields)
        assert ready["type"] == "ready", ready
        predictions, warmings = [], 0
        for offset in range(0, len(data) - chunk + 1, chunk):
            await ws.send(frames_message(first_seq + offset, data[offset : offset + chunk], encoding))
            reply = await recv(ws)
            if reply["type"] == "warming":
                warmings += 1
                continue
            assert reply["type"] == "prediction", reply
            predictions.append(reply)
    seq_len = reference.seq_len
    index = [reference.horizons_ms.index(h) for h in ready["horizons_ms"]]
    ends = np.array([p["seq"] - first_seq for p in predictions])
    windows = np.stack([data[e - seq_len + 1 : e + 1] for e in ends])
    if order is not None:
        windows = windows[:, :, order]  # client order -> model order, as the service must map it
    expected = reference.run(windows.astype(np.float32))
    got = np.array([p["knee_angle_deg"] for p in predictions])
    np.testing.assert_allclose(got, expected[:, index], atol=1e-4, rtol=0)
    if start_fields.get("trajectory"):
        np.testing.assert_allclose(np.array([p["trajectory"] for p in predictions]), expected, atol=1e-4, rtol=0)
    return ready, predictions, warmings


@pytest.mark.parametrize("encoding", ["json", "binary"])
def test_forecasts_at_stride_equal_onnxruntime(server, reference, trial, encoding):
    ready, predictions, warmings = asyncio.run(
        stream_closed_loop(server.ws_url, trial[:600], reference, encoding, horizons_ms=[20, 60, 100], trajectory=True)
    )
    assert ready["seq_len"] == reference.seq_len and ready["limits"]["max_frames_per_message"] == 200
    assert warmings == 12  # 120 frames in 10-frame messages before the 128th arrives
    seqs = [p["seq"] for p in predictions]
    assert seqs[0] == reference.seq_len - 1 and np.all(np.diff(seqs) == 10)
    assert all(p["stale_replaced"] == 0 for p in predictions)
    latency = predictions[-1]["latency_ms"]
    assert 0 < latency["inference"] <= latency["total"] and latency["queue"] >= 0


def test_the_startup_heap_is_frozen_before_serving(server):
    """A full collection while sessions stream walks only what they allocated, not the models, routes and
    modules (service.app): unfrozen, one took the event loop 37 ms under the chaos mix."""
    assert gc.get_freeze_count() > 10_000


def test_client_channel_order_is_mapped(server, reference, trial):
    channels = list(reversed(reference.channel_names))
    shuffled = np.ascontiguousarray(trial[:400, ::-1])  # the client's columns in its own order
    asyncio.run(stream_closed_loop(server.ws_url, shuffled, reference, "binary", channels=channels, stride=5, chunk=5))


def test_eight_sessions_have_independent_buffers(server, reference, trial):
    async def main():
        # each session streams a different slice, scale and encoding, all at once
        jobs = [
            stream_closed_loop(server.ws_url, trial[40 * i : 40 * i + 400] * (1 + 0.1 * i), reference,
                               "binary" if i % 2 else "json", first_seq=1000 * i)
            for i in range(8)
        ]  # fmt: skip
        return await asyncio.gather(*jobs)

    results = asyncio.run(main())
    sessions = {ready["session"] for ready, _, _ in results}
    assert len(sessions) == 8
    assert all(len(predictions) == 28 for _, predictions, _ in results)


def test_gap_hold_reset_and_late_frames(server, reference, trial):
    data = trial[:400].copy()

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, stride=10, trajectory=True)
            for seq in range(0, 200, 10):
                await ws.send(frames_message(seq, data[seq : seq + 10], "json"))
                await recv(ws)
            # 5 frames missing (200..204): held at the value of frame 199
            await ws.send(frames_message(205, data[205:215], "json"))
            gap = await recv(ws)
            assert gap == {"type": "gap", "seq": 205, "expected_seq": 200, "frames": 5, "action": "held"}
            held = await recv(ws)
            assert held["type"] == "prediction" and held["seq"] == 207
            # late and duplicate frames: 210..214 are dropped, 215..219 appended
            await ws.send(frames_message(210, data[210:220], "json"))
            assert await recv(ws) == {"type": "gap", "seq": 210, "expected_seq": 215, "frames": 5, "action": "dropped"}
            assert (await recv(ws))["seq"] == 217
            # a gap longer than max_gap_frames (20): reset, warming again
            await ws.send(frames_message(300, data[300:310], "json"))
            assert await recv(ws) == {"type": "gap", "seq": 300, "expected_seq": 220, "frames": 80, "action": "reset"}
            assert await recv(ws) == {"type": "warming", "seq": 309, "frames_needed": reference.seq_len - 10}
            return held

    held = asyncio.run(main())
    window = data[207 - reference.seq_len + 1 : 208].copy()
    window[-8:-3] = data[199]  # frames 200..204 hold frame 199
    window[-3:] = data[205:208]
    np.testing.assert_allclose(held["trajectory"], reference.run(window[None])[0], atol=1e-4, rtol=0)


def test_freshest_window_wins(server, reference, trial):
    before = metric_samples(server.url).get("kneecast_stale_windows_replaced_total{model=focalgatednet,version=1}", 0)

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, stride=10, encoding="binary")
            await ws.send(frames_message(0, trial[:198], "binary"))  # completes 8 windows at once
            reply = await recv(ws)
            assert reply["type"] == "prediction" and reply["seq"] == 197 and reply["stale_replaced"] == 7, reply

    asyncio.run(main())
    after = metric_samples(server.url)["kneecast_stale_windows_replaced_total{model=focalgatednet,version=1}"]
    assert after - before == 7


def bad_inputs(n: int):
    good = np.zeros((10, n), np.float32)
    nan = good.copy()
    nan[3, 17] = np.nan
    return [
        ("{not json", "invalid_json"),
        (json.dumps([1, 2]), "invalid_message"),
        (json.dumps({"type": "hello"}), "unknown_message_type"),
        (json.dumps({"type": "frames", "seq": -1, "data": good.tolist()}), "invalid_message"),
        (json.dumps({"type": "frames", "seq": 0, "data": []}), "invalid_message"),
        (json.dumps({"type": "frames", "seq": 0, "data": [[0.0] * n, [0.0] * (n - 1)]}), "wrong_channel_count"),
        (json.dumps({"type": "frames", "seq": 0, "data": [[0.0] * (n - 1) + ["x"]]}), "invalid_message"),
        (json.dumps({"type": "frames", "seq": 0, "data": nan.tolist()}), "non_finite"),  # json writes NaN
        (json.dumps({"type": "frames", "seq": 0, "data": [[1e39] * n]}), "non_finite"),  # overflows float32
        (json.dumps({"type": "frames", "seq": 0, "data": [[0.0] * n] * 201}), "too_many_frames"),
        (frames_message(0, good, "binary"), "wrong_encoding"),
        (json.dumps({"type": "start"}), "already_started"),
    ]


def test_every_bad_input_gets_its_code_and_the_session_keeps_working(server, reference, trial):
    n = reference.n_channels

    async def main():
        async with websockets.connect(server.ws_url) as bystander, websockets.connect(server.ws_url) as ws:
            await start(bystander, encoding="binary")
            await ws.send(frames_message(0, trial[:10], "json"))
            assert (await recv(ws))["code"] == "not_started"
            for fields, code in [({"model": "other"}, "unknown_model"), ({"version": 99}, "unknown_model"),
                                 ({"channels": ["nope"] + reference.channel_names[1:]}, "unknown_channel"),
                                 ({"channels": reference.channel_names[:-1]}, "missing_channel"),
                                 ({"channels": reference.channel_names[:1] * 2 + reference.channel_names[1:]}, "duplicate_channel"),
                                 ({"horizons_ms": [20, 55.5]}, "unsupported_horizon"), ({"stride": 0}, "invalid_message"),
                                 ({"encoding": "xml"}, "invalid_message")]:  # fmt: skip
                error = await start(ws, **fields)
                assert error["type"] == "error" and error["code"] == code, (fields, error)
            assert (await start(ws))["type"] == "ready"  # a failed start leaves the session startable
            seq = 0
            for message, code in bad_inputs(n):
                await ws.send(message)
                error = await recv(ws)
                assert error["type"] == "error" and error["code"] == code and error["message"], (code, error)
                await ws.send(frames_message(seq, trial[seq : seq + 10], "json"))  # the session still works
                assert (await recv(ws))["type"] == "warming"
                seq += 10
                await bystander.send(frames_message(seq, trial[seq : seq + 10], "binary"))  # so does the other one
                assert (await recv(bystander))["type"] in ("warming", "gap")
            non_finite = [m for m, c in bad_inputs(n) if c == "non_finite"][0]
            await ws.send(non_finite)
            assert "frame 3, channel 17" in (await recv(ws))["message"]

        async with websockets.connect(server.ws_url) as ws:  # binary-only errors
            await start(ws, encoding="binary")
            for message, code in [(b"\x00" * 5, "bad_binary_header"), (struct.pack("<QI", 0, 0), "bad_binary_header"),
                                  (struct.pack("<QI", 0, 2) + b"\x00" * (4 * n), "wrong_channel_count"),
                                  (struct.pack("<QI", 0, 201) + b"\x00" * (4 * n * 201), "too_many_frames"),
                                  (frames_message(0, np.full((2, n), np.inf, np.float32), "binary"), "non_finite"),
                                  (frames_message(0, trial[:10], "json"), "wrong_encoding")]:  # fmt: skip
                await ws.send(message)
                assert (await recv(ws))["code"] == code
            await ws.send(frames_message(0, trial[:10], "binary"))
            assert (await recv(ws))["type"] == "warming"

    asyncio.run(main())
    samples = metric_samples(server.url)
    assert samples["kneecast_errors_total{code=non_finite,model=focalgatednet,version=1}"] >= 4


def test_message_too_large_is_refused_unread_and_closes_with_1009(server, reference):
    """Refused from its frame header (the server never reads the payload): 1009, a reason with both sizes."""
    counter = "kneecast_errors_total{code=message_too_large,model=,version=}"
    before = metric_samples(server.url)[counter]

    async def main():
        async with websockets.connect(server.ws_url, max_size=None) as ws:
            await start(ws, encoding="binary")
            await ws.send(b"\x00" * (64 * 1024 + 1))
            with pytest.raises(websockets.ConnectionClosed):
                await recv(ws)
            assert ws.close_code == 1009
            assert ws.close_reason == "frame with 65537 bytes exceeds limit of 65536 bytes"

    asyncio.run(main())
    assert metric_samples(server.url)[counter] == before + 1


def test_abrupt_disconnect_cleans_up_the_session(server, trial):
    gauge = "kneecast_active_sessions{model=focalgatednet,version=1}"
    before = metric_samples(server.url)[gauge]

    async def main():
        ws = await websockets.connect(server.ws_url)
        await start(ws, encoding="binary", stride=1)
        for seq in range(0, 300, 10):
            await ws.send(frames_message(seq, trial[seq : seq + 10], "binary"))
        assert metric_samples(server.url)[gauge] == before + 1
        ws.transport.abort()  # TCP reset mid-stream, no close handshake

    asyncio.run(main())
    deadline = time.monotonic() + TIMEOUT
    while metric_samples(server.url)[gauge] != before and time.monotonic() < deadline:
        time.sleep(0.05)
    assert metric_samples(server.url)[gauge] == before
    assert len(server.runtime.sessions) == before


EVERY_METRIC = [
    "kneecast_inference_seconds_bucket", "kneecast_queue_wait_seconds_bucket", "kneecast_end_to_end_seconds_bucket",
    "kneecast_batch_size_bucket", "kneecast_frames_received_total", "kneecast_predictions_sent_total",
    "kneecast_stale_windows_replaced_total", "kneecast_errors_total", "kneecast_http_requests_total",
    "kneecast_active_sessions", "kneecast_model_info",
]  # fmt: skip


def test_metrics_parse_and_hold_every_metric(server, reference, trial):
    asyncio.run(stream_closed_loop(server.ws_url, trial[:200], reference, "binary"))
    urllib.request.urlopen(f"{server.url}/v2/health/live", timeout=TIMEOUT)
    samples = metric_samples(server.url)
    names = {key.split("{")[0] for key in samples}
    assert set(EVERY_METRIC) <= names, set(EVERY_METRIC) - names
    variant = reference.variant
    assert samples[f"kneecast_model_info{{model=focalgatednet,runtime=onnxruntime,variant={variant},version={reference.version}}}"] == 1
    assert samples["kneecast_frames_received_total{model=focalgatednet,version=1}"] > 0
    # buckets resolve 0.5-10 ms
    bounds = sorted(float(k.split("le=")[1].split(",")[0]) for k in samples
                    if k.startswith("kneecast_inference_seconds_bucket") and "+Inf" not in k)  # fmt: skip
    inside = [b for b in bounds if 0.0005 <= b <= 0.01]
    assert len(inside) >= 12 and max(np.diff(inside)) <= 0.002
    # the shipped Grafana dashboard queries only series the server exports (the interval counters
    # once a session has asked for intervals and had a forecast scored)
    asyncio.run(stream_closed_loop(server.ws_url, trial[:400], reference, "json", intervals=[0.9]))
    names = {key.split("{")[0] for key in metric_samples(server.url)}
    dashboard = json.loads((REPO / "deploy" / "grafana-dashboard.json").read_text())
    queried = {name for panel in dashboard["panels"] for target in panel["targets"]
               for name in re.findall(r"kneecast_\w+", target["expr"])}  # fmt: skip
    assert len(queried) >= 10 and queried <= names, queried - names


@pytest.fixture(scope="module")
def strict_server():
    settings = Settings(model_repository=MODELS, max_sessions=2, idle_timeout_s=0.5, auth_token="s3cret", warmup_runs=1)
    with BackgroundServer(settings) as running:
        yield running


def test_limits_close_with_their_codes(strict_server):
    auth = {"Authorization": "Bearer s3cret"}

    async def main():
        async with websockets.connect(strict_server.ws_url) as ws:  # no token
            assert (await recv(ws))["code"] == "unauthorized"
            with pytest.raises(websockets.ConnectionClosed):
                await recv(ws)
            assert ws.close_code == 1008
        async with websockets.connect(strict_server.ws_url, additional_headers=auth) as a, \
                websockets.connect(strict_server.ws_url, additional_headers=auth) as b:  # fmt: skip
            await start(a)
            await start(b)
            async with websockets.connect(strict_server.ws_url, additional_headers=auth) as third:
                error = await recv(third)
                assert error["code"] == "too_many_sessions" and "2" in error["message"]
                with pytest.raises(websockets.ConnectionClosed):
                    await recv(third)
                assert third.close_code == 1013
            # both idle past 0.5 s
            assert (await recv(a))["code"] == "idle_timeout"
            with pytest.raises(websockets.ConnectionClosed):
                await recv(a)
            assert a.close_code == 1001

    asyncio.run(main())


def test_a_session_that_keeps_sending_outlives_its_idle_timeout(strict_server, trial):
    """The idle deadline moves with the traffic (at most once per slack, not per message): 1.5 s of
    messages every 50 ms stays open past three idle timeouts of 0.5 s; silence then closes it, between
    0.5 s and 0.5 s + slack (0.05 s) plus delivery."""

    async def main():
        async with websockets.connect(strict_server.ws_url, additional_headers={"Authorization": "Bearer s3cret"}) as ws:
            await start(ws, encoding="binary", stride=10000)
            for k in range(30):
                await ws.send(frames_message(10 * k, trial[10 * k : 10 * k + 10], "binary"))
                await asyncio.sleep(0.05)
            replies = []
            quiet_from = time.monotonic()
            while (reply := await recv(ws))["type"] != "error":
                replies.append(reply["type"])  # warming, then the first window's forecast
            assert reply["code"] == "idle_timeout", reply
            assert set(replies) <= {"warming", "prediction"}  # no error while it sent
            assert 0.45 <= time.monotonic() - quiet_from <= 2.0

    asyncio.run(main())


def test_graceful_shutdown_sends_in_flight_then_closes_1001(reference, trial):
    settings = Settings(model_repository=MODELS, warmup_runs=1)
    server = BackgroundServer(settings).start()
    stopped = threading.Event()

    async def main():
        async with websockets.connect(server.ws_url) as ws:
            await start(ws, encoding="binary")
            for seq in range(0, 200, 10):
                await ws.send(frames_message(seq, trial[seq : seq + 10], "binary"))
                await recv(ws)
            threading.Thread(target=lambda: (server.stop(), stopped.set())).start()
            messages = []
            with pytest.raises(websockets.ConnectionClosed):
                while True:
                    messages.append(await recv(ws))
            assert messages[-1]["code"] == "shutting_down", messages
            assert ws.close_code == 1001

    asyncio.run(main())
    assert stopped.wait(TIMEOUT)
    with pytest.raises(OSError):
        urllib.request.urlopen(f"{server.url}/v2/health/live", timeout=2)


def test_several_inference_workers_forecast_what_onnxruntime_does(reference, trial):
    """Two workers sharing the queue and the session: 8 concurrent sessions still get exact forecasts."""
    engine_threads = lambda: {t for t in threading.enumerate() if t.name.startswith("kneecast-engine-")}  # noqa: E731
    before = engine_threads()  # other module servers' workers
    settings = Settings(model_repository=MODELS, model=["focalgatednet"], inference_workers=2, intra_op_threads=1, max_batch=2, warmup_runs=1)
    with BackgroundServer(settings) as running:
        assert sorted(t.name for t in engine_threads() - before) == ["kneecast-engine-focalgatednet-0", "kneecast-engine-focalgatednet-1"]

        async def main():
            jobs = [stream_closed_loop(running.ws_url, trial[40 * i : 40 * i + 400] * (1 + 0.1 * i), reference, "binary")
                    for i in range(8)]  # fmt: skip
            return await asyncio.gather(*jobs)

        results = asyncio.run(main())
        assert all(len(predictions) == 28 for _, predictions, _ in results)
        assert all(p["batch_size"] <= 2 for _, predictions, _ in results for p in predictions)

        async def flood():
            """Open loop, as fast as possible: two forecasts of a session are often computed at once."""
            data = np.concatenate([trial] * 3)  # 3600 frames
            async with websockets.connect(running.ws_url) as ws:
                await start(ws, stride=10, encoding="binary")
                for seq in range(0, 3000, 10):
                    await ws.send(frames_message(seq, data[seq : seq + 10], "binary"))
                await asyncio.sleep(1.0)  # let the flood drain, then one last window that is surely served
                await ws.send(frames_message(3000, data[3000:3010], "binary"))
                seqs, stale = [], 0
                while not seqs or seqs[-1] != 3007:
                    reply = await asyncio.wait_for(recv(ws), 10)
                    if reply["type"] == "prediction":
                        seqs.append(reply["seq"])
                        stale += reply["stale_replaced"]
                return seqs, stale

        async def floods():
            return await asyncio.gather(*(flood() for _ in range(4)))

        for seqs, stale in asyncio.run(floods()):
            assert seqs == sorted(set(seqs)), "predictions must arrive in increasing seq"
            assert len(seqs) + stale == (3010 - 128) // 10 + 1  # every window forecast or counted stale
    assert engine_threads() - before == set()  # shutdown joined both workers
