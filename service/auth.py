"""Bearer-token check (every route but health, the WebSocket handshake included) and the HTTP request counter."""

from __future__ import annotations

import secrets

from fastapi.responses import JSONResponse
from starlette.datastructures import Headers
from starlette.routing import Match

from .runtime import Runtime

HEALTH_PATHS = frozenset({"/v2/health/live", "/v2/health/ready"})


def bearer_ok(headers, token: str | None) -> bool:
    given = headers.get("authorization", "").encode("utf-8", "surrogateescape")  # bytes: any header compares safely
    return token is None or secrets.compare_digest(given, f"Bearer {token}".encode())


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
            if token and scope["path"] not in HEALTH_PATHS and not bearer_ok(Headers(scope=scope), token):
                denied = JSONResponse({"detail": "missing or wrong bearer token"}, 401, headers={"WWW-Authenticate": "Bearer"})
                await denied(scope, receive, send_status)
            else:
                await self.app(scope, receive, send_status)
        finally:
            self.runtime.metrics.http.labels(self.route_of(scope), scope["method"], str(status)).inc()
