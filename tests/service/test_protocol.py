"""Client and service share one protocol module (kneecast.protocol): same codec, same message models,
same error table, and docs/PROTOCOL.md states that table. A real server's messages round-trip through
the client's parser; a renamed or missing field is an error on the client, never a silent default."""

from __future__ import annotations

import asyncio
import json
import re

import httpx
import numpy as np
import pytest
import websockets

from kneecast import protocol
from kneecast.clients import KneecastError, Notice, Prediction, Ready
from kneecast.clients import http as client_http
from kneecast.clients import stream as client_stream
from kneecast.service import predict_api, stream as service_stream, tensors
from kneecast.service.background import BackgroundServer
from kneecast.service.settings import Settings
from tests.common import REPO, walking_frames



def test_client_and_service_use_the_same_definitions():
    assert client_stream.BINARY_HEADER is protocol.BINARY_HEADER
    assert client_stream.encode_binary is protocol.encode_binary_frames and client_stream.encode_json is protocol.encode_json_frames
    assert client_stream.ServerMessage is protocol.ServerMessage
    assert service_stream.decode_binary_frames is protocol.decode_binary_frames
    for name in ("Ready", "Prediction", "Warming", "Gap", "Error", "Start", "ProtocolError"):
        assert getattr(service_stream, name) is getattr(protocol, name), name
    assert client_http.PredictResponse is protocol.PredictResponse is predict_api.PredictResponse
    assert tensors.ProtocolError is protocol.ProtocolError


def test_binary_codec_round_trips():
    frames = np.arange(12, dtype=np.float32).reshape(3, 4) / 7
    seq, decoded = protocol.decode_binary_frames(protocol.encode_binary_frames(2**40, frames), 4, 10)
    assert seq == 2**40 and np.array_equal(decoded, frames)
    assert json.loads(protocol.encode_json_frames(5, frames)) == {"type": "frames", "seq": 5, "data": frames.tolist()}


def test_error_table_is_the_documented_one():
    """docs/PROTOCOL.md §1.7 gives each streaming code's effect; the table's close codes must say the same."""
    text = (REPO / "docs" / "PROTOCOL.md").read_text().split("### 1.7 Errors", 1)[1].split("## 2.", 1)[0]
    documented = {}
    for codes, effect in re.findall(r"^\| (`[^|]+`) \| [^|]+ \| ([^|]+) \|$", text, re.M):
        close = re.search(r"closes, (\d+)", effect)
        for code in re.findall(r"`(\w+)`", codes):
            documented[code] = int(close.group(1)) if close else None
    assert len(documented) >= 20
    assert documented == {code: entry.close_code for code, entry in protocol.ERROR_CODES.items() if code in documented}
    predict_doc = (REPO / "docs" / "PROTOCOL.md").read_text().split("## 2.", 1)[1].split("## 3.", 1)[0]
    for status, code in re.findall(r"^\| (\d{3}) \| `(\w+)` \|", predict_doc, re.M):
        assert protocol.ERROR_CODES[code].http_status == int(status), code
    with pytest.raises(ValueError, match="no_such_code"):
        protocol.ProtocolError("no_such_code", "")


@pytest.fixture(scope="module")
def server():
    with BackgroundServer(Settings(model_repository=REPO / "models", warmup_runs=1, max_gap_frames=5)) as running:
        yield running


def test_real_server_messages_round_trip_through_the_client_parser(server):
    data = walking_frames(2, 200)

    async def record() -> list[str]:
        async with websockets.connect(server.ws_url) as ws:
            await ws.send(json.dumps({"type": "start", "encoding": "binary", "trajectory": True}))
            sent = [await ws.recv()]
            await ws.send(protocol.encode_binary_frames(0, data[:130]))  # completes the first window, ending at seq 127
            sent.append(await ws.recv())
            await ws.send(protocol.encode_binary_frames(120, data[120:125]))  # late frames: gap, dropped
            sent.append(await ws.recv())
            await ws.send(protocol.encode_binary_frames(500, data[:10]))  # long gap: reset, then warming
            sent += [await ws.recv(), await ws.recv()]
            await ws.send(b"\x00")  # bad_binary_header
            sent.append(await ws.recv())
            return sent

    texts = asyncio.run(record())
    kinds = [json.loads(text)["type"] for text in texts]
    assert kinds == ["ready", "prediction", "gap", "gap", "warming", "error"]
    for text in texts:  # the service's messages are the protocol's, field for field
        message = protocol.ServerMessage.validate_json(text)
        assert json.loads(message.model_dump_json(exclude_none=True)) == {k: v for k, v in json.loads(text).items() if v is not None}
    parsed = [client_stream.parse_message(text, 1.0) for text in texts[:-1]]
    assert isinstance(parsed[0], Ready) and parsed[0].limits.max_gap_frames == 5
    assert isinstance(parsed[1], Prediction) and parsed[1].seq == 127 and len(parsed[1].trajectory) == parsed[0].pred_len
    assert [n.type for n in parsed[2:]] == ["gap", "gap", "warming"] and all(isinstance(n, Notice) for n in parsed[2:])
    with pytest.raises(KneecastError) as error:
        client_stream.parse_message(texts[-1], 1.0)
    assert error.value.code == "bad_binary_header"

    prediction = json.loads(texts[1])
    renamed = dict(prediction, knee_angles=prediction.pop("knee_angle_deg"))
    missing = {k: v for k, v in json.loads(texts[1]).items() if k != "batch_size"}
    for broken, field in [(renamed, "knee_angle_deg"), (missing, "batch_size"), ({"type": "ready"}, "session"),
                          ({"type": "hello"}, "hello")]:  # fmt: skip
        with pytest.raises(KneecastError) as error:
            client_stream.parse_message(json.dumps(broken), 1.0)
        assert error.value.code == "bad_server_message" and field in error.value.message, error.value


def test_http_client_refuses_an_answer_missing_a_field(server):
    window = np.zeros((1, 128, 40), np.float32)
    assert client_http.predict(server.url, window).model == "focalgatednet"
    body = httpx.post(f"{server.url}/predict", json={"windows": window.tolist()}, timeout=10).json()
    del body["horizons_ms"]
    answer = httpx.Response(200, json=body, request=httpx.Request("POST", f"{server.url}/predict"))
    with pytest.raises(KneecastError) as error:
        client_http.parse_body(protocol.PredictResponse, answer)
    assert error.value.code == "bad_server_message" and "horizons_ms" in error.value.message
