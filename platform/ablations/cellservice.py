"""The cell service: the slot book and the hardware actor behind a small HTTP/JSON API on the robot's host.

``CellService(config).start()`` starts the hardware actor (refusing a bad cell config, e.g. a corrupt
calibration file, before anything moves), the scheduler that runs each booking in its slot, and an HTTP
server on 127.0.0.1 unless ``host`` says otherwise. Requests name their user in ``X-Cell-User``; with a
``tokens_file`` (``{"user": "token"}``, needed to listen beyond loopback) a matching
``Authorization: Bearer`` token proves it. The book enforces who may do what (operators open windows;
only a booking's owner or an operator changes or cancels it). Bookings are checked before they are
written: the study must be one this cell runs and every model a run on the tracking server that holds a
model file. Refusals answer ``{"error": reason, "message": ..., "field": ...}``: 409 refused by the book,
400 a value that is not allowed (the field and what it allows, checked in ``ablations.cellrequests``),
403 not allowed, 404 unknown, 401 unauthenticated, 421 a Host header of another name on loopback; slow or
oversized requests are refused by the transport (``ablations.cellhttp``: 408, 411, 413, 431, 503).

API: ``GET /status``, ``GET /me``, ``GET|POST /windows``, ``GET|POST /bookings``, ``POST /bookings/ID/cancel``,
``POST /bookings/ID/change``, ``GET /jobs/JOB_ID``, ``POST /operators``, ``POST /fault/clear``,
``GET /calendar.ics?owner=NAME``; the calendar page at ``GET /`` (``ablations.cellpage``).
``ablations.cellclient.CellClient`` speaks it (the CLI and the tests use it).
"""

from __future__ import annotations

import hmac
import logging
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import asdict, is_dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from ablations.cell import RemoteCell, start_cell_actor, stop_cell_actor
from ablations.cellclient import USER_HEADER, CellServiceError
from ablations.cellconfig import CellServiceConfig, is_loopback
from ablations.cellhttp import CellHTTPServer, HTTPLimits, Raw
from ablations.celljob import JobRunner, resolve_models
from ablations.cellpage import FEED_STATES, ical_feed, static_page
from ablations.cellrequests import (
    BookingsQuery,
    BookRequest,
    CancelRequest,
    ChangeRequest,
    EmptyRequest,
    Headers,
    OperatorRequest,
    WindowRequest,
    booking_id,
    check_host,
    check_user,
    job_id,
    loopback_hosts,
    parse_body,
    parse_query,
)
from ablations.slotbook import (
    BookingRefused,
    NotFound,
    PermissionDenied,
    SlotBook,
    SlotBookError,
)
from ablations.spec import load_study

log = logging.getLogger(__name__)


def _jsonable(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        value = asdict(value)
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, datetime):
        return value.isoformat()
    if isinstance(value, timedelta):
        return value.total_seconds()
    return value


class CellService:
    """The running service: ``start()`` returns its URL, ``stop()`` ends the actor, scheduler and server."""

    def __init__(self, config: CellServiceConfig, *, tracking_uri: str, runs_root: Path,
                 clock: Callable[[], datetime] | None = None) -> None:
        """``clock``: the slot book's notion of now (default: the system clock, UTC)."""
        self.config = config
        self.tracking_uri, self.runs_root = tracking_uri, Path(runs_root)
        self.book = SlotBook(config.book, clock=clock, min_length=timedelta(seconds=config.min_slot_s),
                             max_length=timedelta(seconds=config.max_slot_s))
        self.studies = {}
        for path in config.studies:
            study = load_study(path)
            self.studies[study.name] = study
        self.tokens = config.load_tokens()
        self.cell: RemoteCell | None = None
        """The hardware actor, through the one handle that holds its capability (only it moves the robot)."""
        self.runner: JobRunner | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._http: CellHTTPServer | None = None
        self._hosts: frozenset[str] | None = None
        """Host headers accepted: on loopback only its own names and port (DNS rebinding); else any."""

    @property
    def url(self) -> str:
        assert self._http is not None, "the service is not started"
        host, port = self._http.server_address[:2]
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def start(self) -> str:
        cfg = self.config
        for name in cfg.operators:
            if not self.book.is_operator(name):
                existing = self.book.operators()
                self.book.grant_operator(name, by=existing[0] if existing else name)
        # one service per book: a slot still marked running was left so by a service that died
        for stale in self.book.bookings(states=["running"]):
            self.book.end_run(stale.id, finished=False)
        self.cell = start_cell_actor(factory=cfg.cell_factory, kwargs=cfg.cell_kwargs, name=cfg.actor_name,
                                     resource=cfg.resource)
        try:
            self.runner = JobRunner(book=self.book, cell=self.cell, studies=self.studies,
                                    tracking_uri=self.tracking_uri, runs_root=self.runs_root,
                                    model_artifact=cfg.model_artifact, stop_margin=timedelta(seconds=cfg.stop_margin_s),
                                    cpus=cfg.cpus)
            limits = HTTPLimits(request_timeout_s=cfg.request_timeout_s, max_body_bytes=cfg.max_body_bytes,
                                handlers=cfg.handlers)
            self._http = CellHTTPServer((cfg.host, cfg.port), app=self.answer, limits=limits)
            if is_loopback(cfg.host):
                self._hosts = loopback_hosts(self._http.server_address[1], bound=cfg.host)
        except BaseException:
            stop_cell_actor(self.cell, resource=self.config.resource)
            raise
        for name, target in (("cell-http", self._http.serve_forever),
                             ("cell-scheduler", lambda: self.runner.serve(self._stop, poll_s=cfg.poll_s))):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self.url

    def stop(self, *, timeout_s: float = 120.0) -> None:
        """A running job stops at its next pick (its booking is interrupted, resumable); then all ends."""
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        for t in self._threads:
            t.join(timeout=timeout_s)
        if self.cell is not None:
            stop_cell_actor(self.cell, resource=self.config.resource)
            self.cell = None

    def __enter__(self) -> "CellService":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ requests

    def answer(self, *, method: str, target: str, headers: Headers, body: bytes) -> tuple[int, Any]:
        """One request, whatever carries it: (HTTP status, JSON-able payload); every refusal is a 4xx."""
        url = urllib.parse.urlsplit(target)
        try:
            if self._hosts is not None:
                check_host(headers.get("Host"), allowed=self._hosts)
            if method == "GET" and (page := static_page(url.path)) is not None:
                return 200, page  # the calendar page and its script hold no data: no identity needed
            user = self.identify(headers)
            query = dict(urllib.parse.parse_qsl(url.query))
            result = self.handle(method, url.path, query, body, user)
            return 200, result if isinstance(result, Raw) else _jsonable(result)
        except CellServiceError as e:
            return e.status, {"error": e.reason, "message": e.message, "field": e.field}
        except BookingRefused as e:
            return 409, {"error": e.reason, "message": str(e).split(": ", 1)[-1], "field": _REFUSED_FIELD.get(e.reason)}
        except (PermissionDenied, NotFound) as e:
            return _STATUS[type(e)][0], {"error": _STATUS[type(e)][1], "message": str(e)}
        except SlotBookError as e:
            return 500, {"error": "slot_book", "message": str(e)}
        except Exception as e:  # noqa: BLE001 - answer, never drop the connection
            log.exception("cell service: %s %s failed", method, url.path)
            return 500, {"error": "internal", "message": f"{type(e).__name__}: {e}"}

    def identify(self, headers: Headers) -> str:
        user = check_user(headers.get(USER_HEADER))
        if self.tokens is not None:
            auth = headers.get("Authorization") or ""
            token = auth[7:] if auth.startswith("Bearer ") else ""
            expected = self.tokens.get(user)
            if expected is None or not hmac.compare_digest(token.encode(), expected.encode()):
                raise CellServiceError(401, "unauthenticated", f"no valid token for user {user!r} (--token)")
        return user

    def handle(self, method: str, path: str, query: dict[str, str], body: bytes, user: str) -> Any:
        """Route a request whose body is still bytes; each route checks its fields (``ablations.cellrequests``)."""
        parts = [p for p in path.split("/") if p]
        b = self.book
        if method == "GET" and parts == ["status"]:
            current = self.runner.current if self.runner else None
            running = None if current is None else {"booking_id": current.id, "job_id": current.job_id}
            return {"cell": self.cell.status(), "active": b.active(), "running": running,
                    "studies": sorted(self.studies)}
        if method == "GET" and parts == ["me"]:  # what the page shows and offers: an operator's view or a user's
            return {"user": user, "operator": b.is_operator(user)}
        if method == "GET" and parts == ["calendar.ics"]:
            owner = parse_query(BookingsQuery, {"owner": query.get("owner") or user, "states": None}).owner
            return ical_feed(b.bookings(owner=owner, states=list(FEED_STATES)), owner=owner,
                             service=self.url.split("://", 1)[1])
        if parts == ["windows"] and method == "GET":
            return b.windows()
        if parts == ["windows"] and method == "POST":
            w = parse_body(WindowRequest, body)
            return b.open_window(by=user, start=w.start, end=w.end, note=w.note)
        if parts == ["bookings"] and method == "GET":
            states = query.get("states")
            q = parse_query(BookingsQuery, {"owner": query.get("owner"), "states": states.split(",") if states else None})
            return b.bookings(owner=q.owner, states=q.states)
        if parts == ["bookings"] and method == "POST":
            return self._book(parse_body(BookRequest, body), user)
        if len(parts) == 3 and parts[0] == "bookings" and method == "POST" and parts[2] in ("cancel", "change"):
            bid = booking_id(parts[1])
            if parts[2] == "cancel":
                return b.cancel(bid, by=user, reason=parse_body(CancelRequest, body).reason)
            c = parse_body(ChangeRequest, body)
            if c.models is not None:
                self._check_models(c.models)
            return b.change(bid, by=user, start=c.start, picks=c.picks, epochs=c.epochs, models=c.models,
                            length=None if c.length_s is None else timedelta(seconds=c.length_s))
        if len(parts) == 2 and parts[0] == "jobs" and method == "GET":
            return b.job(job_id(parts[1]))
        if parts == ["operators"] and method == "POST":
            name = parse_body(OperatorRequest, body).name
            b.grant_operator(name, by=user)
            return {"granted": name}
        if parts == ["fault", "clear"] and method == "POST":
            parse_body(EmptyRequest, body)
            if not b.is_operator(user):
                raise PermissionDenied(f"{user!r} may not clear a cell fault: only an operator may")
            return {"cleared": self.cell.clear_fault(only_recoverable=False)}
        raise CellServiceError(404, "not_found", f"no endpoint {method} /{'/'.join(parts)}")

    def _check_models(self, models: list[str]) -> None:
        resolve_models(self.runner.tracker.client, models, artifact=self.config.model_artifact)

    def _book(self, req: BookRequest, user: str) -> Any:
        if req.study not in self.studies:
            raise BookingRefused("unknown_study", f"study {req.study!r}: this cell runs {sorted(self.studies)}")
        self._check_models(req.models)
        return self.book.book(who=user, study=req.study, models=req.models, start=req.start,
                              length=timedelta(seconds=req.length_s), picks=req.picks, epochs=req.epochs,
                              job_id=req.job_id, new_job=req.new_job, note=req.note)


# the request field a refusal of the book is about, so a form (the calendar page) can point at it
_REFUSED_FIELD = {"overlap": "start", "outside_window": "start", "unknown_model": "models", "unknown_study": "study"}
_STATUS = {BookingRefused: (409, None), PermissionDenied: (403, "forbidden"), NotFound: (404, "not_found")}
