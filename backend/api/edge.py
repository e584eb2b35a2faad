"""The API's edge: Host and Origin allow-lists and the request-body cap, for every route and WebSocket."""

from __future__ import annotations

import json


def host_name(host_header: str) -> str:
    """The name part of a Host header: `[::1]:8000` -> `::1`, `Example.org:80` -> `example.org`."""
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:].partition("]")[0]
    return h.rpartition(":")[0] if h.count(":") == 1 else h


class EdgeGuard:
    """ASGI middleware in front of the whole app (REST, /api/stream, /console/ and the pages).

    - Host must name an allowed host: a DNS-rebinding page reaches a loopback port under its own
      name and is refused (400) before any route runs.
    - Origin, when a browser sends one, must be an allowed origin (a foreign page: 403; a
      WebSocket from it is closed before the handshake completes, which the browser sees as 403).
    - A body longer than `max_body_bytes` is refused with 413 before it is read: by its
      Content-Length, or, when chunked, as soon as the bytes received pass the cap.

    Every refusal is counted in `refused` (by reason); nothing is logged per request.
    """

    def __init__(self, app, *, hosts: frozenset[str], origins: frozenset[str], max_body_bytes: int) -> None:
        self.app = app
        self.hosts = hosts
        self.origins = origins
        self.max_body_bytes = max_body_bytes
        self.refused: dict[str, int] = {}

    async def __call__(self, scope, receive, send) -> None:
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        if host_name(headers.get("host", "")) not in self.hosts:
            await self._refuse(kind, send, 400, "host", "this server does not answer to that Host name")
            return
        origin = headers.get("origin")
        if origin is not None and origin.lower().rstrip("/") not in self.origins:
            await self._refuse(kind, send, 403, "origin", "requests from this page's origin are not allowed")
            return
        if kind == "websocket":
            await self.app(scope, receive, send)
            return
        length = headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                await self._refuse(kind, send, 400, "length", "invalid Content-Length")
                return
            if int(length) > self.max_body_bytes:
                await self._refuse(kind, send, 413, "body", f"request body over {self.max_body_bytes} bytes")
                return
            await self.app(scope, receive, send)  # the server delivers no more than Content-Length
            return
        if "chunked" not in headers.get("transfer-encoding", ""):
            await self.app(scope, receive, send)
            return
        # Chunked: take the body here, at most the cap (a few KB), and hand it on whole.
        body, more = b"", True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            body += message.get("body", b"")
            more = message.get("more_body", False)
            if len(body) > self.max_body_bytes:
                await self._refuse(kind, send, 413, "body", f"request body over {self.max_body_bytes} bytes")
                return
        delivered = False

        async def replay():
            nonlocal delivered
            if not delivered:
                delivered = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, kind: str, send, status: int, reason: str, detail: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1
        if kind == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": detail})
            return
        await send_json(send, status, {"detail": detail})


async def send_json(send, status: int, body: dict) -> None:
    payload = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(payload)).encode()),
                            (b"connection", b"close")]})
    await send({"type": "http.response.body", "body": payload})
