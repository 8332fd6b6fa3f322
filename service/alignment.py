"""Protocol v1.1 sub-streams (docs/PROTOCOL.md §7): a session's streams at their own rates, aligned
onto the model's clock by the same aligner as the LSL bridge (kneecast.gait.alignment).

Sub-stream sample `seq` is at time seq / rate_hz on the session's clock, and aligned frame k at
k / sample_rate_hz, so the aligned frames enter the session's frame buffer (service.frames) with
seq k as v1 frames would. A sub-stream silent for up to max_gap_frames frames of the model's clock is
held, longer resets the aligner: the aligned seq then jumps and the buffer resets itself (§1.4).
"""

from __future__ import annotations

import numpy as np

from kneecast.gait.alignment import Aligned, AlignmentEvent, Aligner, StreamSpec
from kneecast.protocol import Frames, Gap, ProtocolError, Start, SubStream, decode_substream_frames

from .tensors import decode_json_frames


class SubStreams:
    """One v1.1 session's sub-streams: their frames decoded, pushed into one aligner, events as `gap` messages."""

    def __init__(self, streams: list[SubStream], model_rate_hz: float, max_gap_frames: int, max_wait_ms: float | None = None):
        self.streams = streams
        self.ids = {stream.name: i for i, stream in enumerate(streams)}
        self.channels = [name for stream in streams for name in stream.channels]  # the aligned frame's order
        self.widths = [len(stream.channels) for stream in streams]
        self.model_rate_hz = model_rate_hz
        specs = [StreamSpec(s.name, s.rate_hz, len(s.channels)) for s in streams]
        max_wait_s = None if max_wait_ms is None else max_wait_ms / 1000
        self.aligner = Aligner(specs, model_rate_hz, max_wait_s=max_wait_s, max_hold_s=max_gap_frames / model_rate_hz)

    @classmethod
    def open(cls, start: Start, model_rate_hz: float, max_gap_frames: int) -> "SubStreams | None":
        """The start's sub-streams, None for a v1 start; the channels themselves are checked by the caller."""
        if start.streams is None:
            if start.max_wait_ms is not None:
                raise ProtocolError("invalid_message", "start.max_wait_ms: the aligner's lookahead needs `streams`")
            return None
        if start.channels is not None:
            raise ProtocolError("invalid_message", "start: give either `channels` or `streams` (each stream lists its channels), not both")
        names = [stream.name for stream in start.streams]
        twice = sorted({name for name in names if names.count(name) > 1})
        if twice:
            raise ProtocolError("invalid_message", f"start.streams: stream names must be unique; {twice} appear more than once")
        return cls(start.streams, model_rate_hz, max_gap_frames, start.max_wait_ms)

    def decode_binary(self, payload: bytes, max_frames: int) -> tuple[int, int, np.ndarray]:
        return decode_substream_frames(payload, self.widths, max_frames)

    def decode_json(self, message: Frames, max_frames: int) -> tuple[int, int, np.ndarray]:
        index = 0 if message.stream is None else self.ids.get(message.stream)
        if index is None:
            raise ProtocolError("unknown_stream", f"frames.stream {message.stream!r} was not declared; the start's streams "
                                                  f"are {list(self.ids)}", message.seq)  # fmt: skip
        return index, message.seq, decode_json_frames(message.data, message.seq, self.widths[index], max_frames)

    def push(self, index: int, seq: int, frames: np.ndarray) -> tuple[Aligned, list[Gap]]:
        """One message's frames into the aligner; the aligned frames it released and the events as gaps."""
        times = (seq + np.arange(len(frames))) / self.streams[index].rate_hz
        events = self.aligner.push(index, times, frames)
        aligned = self.aligner.advance()
        gaps = [self.gap(event, seq, index) for event in [*events, *aligned.events]]
        return aligned, gaps

    def gap(self, event: AlignmentEvent, seq: int, index: int) -> Gap:
        """An aligner event as a `gap` message, on the model's clock (PROTOCOL §7)."""
        if event.action == "dropped":  # seq: the late message's first sample; expected: the first open frame
            late = int(seq * self.model_rate_hz // self.streams[index].rate_hz)
            return Gap(seq=late, expected_seq=event.seq + 1, frames=event.frames, action="dropped", stream=event.stream)
        return Gap(seq=event.seq + event.frames, expected_seq=event.seq, frames=event.frames, action=event.action,
                   stream=event.stream)  # fmt: skip


def require_v1(message: Frames) -> None:
    """Frames naming a sub-stream in a session started without any."""
    if message.stream is not None:
        raise ProtocolError("unknown_stream", f"frames.stream {message.stream!r}: this session's start declared no streams",
                            message.seq)  # fmt: skip
