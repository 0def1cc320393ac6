"""The cell service's HTTP transport on the standard library, safe against slow and oversized clients.

One I/O thread accepts connections and reads each request, head and body, without blocking. A request
whose head and body have not all arrived within ``request_timeout_s`` of its connection is answered 408
and closed, however slowly it keeps sending: a slowloris client (headers a byte at a time, or a body that
never comes) holds a socket for a few seconds, never a thread. A complete request goes to a fixed pool of
``handlers`` threads, which parse it with ``http.server.BaseHTTPRequestHandler`` from the bytes already
read, so a handler never waits on a client; when all are busy and ``max_queued`` wait, a new request is
answered 503 at once. One request per connection (``Connection: close``).

Framing is refused here, before the application sees a request: a Content-Length that is not a whole
number (400), a body over ``max_body_bytes`` (413), a chunked body (411), a head over ``max_head_bytes``
(431). Everything else is the application's: ``app(method=, target=, headers=, body=) -> (status, payload)``
(``ablations.cellservice``), with its checks in ``ablations.cellrequests``. A payload is sent as JSON,
unless it is a ``Raw`` (the calendar page, its script, an iCalendar feed): its bytes, type and headers.
"""

from __future__ import annotations

import io
import json
import logging
import queue
import re
import selectors
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from email.message import Message
from http.server import BaseHTTPRequestHandler
from typing import Any

from ablations.cellclient import CellServiceError

log = logging.getLogger(__name__)
App = Callable[..., tuple[int, Any]]
_DIGITS = re.compile(rb"^[0-9]{1,12}$")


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
    write_timeout_s: float = 5.0


@dataclass(frozen=True)
class Raw:
    """An answer that is not JSON: ``data`` sent as is with ``content_type`` and any extra ``headers``."""

    data: bytes
    content_type: str
    headers: tuple[tuple[str, str], ...] = ()


@dataclass
class _Pending:
    sock: socket.socket
    addr: Any
    deadline: float
    buf: bytearray = field(default_factory=bytearray)
    need: int | None = None
    """Bytes of head and body to wait for, once the head has come."""


@dataclass(frozen=True)
class _Received:
    sock: socket.socket
    data: bytes


def _declared_length(head: bytes, *, limit: int) -> int:
    """Body bytes to wait for: a valid Content-Length within ``limit``, else 0 (the handler refuses it)."""
    length, chunked = b"0", False
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length" and length == b"0":
            length = value.strip()
        chunked = chunked or name == b"transfer-encoding"
    if chunked or not _DIGITS.match(length) or int(length) > limit:
        return 0
    return int(length)


def _short_answer(status: int, reason: str, message: str) -> bytes:
    body = json.dumps({"error": reason, "message": message}).encode()
    return (f"HTTP/1.0 {status} {reason.replace('_', ' ')}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n").encode() + body


class CellHTTPServer(socketserver.TCPServer):
    """``serve_forever()`` in one thread, ``shutdown()`` from another, ``server_close()`` at the end."""

    allow_reuse_address = True
    request_queue_size = 128

    def __init__(self, address: tuple[str, int], *, app: App, limits: HTTPLimits) -> None:
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        self.app, self.limits = app, limits
        super().__init__(address, _Handler)
        self.socket.setblocking(False)
        self._stop, self._closed, self._done = threading.Event(), threading.Event(), threading.Event()
        self._done.set()  # shutdown() before serve_forever() returns at once
        self._queue: queue.Queue[tuple[socket.socket, Any, bytes]] = queue.Queue(maxsize=limits.max_queued)
        self._workers = [threading.Thread(target=self._work, name=f"cell-http-{i}", daemon=True)
                         for i in range(limits.handlers)]
        for t in self._workers:
            t.start()

    # ------------------------------------------------------------------ the I/O thread

    def serve_forever(self, poll_interval: float = 0.2) -> None:
        self._done.clear()
        sel = selectors.DefaultSelector()
        sel.register(self.socket, selectors.EVENT_READ, None)
        pending: dict[socket.socket, _Pending] = {}  # in order of arrival: the oldest expires first
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(timeout=poll_interval):
                    try:
                        if key.data is None:
                            self._accept(sel, pending)
                        else:
                            self._receive(sel, pending, key.data)
                    except Exception:  # noqa: BLE001 - one connection's surprise must not stop the service
                        log.exception("cell service: connection from %s failed", getattr(key.data, "addr", "?"))
                        if key.data is not None and key.data.sock in pending:
                            self._drop(sel, pending, key.data, 500, "internal", "the service failed to read the request")
                now = time.monotonic()
                while pending and (oldest := next(iter(pending.values()))).deadline <= now:
                    self._drop(sel, pending, oldest, 408, "request_timeout", "the request's head and body must "
                               f"arrive within {self.limits.request_timeout_s:g} s of connecting")
        finally:
            for p in list(pending.values()):
                self._drop(sel, pending, p, 503, "shutting_down", "the cell service is stopping")
            sel.close()
            self._done.set()

    def shutdown(self) -> None:
        self._stop.set()
        self._done.wait()

    def server_close(self) -> None:
        self._closed.set()
        super().server_close()
        for t in self._workers:
            t.join(timeout=self.limits.write_timeout_s + 1)
        while True:  # requests that came in as the service stopped: closed, not left to the collector
            try:
                sock, _, _ = self._queue.get_nowait()
            except queue.Empty:
                break
            self._answer_now(sock, 503, "shutting_down", "the cell service is stopping")

    def _accept(self, sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending]) -> None:
        try:
            sock, addr = self.socket.accept()
        except BlockingIOError:
            return
        except OSError:  # out of file descriptors, most likely: make room from the slowest client
            if pending:
                self._drop(sel, pending, next(iter(pending.values())), 503, "busy", "too many connections")
            return
        sock.setblocking(False)
        if len(pending) >= self.limits.max_pending:
            self._drop(sel, pending, next(iter(pending.values())), 503, "busy", "too many connections")
        p = _Pending(sock=sock, addr=addr, deadline=time.monotonic() + self.limits.request_timeout_s)
        pending[sock] = p
        sel.register(sock, selectors.EVENT_READ, p)

    def _receive(self, sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending], p: _Pending) -> None:
        try:
            chunk = p.sock.recv(65536)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        if not chunk:  # the client gave up
            self._forget(sel, pending, p)
            p.sock.close()
            return
        p.buf += chunk
        limits = self.limits
        if p.need is None:
            end = p.buf.find(b"\r\n\r\n")
            if end < 0 and len(p.buf) <= limits.max_head_bytes:
                return
            if end < 0 or end > limits.max_head_bytes:
                self._drop(sel, pending, p, 431, "head_too_large",
                           f"the request's head may be at most {limits.max_head_bytes} bytes")
                return
            p.need = end + 4 + _declared_length(bytes(p.buf[:end]), limit=limits.max_body_bytes)
        if len(p.buf) >= p.need:
            self._forget(sel, pending, p)
            try:
                self._queue.put_nowait((p.sock, p.addr, bytes(p.buf)))
            except queue.Full:
                self._answer_now(p.sock, 503, "busy", "every handler is busy; try again in a moment")

    @staticmethod
    def _forget(sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending], p: _Pending) -> None:
        pending.pop(p.sock, None)
        sel.unregister(p.sock)

    def _drop(self, sel: selectors.BaseSelector, pending: dict[socket.socket, _Pending], p: _Pending, status: int,
              reason: str, message: str) -> None:
        self._forget(sel, pending, p)
        self._answer_now(p.sock, status, reason, message)

    @staticmethod
    def _answer_now(sock: socket.socket, status: int, reason: str, message: str) -> None:
        """Best effort, never blocking the I/O thread: what the socket's buffer takes, then close."""
        try:
            sock.send(_short_answer(status, reason, message))
            sock.shutdown(socket.SHUT_WR)
        except OSError:
            pass
        sock.close()

    # ------------------------------------------------------------------ the handler threads

    def _work(self) -> None:
        while not self._closed.is_set():
            try:
                sock, addr, data = self._queue.get(timeout=0.25)
            except queue.Empty:
                continue
            drain = False
            try:
                sock.setblocking(True)
                sock.settimeout(self.limits.write_timeout_s)  # a client that never reads its answer
                drain = _Handler(_Received(sock=sock, data=data), addr, self).refused_body
            except OSError:
                pass  # the client went away mid-answer
            except Exception:  # noqa: BLE001 - one request's bug must not end a handler thread
                log.exception("cell service: request from %s failed", addr)
            finally:
                self._close(sock, drain=drain)

    def _close(self, sock: socket.socket, *, drain: bool) -> None:
        """Close after the answer; where a refused body is still arriving, read it away first (up to a
        second), since closing on unread data resets the connection and the client never sees why."""
        try:
            sock.shutdown(socket.SHUT_WR)
            if drain:
                sock.settimeout(0.2)
                end, left = time.monotonic() + 1.0, 1 << 20
                while left > 0 and time.monotonic() < end and (chunk := sock.recv(65536)):
                    left -= len(chunk)
        except OSError:
            pass
        sock.close()


class _Handler(BaseHTTPRequestHandler):
    """One request, parsed by the standard library from bytes already read; answers JSON."""

    server: CellHTTPServer
    server_version = "ablations-cell/1"
    refused_body = False

    def setup(self) -> None:
        received: _Received = self.request
        self.connection = received.sock
        self.rfile = io.BytesIO(received.data)
        self.wfile = self.connection.makefile("wb")

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
        return None  # requests are not logged to stderr; the slot book keeps the audit trail

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        # the standard library's answer to a malformed request line or head, as JSON like every other
        self.close_connection = True
        self._send(code, {"error": "bad_request" if code == 400 else "http", "message": message or explain or ""})

    def _send(self, status: int, payload: Any) -> None:
        raw = payload if isinstance(payload, Raw) else Raw(data=json.dumps(payload).encode(),
                                                           content_type="application/json")
        data = raw.data
        self.send_response(status)
        self.send_header("Content-Type", raw.content_type)
        for name, value in raw.headers:
            self.send_header(name, value)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(data)

    def _body(self, headers: Message) -> bytes:
        limit = self.server.limits.max_body_bytes
        if headers.get("Transfer-Encoding") is not None:
            raise CellServiceError(411, "length_required", "Transfer-Encoding is not accepted: send the body with "
                                   "a Content-Length", field="Transfer-Encoding")
        text = headers.get("Content-Length")
        if text is None:
            return b""
        if not _DIGITS.match(text.strip().encode()):
            raise CellServiceError(400, "bad_request", f"Content-Length={text!r}: must be a whole number of bytes "
                                   f"from 0 to {limit}", field="Content-Length")
        if int(text) > limit:
            raise CellServiceError(413, "too_large", f"Content-Length={int(text)}: the body may be at most {limit} "
                                   "bytes", field="Content-Length")
        return self.rfile.read(int(text))

    def _serve(self, method: str) -> None:
        try:
            body = self._body(self.headers)
        except CellServiceError as e:
            self.refused_body = True
            self._send(e.status, {"error": e.reason, "message": e.message, "field": e.field})
            return
        status, payload = self.server.app(method=method, target=self.path, headers=self.headers, body=body)
        self._send(status, payload)

    def do_GET(self) -> None:  # noqa: N802 - http.server's naming
        self._serve("GET")

    def do_POST(self) -> None:  # noqa: N802
        self._serve("POST")
