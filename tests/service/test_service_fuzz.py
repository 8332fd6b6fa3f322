"""Fuzzing, on a real server: schemathesis against /openapi.json (every route, --checks all: no 5xx,
and the document tells the truth), and hypothesis against the WebSocket frame decoders."""

from __future__ import annotations

import json
import subprocess
import sys

import httpx
import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from prometheus_client.parser import text_string_to_metric_families
from pydantic import ValidationError
from websockets.sync.client import connect

from kneecast.protocol import BINARY_HEADER, ERROR_CODES, ClientMessage, ProtocolError, V2Tensor, decode_binary_frames, encode_binary_frames, encode_json_frames
from kneecast.service.background import BackgroundServer
from kneecast.service.repository import ModelRepository
from kneecast.service.settings import Settings
from kneecast.service.stream import client_message_error
from kneecast.service.tensors import check_finite, decode_json_frames, windows_from_bytes, windows_from_json, windows_from_v2
from tests.common import MODELS, REPO

TOKEN = "fuzz-token"


def refs(node):
    """Every `$ref` in a JSON document."""
    if isinstance(node, dict):
        if isinstance(node.get("$ref"), str):
            yield node["$ref"]
        for value in node.values():
            yield from refs(value)
    elif isinstance(node, list):
        for item in node:
            yield from refs(item)


def resolve(document: dict, ref: str):
    assert ref.startswith("#/"), ref
    node = document
    for part in ref[2:].split("/"):
        node = node[part]
    return node


@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "bearer"])
def test_openapi_document_resolves_and_declares_every_status(token):
    settings = Settings(model_repository=MODELS, warmup_runs=1, auth_token=token)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    with BackgroundServer(settings) as server:
        document = httpx.get(f"{server.url}/openapi.json", headers=headers, timeout=10).json()
    for ref in refs(document):
        resolve(document, ref)  # a KeyError names the dangling reference
    paths = document["paths"]
    predict = paths["/predict"]["post"]
    assert {"404", "413", "415", "422"} <= set(predict["responses"])
    assert predict["requestBody"]["content"]["application/json"]["schema"]["properties"]["windows"]["minItems"] == 1
    assert set(paths["/v1/stream"]["get"]["responses"]) == {"101", "426"} | ({"401"} if token else set())
    infer = paths["/v2/models/{name}/infer"]["post"]
    assert {"400", "404"} <= set(infer["responses"]) and not infer.get("parameters", [])[1:]  # `name` only
    assert "$defs" not in str(infer["requestBody"])  # inlined: a `#/$defs/` reference would dangle
    assert "503" in paths["/v2/health/ready"]["get"]["responses"]
    guarded = [op for path, item in paths.items() if not path.startswith("/v2/health") for op in item.values()]
    assert all(("401" in op["responses"]) == bool(token) for op in guarded)
    assert all("401" not in op["responses"] and "security" not in op for op in paths["/v2/health/ready"].values())


@pytest.mark.timeout(300)
@pytest.mark.parametrize("token", [None, TOKEN], ids=["open", "bearer"])
def test_schemathesis_every_route_all_checks(token, tmp_path):
    """No 5xx, no hang, no undocumented status or body, no schema-valid request refused (but where
    tests/service/schemathesis.toml says why), no unresolvable reference; bounded so it takes well under 2 min."""
    settings = Settings(model_repository=MODELS, warmup_runs=1, auth_token=token, predict_max_batch=4)
    with BackgroundServer(settings) as server:
        command = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(REPO / "tests" / "service" / "schemathesis.toml"), "--no-color",
                   "run", f"{server.url}/openapi.json", "--checks", "all", "--max-examples", "15", "--workers", "1",
                   "--request-timeout", "10", "--seed", "12"]  # fmt: skip
        if token:
            command += ["--header", f"Authorization: Bearer {token}"]
        run = subprocess.run(command, capture_output=True, text=True, timeout=240, cwd=tmp_path)  # its cache goes there
        log = run.stdout + run.stderr
        assert run.returncode == 0, log[-6000:]
        assert "Selected: 18/18" in log and "Tested: 18" in log, log[-3000:]


# --- the frame decoders: every input gives a value or the one ProtocolError -----------------------

JSON_SCALARS = st.none() | st.booleans() | st.integers() | st.integers(min_value=-(10**400), max_value=10**400) | st.floats() | st.text(max_size=8)
JSON_VALUES = st.recursive(JSON_SCALARS, lambda inner: st.lists(inner, max_size=6) | st.dictionaries(st.text(max_size=4), inner, max_size=3), max_leaves=40)
FUZZ = settings(max_examples=400, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])  # no .hypothesis/ left behind


@pytest.fixture(scope="module")
def model():
    """The real 5-channel model: small windows, so generated inputs reach the shape checks."""
    return ModelRepository(MODELS).load("focalgatednet-biomechzoo")


def value_or_protocol_error(decode, *args):
    """Run a decoder: a ProtocolError with a known code, or its value; any other exception fails the test."""
    try:
        return decode(*args)
    except ProtocolError as error:
        assert error.code in ERROR_CODES and error.message
        return None


def frames_like(n_channels: int):
    """Mostly well-formed frames [n, N] of floats, sometimes ragged or with odd values."""
    good_row = st.lists(st.floats(width=32) | st.integers(-(10**40), 10**40), min_size=n_channels, max_size=n_channels)
    row = good_row | st.lists(JSON_SCALARS, max_size=n_channels + 2) | JSON_VALUES
    return st.lists(row, max_size=12) | JSON_VALUES


@FUZZ
@given(payload=st.binary(max_size=200) | st.builds(lambda seq, n, tail: BINARY_HEADER.pack(seq, n) + tail,
       st.integers(0, 2**64 - 1), st.integers(0, 2**32 - 1) | st.integers(0, 12), st.binary(max_size=240)))  # fmt: skip
def test_binary_frame_decoder_never_raises_another_exception(payload):
    result = value_or_protocol_error(decode_binary_frames, payload, 5, 10)
    if result is not None:
        seq, frames = result
        assert frames.dtype == np.float32 and frames.shape[1] == 5 and 1 <= len(frames) <= 10
        assert len(payload) == BINARY_HEADER.size + frames.nbytes and encode_binary_frames(seq, frames) == payload


@FUZZ
@given(data=frames_like(5), seq=st.integers(0, 2**64 - 1))
def test_json_frame_decoder_never_raises_another_exception(data, seq):
    frames = value_or_protocol_error(decode_json_frames, data, seq, 5, 10)
    if frames is not None:
        assert frames.dtype == np.float32 and frames.shape == (len(data), 5)
        value_or_protocol_error(check_finite, frames, [f"c{i}" for i in range(5)], seq)


@FUZZ
@given(text=st.text(max_size=120) | JSON_VALUES.map(json.dumps) | st.fixed_dictionaries(
    {"type": st.sampled_from(["start", "frames", "other"])}, optional={"seq": JSON_VALUES, "data": frames_like(5), "stride": JSON_VALUES,
                                                                      "encoding": JSON_VALUES, "channels": JSON_VALUES}).map(json.dumps))  # fmt: skip
def test_text_messages_parse_or_get_a_protocol_code(text):
    """What Session.on_text does with a text message before the frames decoder: a message, or a code."""
    try:
        ClientMessage.validate_json(text)
    except ValidationError as error:
        assert client_message_error(error).code in ERROR_CODES


@FUZZ
@given(windows=st.lists(st.lists(st.lists(st.floats(width=32), max_size=6), max_size=130), max_size=3))
def test_request_windows_decoder_never_raises_another_exception(model, windows):
    array = value_or_protocol_error(windows_from_json, windows, model, 2)
    if array is not None:
        assert array.shape == (len(windows), model.seq_len, model.n_channels) and np.isfinite(array).all()


@FUZZ
@given(body=st.binary(max_size=64) | st.integers(0, 3).map(lambda b: np.ones(b * 128 * 5, "<f4").tobytes()),
       shape=st.none() | st.text(max_size=16) | st.sampled_from(["1,128,5", "0,128,5", "3,128,5", "-1,128,5", "1,128", "99999999999999999999,128,5"]))  # fmt: skip
def test_binary_request_decoder_never_raises_another_exception(model, body, shape):
    array = value_or_protocol_error(windows_from_bytes, body, shape, model, 2)
    if array is not None:
        assert array.shape[1:] == (model.seq_len, model.n_channels) and len(body) == array.nbytes


@FUZZ
@given(shape=st.lists(st.integers(-3, 10**12), max_size=4) | st.sampled_from([[1, 128, 5], [2, 128, 5]]),
       data=JSON_VALUES | st.integers(1, 2).map(lambda b: [0.5] * (b * 128 * 5)), name=st.sampled_from(["input", "x", ""]))  # fmt: skip
def test_kserve_tensor_decoder_never_raises_another_exception(model, shape, data, name):
    if not isinstance(data, list):
        data = [data]
    tensor = V2Tensor(name=model.input_name if name == "input" else name, shape=shape, datatype="FP32", data=data)
    array = value_or_protocol_error(windows_from_v2, tensor, model, 2)
    if array is not None:
        assert list(array.shape) == shape and np.isfinite(array).all()


# --- fuzzed messages against a real server: no session dies, nor the server ----------------------

WS_FUZZ = settings(max_examples=120, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
TEXT_MESSAGES = st.text(max_size=60) | JSON_VALUES.map(json.dumps) | st.fixed_dictionaries(
    {"type": st.sampled_from(["start", "frames", "other"])},
    optional={"seq": st.integers(0, 300) | JSON_VALUES, "data": frames_like(5), "stride": JSON_VALUES, "encoding": JSON_VALUES},
).map(json.dumps)  # fmt: skip
BINARY_MESSAGES = st.binary(max_size=64) | st.builds(
    lambda seq, frames: BINARY_HEADER.pack(seq, len(frames)) + np.asarray(frames, "<f4").tobytes(),
    st.integers(0, 2**64 - 1), st.lists(st.lists(st.floats(width=32), min_size=5, max_size=5), max_size=8),
)  # fmt: skip


class Probe:
    """One open session and a marker message whose answer is unique (an error carrying a seq no fuzzed
    message uses), so every answer to a fuzzed message is read before the next one is sent."""

    def __init__(self, ws, encoding: str):
        self.ws = ws
        self.ws.send(json.dumps({"type": "start", "encoding": encoding, "stride": 1}))
        assert json.loads(self.ws.recv(timeout=10))["type"] == "ready"
        self.encoding, self.marks = encoding, 0

    def answers(self, message: str | bytes) -> list[dict]:
        self.marks += 1
        mark = 2**63 + self.marks
        self.ws.send(message)
        if self.encoding == "json":
            self.ws.send(json.dumps({"type": "frames", "seq": mark, "data": []}))  # invalid_message, seq = mark
        else:
            self.ws.send(BINARY_HEADER.pack(mark, 0))  # bad_binary_header, seq = mark
        replies = []
        while (reply := json.loads(self.ws.recv(timeout=10))).get("seq") != mark or reply["type"] != "error":
            replies.append(reply)
        return replies


@pytest.fixture(scope="module")
def fuzz_server():
    settings = Settings(model_repository=MODELS, model=["focalgatednet-biomechzoo"], warmup_runs=1, max_message_bytes=1 << 16,
                        max_frames_per_message=50, idle_timeout_s=120)  # fmt: skip
    with BackgroundServer(settings) as server:
        yield server


@pytest.fixture(scope="module")
def probes(fuzz_server):
    with connect(fuzz_server.ws_url) as json_ws, connect(fuzz_server.ws_url) as binary_ws:
        yield {"json": Probe(json_ws, "json"), "binary": Probe(binary_ws, "binary")}


@WS_FUZZ
@given(message=TEXT_MESSAGES | BINARY_MESSAGES, encoding=st.sampled_from(["json", "binary"]))
def test_fuzzed_messages_never_end_a_session(probes, message, encoding):
    assume(len(message) <= 1 << 14)  # under max_message_bytes: message_too_large closes the session, by design (1009)
    for reply in probes[encoding].answers(message):
        assert reply["type"] in ("warming", "gap", "prediction", "error"), reply
        if reply["type"] == "error":
            assert ERROR_CODES[reply["code"]].close_code is None, reply  # refused, not closed


def test_server_healthy_after_fuzzing(fuzz_server, probes):
    frames = np.zeros((3, 5), np.float32)
    for probe, message in [(probes["json"], encode_json_frames(10**6, frames)), (probes["binary"], encode_binary_frames(10**6, frames))]:
        assert [reply["type"] for reply in probe.answers(message)][-1:] in (["warming"], ["prediction"])  # still streaming
    assert httpx.get(f"{fuzz_server.url}/v2/health/ready", timeout=10).status_code == 200
    metrics = text_string_to_metric_families(httpx.get(f"{fuzz_server.url}/metrics", timeout=10).text)
    errors = [s for family in metrics for s in family.samples if s.name == "kneecast_errors_total"]
    count = {code: sum(s.value for s in errors if s.labels["code"] == code) for code in ERROR_CODES}
    assert count["internal_error"] == count["inference_failed"] == 0 and count["invalid_message"] > 0
    assert len(fuzz_server.runtime.sessions) == 2
