"""`/v1/sessions` (the open streaming sessions) and `/v1/sessions/{id}/observe` (a read-only mirror of one).

An observer gets `observing` (the session's `ready` and its target channel), then every message the
session sends its client and every frames message it accepts, as a binary frames message (PROTOCOL
§1.3) in `ready.channels` order. Anything an observer sends is ignored. At most `max_observers` per
session; an observer cannot slow its session (service.observers).
"""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, Request, WebSocket

from kneecast.protocol import Error, Observing, ProtocolError, SessionList

from .auth import UNAUTHORIZED, websocket_subprotocol, websocket_token_ok
from .observers import Observer
from .runtime import Runtime

router = APIRouter()


@router.get("/v1/sessions", response_model=SessionList, tags=["streaming"])
async def list_sessions(request: Request):
    """The started streaming sessions: id, model, age, frame rate, observers."""
    runtime: Runtime = request.app.state.runtime
    return SessionList(sessions=[s.info() for s in runtime.sessions if s.ready is not None])


def find_session(ws: WebSocket, runtime: Runtime, session_id: str):
    """The session to observe; ProtocolError when the token, the id or the cap says no."""
    if not websocket_token_ok(ws, runtime.settings.auth_token):
        raise ProtocolError("unauthorized", UNAUTHORIZED)
    session = next((s for s in runtime.sessions if s.id == session_id and s.ready is not None), None)
    if session is None:
        raise ProtocolError("unknown_session", f"no started session {session_id!r}; GET /v1/sessions lists them")
    if len(session.observers) >= runtime.settings.max_observers:
        limit = runtime.settings.max_observers
        raise ProtocolError("too_many_observers", f"session {session_id} already has {limit} observers, the limit is {limit}")
    return session


async def ignore_incoming(ws: WebSocket) -> None:
    """Read-only: what an observer sends is discarded; returns when it disconnects."""
    while (await ws.receive())["type"] != "websocket.disconnect":
        pass


@router.websocket("/v1/sessions/{session_id}/observe")
async def observe(ws: WebSocket, session_id: str) -> None:
    runtime: Runtime = ws.app.state.runtime
    await ws.accept(subprotocol=websocket_subprotocol(ws))
    try:
        session = find_session(ws, runtime, session_id)
    except ProtocolError as error:
        runtime.metrics.error(error.code)
        await ws.send_text(Error(code=error.code, message=error.message).model_dump_json())
        await ws.close(error.close_code)
        return
    target = session.served.model.manifest.target.channel
    await ws.send_text(Observing(session=session.id, target=target, ready=session.ready).model_dump_json())
    observer = Observer(ws, session.served.metrics.observer_dropped)
    session.observers.add(observer)
    pump, incoming = asyncio.create_task(observer.pump()), asyncio.create_task(ignore_incoming(ws))
    try:
        done, _ = await asyncio.wait({pump, incoming}, return_when=asyncio.FIRST_COMPLETED)
        if pump in done and pump.exception() is None:  # the session ended: so does its mirror
            with contextlib.suppress(Exception):
                await ws.close(1000)
    finally:
        session.observers.discard(observer)
        for task in (pump, incoming):
            task.cancel()
