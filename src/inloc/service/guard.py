"""What keeps ``inloc serve`` answering under abuse (issue 26): Host checking, connection and header limits,
body size and time limits. All of it is the stack's own machinery, configured or subclassed:

* ``allowed_hosts``: the names Starlette's ``TrustedHostMiddleware`` accepts in the ``Host`` header (any other
  answers 400), against DNS rebinding: a web page on ``evil.example`` that re-resolves its name to 127.0.0.1
  still sends ``Host: evil.example``. Default: ``localhost``, ``127.0.0.1``, ``::1`` and the bind address (a
  wildcard bind also adds this machine's host names); ``serve.allowed_hosts`` replaces it, ``"*"`` allows any.
* ``guarded_protocol``: uvicorn's h11 protocol with
  - a header deadline: a connection must deliver complete request headers within ``serve.header_timeout_s``
    of opening (or of its previous answer), else it gets 408 and is closed; uvicorn itself has no header
    timeout, and a client sending a byte a second held a connection for ever;
  - its own connection cap ``serve.max_connections`` instead of uvicorn's ``limit_concurrency`` (which
    answered 503 to every request, ``/health`` included, while 70 slow clients stayed connected): a new
    connection over the cap closes the connection that has waited longest WITHOUT a request in progress
    (slow headers, idle keep-alive); only when every connection is busy with a request is the new one
    refused (503);
  - h11's limit on the request line + headers (``h11_max_incomplete_event_size``, 16 KiB: larger is 400).
* ``BodyLimit`` (ASGI): a body larger than ``serve.max_upload_mb`` (+ 64 KiB for the form fields) answers 413
  before it is read (by Content-Length; a chunked body while it streams in); a body that has not fully
  arrived ``serve.body_timeout_s`` after the headers answers 408; both close the connection.
* idle keep-alive connections are closed after ``serve.keep_alive_s`` (uvicorn's ``timeout_keep_alive``).
"""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Iterable
from typing import Any

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARDS = ("0.0.0.0", "::", "")


def allowed_hosts(configured: Iterable[str], bind_host: str | None) -> list[str]:
    """The Host names the service accepts: ``configured`` (``serve.allowed_hosts``) when not empty, else the
    loopback names and ``bind_host`` (for a wildcard bind, also this machine's names and addresses)."""
    hosts = [str(h).strip() for h in configured if str(h).strip()]
    if hosts:
        return _with_brackets(hosts)
    hosts = list(LOOPBACK_NAMES)
    bind = (bind_host or "").strip().strip("[]").lower()
    if bind in WILDCARDS:
        try:
            name = socket.gethostname()
            hosts += [name, socket.getfqdn(name)]
            hosts += socket.gethostbyname_ex(name)[2]
        except OSError:
            pass
    elif bind:
        hosts.append(bind)
    return _with_brackets(hosts)


def _with_brackets(hosts: list[str]) -> list[str]:
    out = []
    for h in hosts:  # an IPv6 address appears bracketed in a Host header: "[::1]:8000"
        out += [h.lower()] + ([f"[{h.lower()}]"] if ":" in h and not h.startswith("[") else [])
    return list(dict.fromkeys(h for h in out if h))


def _raw_response(status: int, reason: str, text: str) -> bytes:
    body = json.dumps({"detail": text}).encode()
    return (
        f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n"
        "connection: close\r\n\r\n"
    ).encode() + body


def guarded_protocol(header_timeout_s: float, max_connections: int) -> type:
    """uvicorn's ``H11Protocol`` with a request-header deadline and an evicting connection cap (see the module
    docstring); pass the class as ``uvicorn.Config(http=...)``."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        header_timeout = float(header_timeout_s)
        cap = int(max_connections)

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._gone = False
            self._timer = None
            self._seen = None
            self._wait_from()
            live = [c for c in self.connections if not getattr(c, "_gone", False)]
            over = len(live) - self.cap
            if over > 0:  # make room: the longest-waiting connections that have no request in progress
                idle = sorted(
                    (c for c in live if c is not self and getattr(c, "_idle_since", None) is not None),
                    key=lambda c: c._idle_since,
                )
                for c in idle[:over]:
                    c._drop(
                        503,
                        "Service Unavailable",
                        "connection closed to make room for others (the server's connection limit was reached)",
                    )
                if over > len(idle):
                    self._drop(503, "Service Unavailable", f"too many connections (limit {self.cap}); retry later")

        def _wait_from(self) -> None:
            """No request in progress from now on: the next one's headers are due within the deadline."""
            self._idle_since = time.monotonic()
            if self._timer is not None:
                self._timer.cancel()
            self._timer = self.loop.call_later(self.header_timeout, self._header_timeout)

        def _drop(self, status: int, reason: str, text: str) -> None:
            self._gone = True
            self._idle_since = None
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            if not self.transport.is_closing():
                self.transport.write(_raw_response(status, reason, text))
                self.transport.close()

        def _header_timeout(self) -> None:
            self._timer = None
            if self._idle_since is not None:
                self._drop(408, "Request Timeout", f"request headers not received within {self.header_timeout:g} s")

        def handle_events(self) -> None:
            super().handle_events()
            if self.cycle is not None and self.cycle is not self._seen:  # a request's headers are complete
                self._seen = self.cycle
                if not self.cycle.response_complete:
                    self._idle_since = None
                    if self._timer is not None:
                        self._timer.cancel()
                        self._timer = None

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing() and (self.cycle is None or self.cycle.response_complete):
                self._wait_from()

        def connection_lost(self, exc) -> None:
            self._gone = True
            self._idle_since = None
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None
            super().connection_lost(exc)

    return GuardedH11Protocol


class BodyTimeout(Exception):
    """The request body did not arrive in time."""


class BodyTooLarge(Exception):
    """A chunked request body grew over the limit while it was read."""


class BodyLimit:
    """ASGI middleware: answer 413 when a request body exceeds ``max_bytes``: by Content-Length before any of it
    is read, or for a chunked body (no length) as soon as what the app has read passes the limit (nothing is
    buffered here: the app reads the body only after admitting the request); answer 408 when the body has not
    fully arrived ``timeout_s`` after the request started. Both close the connection (``Connection: close``)."""

    def __init__(self, app, max_bytes: int, timeout_s: float = 60.0) -> None:
        self.app, self.max_bytes, self.timeout_s = app, int(max_bytes), float(timeout_s)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        cl = dict(scope.get("headers") or []).get(b"content-length")
        if cl is not None:
            try:
                n = int(cl)
            except ValueError:
                return await _plain(send, 400, "bad Content-Length")
            if n > self.max_bytes:
                return await _plain(send, 413, f"request body of {n} bytes exceeds the limit of {self.max_bytes}")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        done, started, seen = False, False, 0

        async def checked_receive():
            nonlocal done, seen
            if done:
                return await receive()  # after the body: the disconnect, whenever it comes
            left = deadline - loop.time()
            try:
                if left <= 0:
                    raise TimeoutError
                msg = await asyncio.wait_for(receive(), left)
            except TimeoutError:
                raise BodyTimeout() from None
            if msg["type"] != "http.request" or not msg.get("more_body"):
                done = True
            seen += len(msg.get("body", b""))
            if seen > self.max_bytes:
                raise BodyTooLarge()
            return msg

        async def tracked_send(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, checked_receive, tracked_send)
        except BodyTimeout:
            if not started:
                await _plain(send, 408, f"request body not received within {self.timeout_s:g} s")
        except BodyTooLarge:
            if not started:
                await _plain(send, 413, f"request body exceeds the limit of {self.max_bytes} bytes")


async def _plain(send, status: int, text: str, headers: list[tuple[bytes, bytes]] | None = None) -> None:
    """A JSON ``{"detail": text}`` answer that closes the connection (the rest of the body is not read)."""
    body = json.dumps({"detail": text}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


def uvicorn_config(app, scfg, **kw: Any):
    """``uvicorn.Config`` for ``app`` with the service's limits (``serve.*``; see the module docstring)."""
    import uvicorn

    return uvicorn.Config(
        app,
        http=guarded_protocol(scfg.header_timeout_s, scfg.max_connections),
        limit_concurrency=None,
        timeout_keep_alive=scfg.keep_alive_s,
        h11_max_incomplete_event_size=16 * 1024,
        log_level=kw.pop("log_level", "info"),
        timeout_graceful_shutdown=5,
        **kw,
    )
