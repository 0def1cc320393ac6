"""The cell service: the slot book and the hardware actor behind a small HTTP/JSON API on the robot's host.

``CellService(config).start()`` starts the hardware actor (refusing a bad cell config, e.g. a corrupt
calibration file, before anything moves), the scheduler that runs each booking in its slot, and an HTTP
server on 127.0.0.1 unless ``host`` says otherwise. Requests name their user in ``X-Cell-User``; with a
``tokens_file`` (``{"user": "token"}``, needed to listen beyond loopback) a matching
``Authorization: Bearer`` token proves it. The book enforces who may do what (operators open windows;
only a booking's owner or an operator changes or cancels it). Bookings are checked before they are
written: the study must be one this cell runs and every model a run on the tracking server that holds a
model file. Refusals answer 409 with ``{"error": reason, "message": ...}`` (403 not allowed, 404 unknown,
400 malformed, 401 unauthenticated).

API: ``GET /status``, ``GET|POST /windows``, ``GET|POST /bookings``, ``POST /bookings/ID/cancel``,
``POST /bookings/ID/change``, ``GET /jobs/JOB_ID``, ``POST /operators``, ``POST /fault/clear``.
``ablations.cellclient.CellClient`` speaks it (the CLI and the tests use it).
"""

from __future__ import annotations

import hmac
import json
import threading
import urllib.parse
from collections.abc import Callable
from dataclasses import asdict, is_dataclass
from datetime import datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from ablations.cell import RemoteCell, start_cell_actor, stop_cell_actor
from ablations.cellclient import USER_HEADER, CellServiceError
from ablations.cellconfig import CellServiceConfig
from ablations.celljob import JobRunner, resolve_models
from ablations.slotbook import BookingRefused, NotFound, PermissionDenied, SlotBook, SlotBookError
from ablations.spec import load_study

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


def _time(body: dict[str, Any], key: str) -> datetime:
    value = body.get(key)
    try:
        return datetime.fromisoformat(value)
    except (TypeError, ValueError):
        raise CellServiceError(400, "bad_request", f"{key}={value!r}: must be an ISO 8601 time with a zone, "
                               "e.g. 2030-05-06T08:00:00+00:00") from None


def _seconds(body: dict[str, Any], key: str) -> timedelta:
    value = body.get(key)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value <= 0:
        raise CellServiceError(400, "bad_request", f"{key}={value!r}: must be a positive number of seconds")
    return timedelta(seconds=value)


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
        self.actor: Any = None
        self.runner: JobRunner | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._http: ThreadingHTTPServer | None = None

    @property
    def url(self) -> str:
        assert self._http is not None, "the service is not started"
        host, port = self._http.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> str:
        cfg = self.config
        for name in cfg.operators:
            if not self.book.is_operator(name):
                existing = self.book.operators()
                self.book.grant_operator(name, by=existing[0] if existing else name)
        # one service per book: a slot still marked running was left so by a service that died
        for stale in self.book.bookings(states=["running"]):
            self.book.end_run(stale.id, finished=False)
        self.actor = start_cell_actor(factory=cfg.cell_factory, kwargs=cfg.cell_kwargs, name=cfg.actor_name,
                                      resource=cfg.resource)
        try:
            self.runner = JobRunner(book=self.book, cell=RemoteCell(self.actor), studies=self.studies,
                                    tracking_uri=self.tracking_uri, runs_root=self.runs_root,
                                    model_artifact=cfg.model_artifact, stop_margin=timedelta(seconds=cfg.stop_margin_s),
                                    cpus=cfg.cpus)
            self._http = ThreadingHTTPServer((cfg.host, cfg.port), _handler(self))
            self._http.daemon_threads = True
        except BaseException:
            stop_cell_actor(self.actor, resource=self.config.resource)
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
        if self.actor is not None:
            stop_cell_actor(self.actor, resource=self.config.resource)
            self.actor = None

    def __enter__(self) -> "CellService":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ requests

    def identify(self, headers: Any) -> str:
        user = (headers.get(USER_HEADER) or "").strip()
        if not user:
            raise CellServiceError(401, "unauthenticated", f"say who you are in the {USER_HEADER} header (--user)")
        if self.tokens is not None:
            auth = headers.get("Authorization") or ""
            token = auth[7:] if auth.startswith("Bearer ") else ""
            expected = self.tokens.get(user)
            if expected is None or not hmac.compare_digest(token.encode(), expected.encode()):
                raise CellServiceError(401, "unauthenticated", f"no valid token for user {user!r} (--token)")
        return user

    def handle(self, method: str, path: str, query: dict[str, str], body: dict[str, Any], user: str) -> Any:
        parts = [p for p in path.split("/") if p]
        b = self.book
        if method == "GET" and parts == ["status"]:
            current = self.runner.current if self.runner else None
            running = None if current is None else {"booking_id": current.id, "job_id": current.job_id}
            return {"cell": RemoteCell(self.actor).status(), "active": b.active(), "running": running,
                    "studies": sorted(self.studies)}
        if parts == ["windows"]:
            if method == "GET":
                return b.windows()
            return b.open_window(by=user, start=_time(body, "start"), end=_time(body, "end"), note=str(body.get("note", "")))
        if parts == ["bookings"] and method == "GET":
            states = query.get("states")
            return b.bookings(owner=query.get("owner"), states=states.split(",") if states else None)
        if parts == ["bookings"] and method == "POST":
            return self._book(body, user)
        if len(parts) == 3 and parts[0] == "bookings" and method == "POST" and parts[2] in ("cancel", "change"):
            try:
                booking_id = int(parts[1])
            except ValueError:
                raise CellServiceError(400, "bad_request", f"booking id {parts[1]!r} is not a number") from None
            if parts[2] == "cancel":
                return b.cancel(booking_id, by=user, reason=str(body.get("reason", "")))
            models = body.get("models")
            if models is not None:
                self._check_models(models)
            return b.change(booking_id, by=user, start=_time(body, "start") if "start" in body else None,
                            length=_seconds(body, "length_s") if "length_s" in body else None,
                            picks=body.get("picks"), epochs=body.get("epochs"), models=models)
        if len(parts) == 2 and parts[0] == "jobs" and method == "GET":
            return b.job(parts[1])
        if parts == ["operators"] and method == "POST":
            b.grant_operator(str(body.get("name", "")), by=user)
            return {"granted": body.get("name")}
        if parts == ["fault", "clear"] and method == "POST":
            if not b.is_operator(user):
                raise PermissionDenied(f"{user!r} may not clear a cell fault: only an operator may")
            return {"cleared": RemoteCell(self.actor).clear_fault(only_recoverable=False)}
        raise CellServiceError(404, "not_found", f"no endpoint {method} /{'/'.join(parts)}")

    def _check_models(self, models: Any) -> None:
        if isinstance(models, str) or not isinstance(models, list) or not models:
            raise BookingRefused("bad_request", f"models={models!r}: must be a non-empty list of MLflow run ids")
        resolve_models(self.runner.tracker.client, models, artifact=self.config.model_artifact)

    def _book(self, body: dict[str, Any], user: str) -> Any:
        study = body.get("study")
        if study not in self.studies:
            raise BookingRefused("unknown_study", f"study {study!r}: this cell runs {sorted(self.studies)}")
        for key in ("picks", "epochs"):
            if key in body and body[key] is not None and (isinstance(body[key], bool) or not isinstance(body[key], int)
                                                           or body[key] < 1):
                raise BookingRefused("bad_quantity", f"{key}={body[key]!r}: must be a whole number of at least 1")
        self._check_models(body.get("models"))
        return self.book.book(who=user, study=study, models=body["models"], start=_time(body, "start"),
                              length=_seconds(body, "length_s"), picks=body.get("picks"), epochs=body.get("epochs"),
                              job_id=body.get("job_id"), new_job=bool(body.get("new_job", False)),
                              note=str(body.get("note", "")))


_STATUS = {BookingRefused: (409, None), PermissionDenied: (403, "forbidden"), NotFound: (404, "not_found")}


def _handler(service: CellService) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "ablations-cell/1"

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - the base class's name
            return None  # requests are not logged to stderr; the slot book keeps the audit trail

        def _serve(self, method: str) -> None:
            url = urllib.parse.urlsplit(self.path)
            query = dict(urllib.parse.parse_qsl(url.query))
            try:
                user = service.identify(self.headers)
                body: Any = {}
                length = int(self.headers.get("Content-Length") or 0)
                if length:
                    try:
                        body = json.loads(self.rfile.read(length))
                    except json.JSONDecodeError as e:
                        raise CellServiceError(400, "bad_request", f"the body is not JSON: {e}") from None
                if not isinstance(body, dict):
                    raise CellServiceError(400, "bad_request", "the body must be a JSON object")
                status, payload = 200, _jsonable(service.handle(method, url.path, query, body, user))
            except CellServiceError as e:
                status, payload = e.status, {"error": e.reason, "message": e.message}
            except BookingRefused as e:
                status, payload = 409, {"error": e.reason, "message": str(e).split(": ", 1)[-1]}
            except (PermissionDenied, NotFound) as e:
                status, payload = _STATUS[type(e)][0], {"error": _STATUS[type(e)][1], "message": str(e)}
            except SlotBookError as e:
                status, payload = 500, {"error": "slot_book", "message": str(e)}
            except Exception as e:  # noqa: BLE001 - answer, never drop the connection
                status, payload = 500, {"error": "internal", "message": f"{type(e).__name__}: {e}"}
            data = json.dumps(payload).encode()
            self.send_response(status)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def do_GET(self) -> None:  # noqa: N802 - http.server's naming
            self._serve("GET")

        def do_POST(self) -> None:  # noqa: N802
            self._serve("POST")

    return Handler
