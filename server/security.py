"""Token check and body-size limit as ASGI middleware, and names that can never leave a folder.

Both middlewares wrap the whole application, so they hold for every route, every WebSocket, the
OpenAPI document and unknown paths alike.
"""

from __future__ import annotations

import hmac
import json
import re
from collections.abc import Awaitable, Callable, MutableMapping
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

from starlette.exceptions import HTTPException

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

TOKEN_HEADER = "x-ropecpd-token"
NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,99}$"
_NAME = re.compile(NAME_PATTERN)


class NameError_(ValueError):
    """A client-supplied name that is not a plain file or task name."""


def check_name(name: str, what: str = "name") -> str:
    """``name`` if it is a plain name: letters, digits, ``.``, ``_``, ``-``, at most 100
    characters, starting with a letter or digit, never ``..``; otherwise ``NameError_``."""
    if not isinstance(name, str) or not _NAME.match(name) or ".." in name:
        raise NameError_(
            f"{what} {name!r} is not allowed: use 1-100 letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, without '..'"
        )
    return name


def resolve_inside(root: Path, relative: str, what: str = "name") -> Path:
    """``root / relative`` for a relative path of plain names (``a.mcap``, ``sessions/b.mcap``),
    refused unless the resolved path (symlinks followed) stays inside ``root``."""
    parts = relative.split("/")
    if len(parts) > 2:
        raise NameError_(f"{what} {relative!r} is nested too deep (at most one folder)")
    for part in parts:
        check_name(part, what)
    base = root.resolve()
    path = (base / relative).resolve()
    if not path.is_relative_to(base) or path == base:
        raise NameError_(f"{what} {relative!r} points outside the recordings folder")
    return path


def _token_from_scope(scope: Scope) -> str | None:
    for key, value in scope.get("headers", []):
        if key == b"authorization":
            text = value.decode("latin-1")
            if text[:7].lower() == "bearer ":
                return text[7:].strip()
        elif key == TOKEN_HEADER.encode():
            return value.decode("latin-1").strip()
    if scope["type"] == "websocket":
        # browsers cannot set headers on a WebSocket: accept ?token= there
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        if "token" in query:
            return query["token"][0]
    return None


async def _send_json(send: Send, status: int, detail: str, extra_headers: list | None = None) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": headers + (extra_headers or [])})
    await send({"type": "http.response.body", "body": body})


class TokenMiddleware:
    """Refuses every HTTP request (401) and WebSocket (closed with 1008 before accept) that does
    not carry the token, as ``Authorization: Bearer T``, ``X-RopeCPD-Token: T`` or, for
    WebSockets only, ``?token=T``. Compared in constant time."""

    def __init__(self, app: ASGIApp, token: str):
        self.app = app
        self.token = token.encode()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        given = _token_from_scope(scope)
        if given is not None and hmac.compare_digest(given.encode(), self.token):
            await self.app(scope, receive, send)
            return
        reason = "missing token" if given is None else "wrong token"
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": reason})
            return
        await _send_json(
            send,
            401,
            f"{reason}: send it as 'Authorization: Bearer <ROPECPD_TOKEN>' or '{TOKEN_HEADER}'",
            [(b"www-authenticate", b"Bearer")],
        )


class BodyTooLarge(HTTPException):
    """Raised from ``receive`` once the body grows past the limit; FastAPI answers it as a 413."""

    def __init__(self, limit: int):
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


class ImagesHereMiddleware:
    """Tells the browser that the pages at ``paths`` load images from this service only
    (``Content-Security-Policy: img-src 'self' data:``): ReDoc's footer would ask its maker's
    site for a logo, and a cell's network may have no way out (nor should it be asked)."""

    POLICY = (b"content-security-policy", b"img-src 'self' data:")

    def __init__(self, app: ASGIApp, paths: tuple[str, ...]):
        self.app = app
        self.paths = frozenset(paths)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope.get("path") not in self.paths:
            await self.app(scope, receive, send)
            return

        async def with_policy(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), self.POLICY]}
            await send(message)

        await self.app(scope, receive, with_policy)


class BodyLimitMiddleware:
    """Answers 413 when a request body exceeds ``limit`` bytes, whether announced by
    Content-Length or found while streaming; the body is never buffered here."""

    def __init__(self, app: ASGIApp, limit: int):
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for key, value in scope.get("headers", []):
            if key == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    await _send_json(send, 400, "Content-Length is not a number")
                    return
                if length > self.limit:
                    await _send_json(
                        send, 413, f"request body of {length} bytes exceeds the limit of {self.limit}"
                    )
                    return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise BodyTooLarge(self.limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLarge as exc:
            if not started:
                await _send_json(send, 413, exc.detail)
