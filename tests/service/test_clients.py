"""The client library and `kneecast replay` against a real server subprocess on 127.0.0.1.

Checks: streamed forecasts equal /predict on the same windows, JSON and binary; server errors
arrive as KneecastError with the protocol's code and the session survives recoverable ones;
/predict errors carry the status and the validation type; `predict(model=, version=)` picks among
served models; the README's example bodies work;
replay writes a CSV and a PNG for the real UCI recording and for a synthetic trial.
"""

from __future__ import annotations

import asyncio
import csv
import json
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from kneecast.clients import KneecastError, Prediction, StreamClient, predict
from kneecast.clients.http import models
from kneecast.clients.replay import load_recording, replay
from kneecast.cli import main as kneecast
from kneecast.loadtest.server_process import ServerProcess
from kneecast.service.background import free_port
from kneecast.service.repository import ModelRepository
from tests.common import MODELS, REPO, UCI, readme_commands, require_models, walking_frames

EXAMPLES = REPO / "clients" / "examples"


@pytest.fixture(scope="module")
def server():
    require_models()
    with ServerProcess(["--model-repository", str(MODELS), "--warmup-runs", "2", "--idle-timeout-s", "20"]) as running:
        yield running


@pytest.fixture(scope="module")
def frames():
    return walking_frames(5, 400)


async def lockstep(client: StreamClient, frames: np.ndarray, chunk: int = 10) -> list:
    """Send `chunk`-frame messages, reading the one answer each gets (warming or prediction)."""
    answers = []
    for start in range(0, len(frames) - chunk + 1, chunk):
        await client.send_frames(frames[start:start + chunk])
        answers.append(await client.recv(timeout=10))
    return answers


@pytest.mark.parametrize("encoding", ["binary", "json"])
def test_streamed_forecasts_equal_predict_on_the_same_windows(server, frames, encoding):
    async def run():
        async with StreamClient(server.ws_url) as client:
            ready = await client.start(horizons_ms=[20, 100], encoding=encoding)
            return ready, await lockstep(client, frames[:200])

    ready, answers = asyncio.run(run())
    assert ready.seq_len == 128 and ready.horizons_ms == [20.0, 100.0] and len(ready.channels) == frames.shape[1]
    warming = [a for a in answers if not isinstance(a, Prediction)]
    predictions = [a for a in answers if isinstance(a, Prediction)]
    assert len(warming) == 12 and all(w.type == "warming" for w in warming)
    assert [p.seq for p in predictions] == [127 + 10 * j for j in range(8)]  # seq_len, then every stride
    windows = np.stack([frames[p.seq - 127:p.seq + 1] for p in predictions])
    batch = predict(server.http_url, windows, horizons_ms=[20, 100])
    np.testing.assert_allclose([p.knee_angle_deg for p in predictions], batch.predictions, atol=1e-3)
    assert all(p.latency_ms.total > 0 and p.stale_replaced == 0 for p in predictions)


def test_server_errors_raise_with_their_code_and_the_session_survives(server, frames):
    async def run():
        codes = []
        async with StreamClient(server.ws_url) as client:
            with pytest.raises(KneecastError) as unknown:
                await client.start(channels=["knee_sagittal", "not_a_sensor"])
            codes.append(unknown.value.code)
            with pytest.raises(KneecastError) as horizon:
                await client.start(horizons_ms=[17.5])
            codes.append(horizon.value.code)
            await client.start(encoding="binary")  # a failed start leaves the session open for a new one
            await lockstep(client, frames[:130])
            bad = frames[130:140].copy()
            bad[3, 17] = np.nan
            await client.send_frames(bad, seq=130)
            with pytest.raises(KneecastError) as nan:
                await client.recv(timeout=10)
            codes.append(nan.value.code)
            assert nan.value.seq == 130 and "frame 3" in nan.value.message
            await client.send_raw(b"\x00" * 5)
            with pytest.raises(KneecastError) as header:
                await client.recv(timeout=10)
            codes.append(header.value.code)
            await client.send_frames(frames[130:140], seq=130)  # the buffer kept its 130 frames
            after = await client.recv(timeout=10)
        return codes, after

    codes, after = asyncio.run(run())
    assert codes == ["unknown_channel", "unsupported_horizon", "non_finite", "bad_binary_header"]
    assert isinstance(after, Prediction) and after.seq == 137


def test_frames_before_start_and_a_dead_port(server, frames):
    async def run():
        async with StreamClient(server.ws_url) as client:
            await client.send_frames(frames[:10])
            with pytest.raises(KneecastError) as early:
                await client.recv(timeout=10)
        with pytest.raises(KneecastError) as dead:
            await StreamClient(f"ws://127.0.0.1:{free_port()}/v1/stream", open_timeout=2).connect()
        return early.value.code, dead.value.code

    assert asyncio.run(run()) == ("not_started", "connection_failed")


def test_a_peer_answering_before_the_handshake_is_a_connection_failure_on_uvloop():
    """A server or balancer that writes its refusal and EOF at accept (a 429, a 503), before the client
    has sent its handshake: websockets' client on uvloop then raises AssertionError in some of the
    tries, which would escape a reconnect loop that backs off on connection_failed."""
    uvloop = pytest.importorskip("uvloop")
    refusal = b"HTTP/1.1 429 Too Many Requests\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"

    class AnswersAtAccept(asyncio.Protocol):
        def connection_made(self, transport):
            transport.write(refusal)
            transport.write_eof()

        def eof_received(self):
            return False  # close

    async def codes() -> set[str]:
        peer = await asyncio.get_running_loop().create_server(AnswersAtAccept, "127.0.0.1", 0)
        url = f"ws://127.0.0.1:{peer.sockets[0].getsockname()[1]}/v1/stream"
        seen = set()
        for _ in range(200):
            try:
                await StreamClient(url, open_timeout=5).connect()
                seen.add("connected")
            except KneecastError as error:
                seen.add(error.code)
        peer.close()
        return seen

    assert uvloop.run(codes()) == {"connection_failed"}


def test_closing_errors_surface_their_code_with_a_token_server(server, frames):
    """A server with a bearer token: without it the WebSocket gets `unauthorized` then close 1008,
    /predict a 401; with it both work."""
    with ServerProcess(["--model-repository", str(MODELS), "--warmup-runs", "1", "--auth-token", "s3cret"]) as locked:
        async def run(token):
            async with StreamClient(locked.ws_url, token=token) as client:
                return await client.start()

        with pytest.raises(KneecastError) as refused:
            asyncio.run(run(None))
        assert refused.value.code == "unauthorized"
        assert asyncio.run(run("s3cret")).seq_len == 128
        with pytest.raises(KneecastError) as http_refused:
            predict(locked.http_url, frames[None, :128])
        assert (http_refused.value.code, http_refused.value.status) == ("unauthorized", 401)
        assert len(predict(locked.http_url, frames[None, :128], token="s3cret").predictions) == 1


def test_predict_errors_carry_status_and_validation_type(server, frames):
    with pytest.raises(KneecastError) as short:
        predict(server.http_url, frames[None, :127])
    assert short.value.status == 422 and short.value.code == "wrong_frame_count" and "window 0" in short.value.message
    with pytest.raises(KneecastError) as horizon:
        predict(server.http_url, frames[None, :128], horizons_ms=[3.5])
    assert horizon.value.status == 422 and horizon.value.code == "unsupported_horizon"


@pytest.fixture(scope="module")
def two_versions(tmp_path_factory) -> Path:
    """focalgatednet version 1 as it ships, and a version 2 of the same files served as int8 (its
    manifest's `serving` block), so that each (model, version) choice gives a different answer."""
    require_models()
    root = tmp_path_factory.mktemp("repository")
    for version in (1, 2):
        shutil.copytree(MODELS / "focalgatednet" / "1", root / "focalgatednet" / str(version))
    manifest_path = root / "focalgatednet" / "2" / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["version"], manifest["serving"] = 2, {"variant": "int8"}
    manifest_path.write_text(json.dumps(manifest))
    return root


def test_predict_pins_the_model_and_version(two_versions, frames):
    windows = np.stack([frames[:128], frames[100:228]])
    references = {(1, "fp32"): ModelRepository(two_versions).load("focalgatednet", 1, "fp32").run(windows),
                  (2, "int8"): ModelRepository(two_versions).load("focalgatednet", 2, "int8").run(windows)}  # fmt: skip
    args = ["--model-repository", str(two_versions), "--model", "focalgatednet:1", "--model", "focalgatednet:2",
            "--default-model", "focalgatednet:1", "--warmup-runs", "1"]
    with ServerProcess(args) as running:
        chosen = {
            "default": predict(running.http_url, windows, trajectory=True),
            "name only: highest served version": predict(running.http_url, windows, model="focalgatednet", trajectory=True),
            "name and version": predict(running.http_url, windows, model="focalgatednet", version=1, trajectory=True),
            "version of the default model": predict(running.http_url, windows, version=2, trajectory=True),
        }
        with pytest.raises(KneecastError) as unknown:
            predict(running.http_url, windows, model="focalgatednet", version=3)
        with pytest.raises(KneecastError) as other:
            predict(running.http_url, windows, model="nope")
    expected = {"default": (1, "fp32"), "name only: highest served version": (2, "int8"),
                "name and version": (1, "fp32"), "version of the default model": (2, "int8")}  # fmt: skip
    for case, result in chosen.items():
        assert (result.model, result.version, result.variant) == ("focalgatednet", *expected[case]), case
        np.testing.assert_allclose(result.trajectory, references[expected[case]], atol=1e-4, rtol=0, err_msg=case)
    assert not np.allclose(references[(1, "fp32")], references[(2, "int8")], atol=1e-4)  # the choice is visible
    assert unknown.value.status == 404 and unknown.value.code == "unknown_model" and "version 3" in unknown.value.message
    assert other.value.status == 404 and other.value.code == "unknown_model" and "'nope'" in other.value.message


def test_example_bodies_work_and_agree(server):
    """clients/examples/: the README's curl bodies, /predict and KServe v2, give the same forecasts."""
    body = json.loads((EXAMPLES / "windows.json").read_text())
    windows = np.asarray(body["windows"], dtype=np.float32)
    manifest = models(server.http_url)[0]["manifest"]
    assert windows.shape == (2, manifest["seq_len"], len(manifest["channels"]))
    result = predict(server.http_url, windows, horizons_ms=body["horizons_ms"])
    kserve = json.loads((EXAMPLES / "kserve_infer.json").read_text())
    assert kserve["inputs"][0]["name"] == manifest["io"]["input"]["name"]
    answer = httpx.post(f"{server.http_url}/v2/models/{manifest['name']}/infer", json=kserve, timeout=30)
    assert answer.status_code == 200, answer.text
    output = answer.json()["outputs"][0]
    trajectory = np.asarray(output["data"], dtype=np.float32).reshape(output["shape"])
    steps = [int(h) - 1 for h in body["horizons_ms"]]  # step k is (k+1) ms at 1 kHz
    np.testing.assert_allclose(trajectory[:, steps], result.predictions, atol=1e-3)


def test_readme_curl_lines_of_this_section_run_as_written(server):
    commands = readme_commands(("## Clients and replay",))
    assert len(commands) == 2
    for command in commands:
        command = command.replace("localhost:8000", server.http_url.removeprefix("http://"))
        run = subprocess.run(["bash", "-o", "pipefail", "-c", command], cwd=REPO, capture_output=True, text=True, timeout=30)
        assert run.returncode == 0, (command, run.stderr)
        body = json.loads(run.stdout)
        assert "predictions" in body or "outputs" in body, (command, body)


def read_forecasts(path: Path) -> tuple[list[str], list[dict]]:
    lines = path.read_text().splitlines()
    notes = [line for line in lines if line.startswith("#")]
    rows = list(csv.DictReader(line for line in lines if not line.startswith("#")))
    return notes, rows


def test_replay_of_the_real_uci_recording(server, tmp_path):
    if not UCI.exists():
        pytest.skip(f"real data not present: {UCI}")
    trial = load_recording(str(UCI))
    assert trial.schema.n_channels == 5
    with pytest.raises(ValueError, match="missing 35: gastrocmed"):
        replay(str(UCI), server.ws_url, tmp_path, realtime=False, quiet=True)
    summary = replay(str(UCI), server.ws_url, tmp_path, realtime=False, fill_missing="zero", quiet=True)
    notes, rows = read_forecasts(tmp_path / "forecasts.csv")
    n_sent = len(trial.data) // 10 * 10
    assert len(rows) == summary["forecasts"] == (n_sent - 128) // 10 + 1  # lock-step: every window forecast
    assert any("35 of 40 model channels missing" in note for note in notes)
    first = rows[0]
    assert first["seq"] == "127" and float(first["true_20ms_deg"]) == pytest.approx(trial.target[147], abs=1e-3)
    assert np.isfinite([float(r["forecast_100ms_deg"]) for r in rows]).all()
    assert (tmp_path / "forecasts.png").stat().st_size > 20_000


def test_replay_cli_on_a_synthetic_trial_in_real_time(server, tmp_path, capsys):
    assert kneecast(["replay", "synthetic", "--seconds", "2.5", "--url", server.ws_url, "--out", str(tmp_path),
                     "--horizons", "20,60,100", "--encoding", "json"]) == 0
    out = capsys.readouterr().out
    assert "frames sent" in out and "latency p50" in out and "MAE per horizon" in out and "90% interval, share of truths inside" in out
    notes, rows = read_forecasts(tmp_path / "forecasts.csv")
    assert len(rows) >= 0.9 * ((2500 - 128) // 10 + 1)  # real time: at most a few replaced as stale
    assert {"forecast_20ms_deg", "forecast_60ms_deg", "forecast_100ms_deg", "true_100ms_deg"} <= set(rows[0])
    # the band the plot draws: the model calibrated 90 %, so the session asked for it by default
    assert all(float(r["lower_0.9_100ms_deg"]) < float(r["forecast_100ms_deg"]) < float(r["upper_0.9_100ms_deg"]) for r in rows)
    assert (tmp_path / "forecasts.png").stat().st_size > 20_000


def test_replay_of_a_camargo_layout_trial(server, tmp_path):
    from kneecast.gait.synth import write_camargo_tree

    write_camargo_tree(tmp_path / "tree", subjects=1, minutes=0.05, seed=2)
    summary = replay(str(tmp_path / "tree"), server.ws_url, tmp_path / "out", realtime=False, trial="stair",
                     seconds=3, quiet=True)
    assert summary["trial"].startswith("stair") and summary["filled_channels"] == []
    assert summary["forecasts"] == (3000 - 128) // 10 + 1
    assert summary["interval"]["coverage"] == 0.9 and set(summary["interval"]["observed"]) == {"20", "60", "100"}
    assert (tmp_path / "out" / "forecasts.csv").exists() and (tmp_path / "out" / "forecasts.png").exists()
    with pytest.raises(ValueError, match="no trial matching 'swim'"):
        load_recording(str(tmp_path / "tree"), trial="swim")


def test_replay_refuses_what_it_cannot_read(tmp_path):
    odd = tmp_path / "odd.txt"
    odd.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(ValueError, match="--format"):
        load_recording(str(odd))
    with pytest.raises(FileNotFoundError):
        load_recording(str(tmp_path / "nothing-here"))
