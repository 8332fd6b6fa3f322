"""The one decoder and validator of sensor tensors: streamed frames [n, N] and request windows [B, seq_len, N].

JSON and binary, from every transport (WebSocket, /predict, KServe v2). Every refusal is a
`ProtocolError` with the protocol's code, naming the first bad value; each transport renders it from
the protocol's table. The fast path is one numpy conversion; the loops run only to name an error.
"""

from __future__ import annotations

import json
import math
from typing import Protocol

import numpy as np

from kneecast.protocol import ProtocolError, V2Tensor

AXES = ("window", "frame", "channel")


class TensorShape(Protocol):
    """What a model says about its input (service.repository.LoadedModel has it)."""

    input_name: str
    seq_len: int
    n_channels: int
    channel_names: list[str]


def check_finite(values: np.ndarray, channel_names: list[str], seq: int | None = None, loc: list | None = None) -> None:
    """Refuse NaN/Inf in frames [n, N] or windows [B, T, N], naming the first one by its axes."""
    if np.isfinite(values).all():
        return
    index = tuple(int(i) for i in np.argwhere(~np.isfinite(values))[0])
    value = float(values[index])
    kind = "NaN" if np.isnan(value) else ("+Inf" if value > 0 else "-Inf")
    where = ", ".join(f"{axis} {i}" for axis, i in zip(AXES[-len(index) :], index))
    message = f"{where} ({channel_names[index[-1]]}): value is {kind} (or overflows float32)"
    raise ProtocolError("non_finite", message, seq, None if loc is None else [*loc, *index])


FLOAT32_MAX = float(np.finfo(np.float32).max)


def as_float32(data: object) -> np.ndarray | None:
    """Nested lists -> float32 array, or None when numpy refuses them; overflow becomes Inf (refused as
    non_finite), but an integer too large for a float (JSON allows 400 digits) is refused here."""
    try:
        with np.errstate(over="ignore"):
            return np.asarray(data, dtype=np.float32)
    except (ValueError, TypeError, OverflowError):
        return None


# --- streamed frames ------------------------------------------------------------------------------


def decode_json_frames(data: object, seq: int, n_channels: int, max_frames: int) -> np.ndarray:
    """`frames.data` -> float32 [n, n_channels]; a ProtocolError names the first bad frame."""
    if not isinstance(data, list) or not data:
        raise ProtocolError("invalid_message", "data must be a non-empty list of frames", seq)
    if len(data) > max_frames:
        raise ProtocolError("too_many_frames", f"{len(data)} frames in one message, the limit is {max_frames}", seq)
    frames = as_float32(data)
    if frames is None or frames.ndim != 2 or frames.shape[1] != n_channels:
        raise diagnose_rows(data, seq, n_channels)
    return frames


def diagnose_rows(data: list, seq: int, n_channels: int) -> ProtocolError:
    """The specific error for frames numpy refused (only on the error path, so a loop is fine)."""
    for i, row in enumerate(data):
        if not isinstance(row, list):
            return ProtocolError("invalid_message", f"frame {i} is not a list of {n_channels} numbers", seq)
        if len(row) != n_channels:
            return ProtocolError("wrong_channel_count", f"frame {i}: expected {n_channels} channel values, got {len(row)}", seq)
        for j, value in enumerate(row):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                return ProtocolError("invalid_message", f"frame {i}, channel {j}: {json.dumps(value)[:40]} is not a number", seq)
            if isinstance(value, int) and abs(value) > FLOAT32_MAX:  # a float this large is already Inf
                return ProtocolError("non_finite", f"frame {i}, channel {j}: an integer of {value.bit_length()} bits overflows float32", seq)
    return ProtocolError("invalid_message", "data must be a list of frames, each a list of numbers", seq)


# --- request windows ------------------------------------------------------------------------------


def check_batch(size: int, limit: int) -> None:
    if size == 0:
        raise ProtocolError("wrong_window_count", "no windows", loc=["windows"])
    if size > limit:
        raise ProtocolError("batch_too_large", f"{size} windows in one request, the limit is {limit}", loc=["windows"])


def windows_from_json(windows: list, model: TensorShape, max_batch: int) -> np.ndarray:
    """Nested JSON windows (already typed by pydantic) -> finite float32 [B, seq_len, N]."""
    seq_len, n = model.seq_len, model.n_channels
    check_batch(len(windows), max_batch)
    array = as_float32(windows)
    if array is None or array.shape[1:] != (seq_len, n):
        for i, window in enumerate(windows):
            if len(window) != seq_len:
                raise ProtocolError("wrong_frame_count", f"window {i}: expected {seq_len} frames, got {len(window)}", loc=["windows", i])
            for j, frame in enumerate(window):
                if len(frame) != n:
                    message = f"window {i}, frame {j}: expected {n} channel values, got {len(frame)}"
                    raise ProtocolError("wrong_channel_count", message, loc=["windows", i, j])
    check_finite(array, model.channel_names, loc=["windows"])
    return array


def windows_from_bytes(body: bytes, shape_text: str | None, model: TensorShape, max_batch: int) -> np.ndarray:
    """A little-endian float32 body with its shape given as text "B,seq_len,N" -> finite [B, seq_len, N]."""
    seq_len, n = model.seq_len, model.n_channels
    want = f"B,{seq_len},{n}"
    if not shape_text:
        raise ProtocolError("bad_shape", f"binary body needs its shape as ?shape={want} or header X-Shape: {want}", loc=["shape"])
    try:
        shape = tuple(int(v) for v in shape_text.split(","))
    except ValueError:
        shape = ()
    if len(shape) != 3 or shape[1:] != (seq_len, n) or shape[0] < 0:
        raise ProtocolError("bad_shape", f"shape {shape_text!r} is not {want}", loc=["shape"])
    check_batch(shape[0], max_batch)
    expected = 4 * shape[0] * seq_len * n
    if len(body) != expected:
        raise ProtocolError("wrong_channel_count", f"body is {len(body)} bytes; float32 shape {shape_text} needs {expected}", loc=[])
    array = np.frombuffer(body, dtype="<f4").reshape(shape)
    check_finite(array, model.channel_names, loc=["windows"])
    return array


def windows_from_v2(tensor: V2Tensor, model: TensorShape, max_batch: int) -> np.ndarray:
    """A KServe v2 FP32 input tensor (data flat or nested, row-major) -> finite [B, seq_len, N]."""
    seq_len, n = model.seq_len, model.n_channels
    if tensor.name != model.input_name:
        raise ProtocolError("invalid_message", f"input {tensor.name!r}: this model's input is {model.input_name!r}")
    if len(tensor.shape) != 3 or tensor.shape[1:] != [seq_len, n] or tensor.shape[0] < 0:
        raise ProtocolError("bad_shape", f"input shape {tensor.shape} is not [B, {seq_len}, {n}]")
    check_batch(tensor.shape[0], max_batch)
    flat = as_float32(tensor.data)
    if flat is None:
        raise ProtocolError("invalid_message", "input data must be numbers, flat or nested row-major")
    flat = flat.reshape(-1)
    if flat.size != math.prod(tensor.shape):
        raise ProtocolError("bad_shape", f"input data has {flat.size} values, shape {tensor.shape} needs {math.prod(tensor.shape)}")
    array = flat.reshape(tensor.shape)
    check_finite(array, model.channel_names, loc=["windows"])
    return array
