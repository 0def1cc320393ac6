"""The cell service: the slot book and the hardware actor behind a small HTTP/JSON API on the robot's host.

``CellService(config).start()`` starts the hardware actor (refusing a bad cell config, e.g. a corrupt
calibration file, before anything moves), the scheduler that runs each booking in its slot, and the API
(``cellbook.cellapi``, a FastAPI app) on uvicorn (``cellbook.cellhttp``) on 127.0.0.1 unless ``host``
says otherwise. Requests name their user in ``X-Cell-User``; with a ``tokens_file`` (``{"user": "token"}``,
needed to listen beyond loopback) a matching ``Authorization: Bearer`` token proves it. The book enforces
who may do what (operators open windows; only a booking's owner or an operator changes or cancels it).
Bookings are checked before they are written: the study must be one this cell runs and every model a run
on the tracking server that holds a model file.

API: ``GET /status``, ``GET /me``, ``GET|POST /windows``, ``GET|POST /bookings``, ``POST /bookings/ID/cancel``,
``POST /bookings/ID/change``, ``GET /jobs/JOB_ID``, ``POST /operators``, ``POST /fault/clear``,
``GET /calendar.ics?owner=NAME``; the calendar page at ``GET /`` (``cellbook.cellpage``), the API's page
at ``GET /docs`` and its OpenAPI document at ``GET /openapi.json``.
``cellbook.cellclient.CellClient`` speaks it (the CLI and the tests use it).
"""

from __future__ import annotations

import hmac
import logging
import threading
from collections.abc import Callable
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

from ablations.spec import load_study

from cellbook.cellapi import cell_app
from cellbook.cellclient import CellServiceError
from cellbook.cellconfig import CellServiceConfig, is_loopback
from cellbook.cellhttp import CellServer, HTTPLimits
from cellbook.celljob import JobRunner, check_budget_names, resolve_models
from cellbook.cellrequests import BookRequest, ChangeRequest, check_user, loopback_hosts, requested_budget
from cellbook.remotecell import RemoteCell, start_cell_actor, stop_cell_actor
from cellbook.slotbook import Booking, BookingRefused, PermissionDenied, SlotBook

log = logging.getLogger(__name__)


class CellService:
    """The running service: ``start()`` returns its URL, ``stop()`` ends the actor, scheduler and server."""

    def __init__(
        self,
        config: CellServiceConfig,
        *,
        tracking_uri: str,
        runs_root: Path,
        clock: Callable[[], datetime] | None = None,
    ) -> None:
        """``clock``: the slot book's notion of now (default: the system clock, UTC)."""
        self.config = config
        self.tracking_uri, self.runs_root = tracking_uri, Path(runs_root)
        self.book = SlotBook(
            config.book,
            clock=clock,
            min_length=timedelta(seconds=config.min_slot_s),
            max_length=timedelta(seconds=config.max_slot_s),
        )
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
        self._http: CellServer | None = None
        self.hosts: frozenset[str] | None = None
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
        self.cell = start_cell_actor(
            factory=cfg.cell_factory, kwargs=cfg.cell_kwargs, name=cfg.actor_name, resource=cfg.resource
        )
        try:
            self.runner = JobRunner(
                book=self.book,
                cell=self.cell,
                studies=self.studies,
                tracking_uri=self.tracking_uri,
                runs_root=self.runs_root,
                model_artifact=cfg.model_artifact,
                stop_margin=timedelta(seconds=cfg.stop_margin_s),
                cpus=cfg.cpus,
            )
            limits = HTTPLimits(
                request_timeout_s=cfg.request_timeout_s, max_body_bytes=cfg.max_body_bytes, handlers=cfg.handlers
            )
            self._http = CellServer((cfg.host, cfg.port), app=cell_app(self), limits=limits)
            if is_loopback(cfg.host):
                self.hosts = loopback_hosts(self._http.server_address[1], bound=cfg.host)
            self._http.start()
        except BaseException:
            if self._http is not None:
                self._http.stop()
            stop_cell_actor(self.cell, resource=self.config.resource)
            raise
        t = threading.Thread(
            target=self.runner.serve,
            args=(self._stop,),
            kwargs={"poll_s": cfg.poll_s},
            name="cell-scheduler",
            daemon=True,
        )
        t.start()
        self._threads.append(t)
        return self.url

    def stop(self, *, timeout_s: float = 120.0) -> None:
        """A running job stops at its next pick (its booking is interrupted, resumable); then all ends."""
        self._stop.set()
        if self._http is not None:
            self._http.stop()
        for t in self._threads:
            t.join(timeout=timeout_s)
        if self.cell is not None:
            stop_cell_actor(self.cell, resource=self.config.resource)
            self.cell = None

    def __enter__(self) -> CellService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ what the API asks (cellbook.cellapi)

    def identify(self, *, user: str | None, token: str | None) -> str:
        """The caller named by ``X-Cell-User``, proven by its bearer ``token`` where the service has tokens."""
        name = check_user(user)
        if self.tokens is not None:
            expected = self.tokens.get(name)
            if expected is None or not hmac.compare_digest((token or "").encode(), expected.encode()):
                raise CellServiceError(401, "unauthenticated", f"no valid token for user {name!r} (--token)")
        return name

    def status(self) -> dict[str, Any]:
        current = self.runner.current if self.runner else None
        running = None if current is None else {"booking_id": current.id, "job_id": current.job_id}
        return {
            "cell": self.cell.status(),
            "active": self.book.active(),
            "running": running,
            "studies": sorted(self.studies),
        }

    def book_slot(self, req: BookRequest, *, user: str) -> Booking:
        study = self.studies.get(req.study)
        if study is None:
            raise BookingRefused("unknown_study", f"study {req.study!r}: this cell runs {sorted(self.studies)}")
        budget = requested_budget(req) or {}
        check_budget_names(study, budget)
        self._check_models(req.models)
        return self.book.book(
            who=user,
            study=req.study,
            models=req.models,
            start=req.start,
            length=timedelta(seconds=req.length_s),
            budget=budget,
            job_id=req.job_id,
            new_job=req.new_job,
            note=req.note,
        )

    def change_slot(self, booking_id: int, c: ChangeRequest, *, user: str) -> Booking:
        budget = requested_budget(c)
        if budget is not None:
            study = self.studies.get(self.book.get(booking_id).study)
            if study is not None:  # a study this cell no longer runs: its slot will end unrun anyway
                check_budget_names(study, budget)
        if c.models is not None:
            self._check_models(c.models)
        return self.book.change(
            booking_id,
            by=user,
            start=c.start,
            budget=budget,
            models=c.models,
            length=None if c.length_s is None else timedelta(seconds=c.length_s),
        )

    def clear_fault(self, *, user: str) -> dict[str, Any]:
        if not self.book.is_operator(user):
            raise PermissionDenied(f"{user!r} may not clear a cell fault: only an operator may")
        return {"cleared": self.cell.clear_fault(only_recoverable=False)}

    def _check_models(self, models: list[str]) -> None:
        resolve_models(self.runner.tracker.client, models, artifact=self.config.model_artifact)
