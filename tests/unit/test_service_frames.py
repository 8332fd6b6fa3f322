"""Service units without a server: FrameBuffer windows, stride, compaction, mapping, decoders; settings."""

from __future__ import annotations

import numpy as np
import pytest

from kneecast.protocol import BINARY_HEADER, ProtocolError, decode_binary_frames
from kneecast.service.frames import FrameBuffer
from kneecast.service.tensors import decode_json_frames


def test_windows_match_slices_across_many_compactions():
    rng = np.random.default_rng(0)
    data = rng.standard_normal((20_000, 6)).astype(np.float32)
    order = np.array([5, 0, 1, 2, 3, 4])  # model column j <- client column order[j]
    client = np.empty_like(data)
    client[:, order] = data
    buffer = FrameBuffer(seq_len=32, n_channels=6, stride=7, max_frames=50, max_gap=0, order=order)
    seq, got, windows = 0, {}, 0
    while seq < len(data):
        n = int(rng.integers(1, 51))
        result = buffer.append(seq, client[seq : seq + n])
        windows += result.windows
        if result.window is not None:
            got[result.window_seq] = result.window
        seq += n
    ends = sorted(got)
    assert windows == (len(data) - 32) // 7 + 1  # every boundary counted, replaced or not
    assert all((e - 31) % 7 == 0 for e in ends)  # boundaries at 32 + 7j frames
    for end in ends:
        np.testing.assert_array_equal(got[end], data[end - 31 : end + 1])
    assert buffer.data.shape[0] == 2 * (32 + 50)  # preallocated once, never grown


def test_decoders_refuse_with_codes():
    assert decode_json_frames([[1, 2], [3, 4]], 0, 2, 10).dtype == np.float32
    payload = BINARY_HEADER.pack(7, 2) + np.arange(4, dtype="<f4").tobytes()
    seq, frames = decode_binary_frames(payload, 2, 10)
    assert seq == 7 and frames.tolist() == [[0, 1], [2, 3]]
    for call, code in [(lambda: decode_json_frames([[1, 2], [3]], 0, 2, 10), "wrong_channel_count"),
                       (lambda: decode_json_frames([[1, "x"]], 0, 2, 10), "invalid_message"),
                       (lambda: decode_json_frames([[1, 2]] * 11, 0, 2, 10), "too_many_frames"),
                       (lambda: decode_binary_frames(payload[:11], 2, 10), "bad_binary_header"),
                       (lambda: decode_binary_frames(payload[:-1], 2, 10), "wrong_channel_count")]:  # fmt: skip
        with pytest.raises(ProtocolError) as error:
            call()
        assert error.value.code == code


def test_settings_from_environment_and_flags(monkeypatch):
    from kneecast.cli import build_parser
    from kneecast.service.cli import settings_from_args

    monkeypatch.setenv("KNEECAST_MAX_BATCH", "3")
    monkeypatch.setenv("KNEECAST_VARIANT", "int8")
    monkeypatch.setenv("KNEECAST_SPINNING", "true")
    settings = settings_from_args(build_parser().parse_args(["serve", "--max-batch", "7", "--no-spinning", "--auth-token", "t"]))
    assert (settings.max_batch, settings.variant, settings.spinning, settings.auth_token) == (7, "int8", False, "t")
    assert settings_from_args(build_parser().parse_args(["serve"])).max_batch == 3
    monkeypatch.setenv("KNEECAST_VARIANT", "fp16")
    with pytest.raises(ValueError, match="variant"):
        settings_from_args(build_parser().parse_args(["serve"]))
