"""The cell service's HTTP transport: uvicorn in a thread of the service, safe against slow and oversized clients.

uvicorn (h11) parses the requests and runs the ASGI app (``cellbook.cellapi``), but on its own it waits
for ever on a request that never ends (a head a byte at a time, a body that never comes: measured, still
open after 8 s with ``timeout_keep_alive=2``), answers a bad Content-Length in plain text without saying
which header, and accepts chunked bodies. So its h11 protocol is subclassed here to frame each request
itself, from the bytes as they come, before h11 or the app see them:

- a request whose head and body have not all arrived within ``request_timeout_s`` of its first byte (of
  the connection, for the first request) is answered 408 and closed: a slowloris client holds a socket
  for a few seconds, never a thread; past ``max_pending`` such connections the oldest is dropped (503);
- a Content-Length that is not a whole number (400), a body over ``max_body_bytes`` (413), a chunked
  body (411) or a head over ``max_head_bytes`` (431) is refused at once, as JSON naming the header; the
  rest of a refused body is read away (a second, a MiB) before closing, since closing on unread data
  resets the connection and the client would never see why.

A body can then never exceed the limit (h11 holds the client to its Content-Length), so no body-size
middleware is needed behind it. Requests are answered on a pool of ``handlers`` threads (the app's
endpoints are synchronous); past ``max_queued`` waiting requests uvicorn answers 503.
"""

from __future__ import annotations

import asyncio
import json
import logging
import re
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

log = logging.getLogger(__name__)
_DIGITS = re.compile(rb"^[0-9]{1,12}$")
_DRAIN_S, _DRAIN_BYTES = 1.0, 1 << 20


@dataclass(frozen=True)
class HTTPLimits:
    """How long and how much a client may take; the defaults suit one robot cell's handful of users."""

    request_timeout_s: float = 5.0
    max_body_bytes: int = 65536
    max_head_bytes: int = 16384
    handlers: int = 8
    max_queued: int = 64
    max_pending: int = 256
    """Connections still sending their request; past it the oldest is dropped (it is the slowest)."""


def _refusal(head: bytes, limits: HTTPLimits) -> tuple[int, str, str, str] | int:
    """The body length a head declares, or (status, reason, message, header) refusing its framing."""
    length, chunked = None, False
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length" and length is None:
            length = value.strip()
        chunked = chunked or name == b"transfer-encoding"
    limit = limits.max_body_bytes
    if chunked:
        return (
            411,
            "length_required",
            "Transfer-Encoding is not accepted: send the body with a Content-Length",
            "Transfer-Encoding",
        )
    if length is None:
        return 0
    if not _DIGITS.match(length):
        shown = length[:40].decode("latin-1")
        return (
            400,
            "bad_request",
            f"Content-Length={shown!r}: must be a whole number of bytes from 0 to {limit}",
            "Content-Length",
        )
    if int(length) > limit:
        return (
            413,
            "too_large",
            f"Content-Length={int(length)}: the body may be at most {limit} bytes",
            "Content-Length",
        )
    return int(length)


def _answer(status: int, reason: str, message: str, field: str | None) -> bytes:
    body = json.dumps({"error": reason, "message": message, "field": field}).encode()
    return (
        f"HTTP/1.1 {status} {reason.replace('_', ' ')}\r\ncontent-type: application/json\r\n"
        f"content-length: {len(body)}\r\nconnection: close\r\n\r\n"
    ).encode() + body


class _GuardedH11(H11Protocol):
    """uvicorn's h11 protocol with a deadline per request and framing checked before h11 parses it.
    ``limits`` and ``pending`` are set on a subclass made per server (``_protocol_for``)."""

    limits: HTTPLimits
    pending: OrderedDict[_GuardedH11, None]

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._head = bytearray()
        self._body_left: int | None = None  # None: reading a head
        self._timer: asyncio.TimerHandle | None = None
        self._drained = -1  # >= 0: refused, reading away what the client still sends
        if len(self.pending) >= self.limits.max_pending:
            next(iter(self.pending))._refuse(503, "busy", "too many connections", None)
        self._arm()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _arm(self) -> None:
        self._timer = self.loop.call_later(self.limits.request_timeout_s, self._expire)
        self.pending[self] = None

    def _disarm(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.pending.pop(self, None)

    def _expire(self) -> None:
        self._timer = None
        self._refuse(
            408,
            "request_timeout",
            f"the request's head and body must arrive within {self.limits.request_timeout_s:g} s",
            None,
            drain=False,
        )

    def _refuse(self, status: int, reason: str, message: str, field: str | None, *, drain: bool = True) -> None:
        """Answer now and close; an answer already under way (a response to the previous request) is
        not interrupted by another: then the connection is only closed."""
        self._disarm()
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            if self.cycle.response_started:
                self.transport.close()
                return
            self.cycle.disconnected = True  # the app gives up on this request; its answer is this one
        self.transport.write(_answer(status, reason, message, field))
        if not drain:
            self.transport.close()
            return
        self._drained = 0
        self.transport.write_eof()
        self.loop.call_later(_DRAIN_S, self.transport.close)

    def data_received(self, data: bytes) -> None:
        if self._drained >= 0:
            self._drained += len(data)
            if self._drained > _DRAIN_BYTES:
                self.transport.close()
            return
        pos, limits = 0, self.limits
        while pos < len(data):
            if self._body_left is None:
                if self._timer is None:  # the first byte of the next request on this connection
                    self._arm()
                start = len(self._head)
                self._head += data[pos : pos + limits.max_head_bytes + 4]
                end = self._head.find(b"\r\n\r\n")
                if end < 0 or end > limits.max_head_bytes:
                    if end >= 0 or len(self._head) > limits.max_head_bytes:
                        self._refuse(
                            431,
                            "head_too_large",
                            f"the request's head may be at most {limits.max_head_bytes} bytes",
                            None,
                            drain=False,
                        )
                        return
                    break
                framing = _refusal(bytes(self._head[:end]), limits)
                if not isinstance(framing, int):
                    if pos or start:  # mid-connection (after a request h11 holds): close, no answer to splice
                        self.transport.close()
                    else:
                        self._refuse(*framing)
                    return
                pos += end + 4 - start
                self._head.clear()
                self._body_left = framing
            else:
                taken = min(self._body_left, len(data) - pos)
                self._body_left -= taken
                pos += taken
            if self._body_left == 0:  # this request has all arrived: it has no deadline now
                self._body_left = None
                self._disarm()
        super().data_received(data)

    def send_400_response(self, msg: str) -> None:
        # h11 refused the request line or head: JSON like every other answer, not uvicorn's plain text
        self.transport.write(_answer(400, "bad_request", f"not a valid HTTP/1.1 request ({msg})", None))
        self.transport.close()


def _protocol_for(limits: HTTPLimits) -> type[_GuardedH11]:
    return type("CellH11Protocol", (_GuardedH11,), {"limits": limits, "pending": OrderedDict()})


class CellServer:
    """uvicorn serving ``app`` on ``address`` from a thread: ``start()`` binds (errors raise here) and
    returns when it answers; ``stop()`` ends it."""

    def __init__(self, address: tuple[str, int], *, app: Any, limits: HTTPLimits) -> None:
        family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self._socket = socket.socket(family, socket.SOCK_STREAM)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._socket.bind(address)
        except OSError:
            self._socket.close()
            raise
        self.server_address: tuple[str, int] = self._socket.getsockname()[:2]
        config = uvicorn.Config(
            app,
            http=_protocol_for(limits),
            ws="none",
            lifespan="on",
            interface="asgi3",
            timeout_keep_alive=max(1, int(limits.request_timeout_s)),  # an idle kept-alive connection
            h11_max_incomplete_event_size=limits.max_head_bytes,
            limit_concurrency=limits.max_pending + limits.max_queued + limits.handlers,
            proxy_headers=False,
            server_header=False,
            access_log=False,
            log_level="warning",
            timeout_graceful_shutdown=5,
            backlog=128,
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._socket]}, name="cell-http", daemon=True
        )

    def start(self, *, timeout_s: float = 30.0) -> None:
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the cell service's HTTP server did not start (see the log above)")
            time.sleep(0.02)

    def stop(self, *, timeout_s: float = 10.0) -> None:
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)
        self._socket.close()
