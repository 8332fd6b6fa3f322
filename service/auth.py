"""Bearer-token check (every route but health, the WebSocket handshake included) and the HTTP request counter."""

from __future__ import annotations

import base64
import binascii
import secrets

from fastapi import Security
from fastapi.responses import JSONResponse
from fastapi.security import HTTPBearer
from starlette.datastructures import Headers
from starlette.routing import Match

from kneecast.protocol import DetailMessage

from .runtime import Runtime

HEALTH_PATHS = frozenset({"/v2/health/live", "/v2/health/ready"})
UNAUTHORIZED = "missing or wrong bearer token (Authorization: Bearer <token>, or the subprotocol kneecast.bearer.<base64url token>)"
SUBPROTOCOL = "kneecast.v1"  # what the server answers to a browser that offers subprotocols (never the token one)
TOKEN_SUBPROTOCOL = "kneecast.bearer."  # + base64url(token), unpadded: how a browser, which cannot set headers, sends it


def documented_guard(token: str | None) -> dict:
    """`include_router` arguments that put the token in the OpenAPI document (a security scheme and
    the 401) when one is set; HttpMiddleware does the checking, before any route runs."""
    if not token:
        return {}
    scheme = HTTPBearer(auto_error=False, description="the server's --auth-token")
    return {"dependencies": [Security(scheme)], "responses": {401: {"model": DetailMessage, "description": "missing or wrong bearer token"}}}


def is_public(path: str) -> bool:
    """Health, and the live page's static files (they hold no data: the page asks for the token itself)."""
    return path in HEALTH_PATHS or path == "/ui" or path.startswith("/ui/")


def bearer_ok(headers, token: str | None) -> bool:
    given = headers.get("authorization", "").encode("utf-8", "surrogateescape")  # bytes: any header compares safely
    return token is None or secrets.compare_digest(given, f"Bearer {token}".encode())


def subprotocol_token(subprotocols: list[str]) -> bytes | None:
    """The token a browser offered as the subprotocol `kneecast.bearer.<base64url>`, else None."""
    for offered in subprotocols:
        if offered.startswith(TOKEN_SUBPROTOCOL):
            encoded = offered[len(TOKEN_SUBPROTOCOL) :]
            try:
                return base64.urlsafe_b64decode(encoded + "=" * (-len(encoded) % 4))
            except (ValueError, binascii.Error):
                return b""
    return None


def websocket_token_ok(ws, token: str | None) -> bool:
    """The header (any client) or the token subprotocol (browsers): either one carrying the token passes."""
    if bearer_ok(ws.headers, token):
        return True
    offered = subprotocol_token(ws.scope.get("subprotocols", []))
    return offered is not None and secrets.compare_digest(offered, token.encode())


def websocket_subprotocol(ws) -> str | None:
    """The subprotocol to accept with: a browser fails a handshake that offered some and got none back."""
    return SUBPROTOCOL if SUBPROTOCOL in ws.scope.get("subprotocols", []) else None


class HttpMiddleware:
    """The token check and the request counter, in one pass over every HTTP request."""

    def __init__(self, app, runtime: Runtime, routes: list):
        self.app, self.runtime, self.routes = app, runtime, routes

    def route_of(self, scope) -> str:
        """The route template (bounded label values); denied requests never reach the router, so match here."""
        route = scope.get("route") or next((r for r in self.routes if r.matches(scope)[0] == Match.FULL), None)
        return getattr(route, "path", "unmatched")

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = 500

        async def send_status(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        token = self.runtime.settings.auth_token
        try:
            if token and not is_public(scope["path"]) and not bearer_ok(Headers(scope=scope), token):
                denied = JSONResponse({"detail": "missing or wrong bearer token"}, 401, headers={"WWW-Authenticate": "Bearer"})
                await denied(scope, receive, send_status)
            else:
                await self.app(scope, receive, send_status)
        finally:
            self.runtime.metrics.http.labels(self.route_of(scope), scope["method"], str(status)).inc()
