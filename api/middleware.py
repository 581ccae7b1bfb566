"""Pure-ASGI middleware: authentication, the request-size limit, the access log and request metrics.

Order, outermost first: access log/metrics, authentication, body limit, the app. Authentication comes
before anything reads the body, so a request without a valid token gets 401 whatever it carries (and
costs the service nothing more).

The access log is ours (logger ``api.access``); run uvicorn with ``access_log=False``. It records only
requests that were authorised (any request when no tokens are configured): a request rejected for its
token leaves no line in any log.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from api.config import TokenTable
from api.errors import error_body

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

access_log = logging.getLogger("api.access")

#: Paths that answer without a token: liveness and the API documentation.
PUBLIC_PATHS = frozenset({"/healthz", "/docs", "/docs/oauth2-redirect", "/redoc", "/openapi.json"})
_SESSIONS_PREFIX = "/v1/sessions/"


def session_of(path: str) -> str | None:
    """The ``{session}`` of a ``/v1/sessions/{session}/...`` path, else None."""
    if not path.startswith(_SESSIONS_PREFIX):
        return None
    return path[len(_SESSIONS_PREFIX):].split("/", 1)[0] or None


def bearer_token(scope: Scope) -> str | None:
    for name, value in scope.get("headers", ()):
        if name == b"authorization":
            scheme, _, token = value.decode("latin-1").partition(" ")
            token = token.strip()
            return token if scheme.lower() == "bearer" and token else None
    return None


class AuthMiddleware:
    """When tokens are configured: 401 without a valid bearer token, 403 for a token scoped to other
    sessions than the path's; the principal goes into the scope's state for the routes and the access log.
    Every configured token is compared (constant time), see :meth:`api.config.TokenTable.check`."""

    def __init__(self, app: ASGIApp, tokens: TokenTable, principal_key: str) -> None:
        self.app = app
        self.tokens = tokens
        self.principal_key = principal_key

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not self.tokens or scope.get("path") in PUBLIC_PATHS:
            await self.app(scope, receive, send)
            return
        session = session_of(scope.get("path", ""))
        outcome, principal = self.tokens.check(bearer_token(scope), session)
        if outcome == "unauthenticated":
            await _send_error(send, 401, "unauthorized",
                              "a valid bearer token is required (Authorization: Bearer <token>)", None,
                              [(b"www-authenticate", b"Bearer")])
            return
        if outcome == "forbidden":
            await _send_error(send, 403, "forbidden", f"this token is not valid for session {session!r}",
                              "session")
            return
        scope.setdefault("state", {})[self.principal_key] = principal
        await self.app(scope, receive, send)


async def _send_error(send: Send, status: int, code: str, message: str, field: str | None,
                      headers: list[tuple[bytes, bytes]] | None = None) -> None:
    body = error_body(code, message, field)
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()), *(headers or [])]})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    """Reject request bodies over ``max_bytes`` with 413: by Content-Length up front, else while reading.

    The body is read here in full (it is bounded) and handed on in one message, so the app never sees a
    partial body and the limit cannot be sneaked past with chunked transfer encoding.
    """

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        length = _content_length(scope)
        if length is not None and length > self.max_bytes:
            await self._reject(send, f"the request body has {length} bytes; the limit is {self.max_bytes}")
            return
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            body = message.get("body", b"")
            size += len(body)
            if size > self.max_bytes:
                await self._reject(send, f"the request body exceeds the limit of {self.max_bytes} bytes")
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send: Send, message: str) -> None:
        await _send_error(send, 413, "request_too_large", message, None, [(b"connection", b"close")])


def _content_length(scope: Scope) -> int | None:
    for name, value in scope.get("headers", ()):
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


class AccessMiddleware:
    """Counts every request (route template, method, status) and logs the authorised ones."""

    def __init__(self, app: ASGIApp, metrics, principal_key: str, auth_enabled: bool) -> None:
        self.app = app
        self.metrics = metrics
        self.principal_key = principal_key
        self.auth_enabled = auth_enabled

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500
        state = scope.setdefault("state", {})

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            seconds = time.perf_counter() - start
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            self.metrics.requests.labels(template, scope.get("method", ""), str(status)).inc()
            self.metrics.request_seconds.labels(template).observe(seconds)
            principal = state.get(self.principal_key)
            if principal is not None or not self.auth_enabled:
                access_log.info("%s %s %d %.1fms %s", scope.get("method"), scope.get("path"), status,
                                seconds * 1e3, principal.label if principal is not None else "-")
