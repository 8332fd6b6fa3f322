"""HTTP request bodies read with a cap: a chunked body has no Content-Length to check up front, so
the cap is applied while it streams in, before it can fill the memory."""

from __future__ import annotations

from fastapi import Request

from kneecast.protocol import ProtocolError

from .runtime import ModelRuntime

OCTET = "application/octet-stream"


def body_limit(served: ModelRuntime, max_batch: int, content_type: str) -> int:
    """The largest body a batch of max_batch windows can need: 4 bytes a value binary, 16x that as JSON."""
    model = served.model
    return max_batch * model.seq_len * model.n_channels * 4 * (1 if content_type == OCTET else 16)


async def read_body(request: Request, limit: int) -> bytes:
    """The whole body, or batch_too_large (413) as soon as it is known to exceed `limit` bytes."""
    too_large = ProtocolError("batch_too_large", f"body over {limit} bytes (the batch limit)")
    if int(request.headers.get("content-length") or 0) > limit:
        raise too_large
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise too_large
        chunks.append(chunk)
    return b"".join(chunks)
