"""The cell service's HTTP API as a FastAPI app: routes, who is asking, and refusals as JSON naming the field.

``cell_app(service)`` routes each request to the service (``cellbook.cellservice``). Every request's
fields are checked by the pydantic models of ``cellbook.cellrequests``, which are also the request schemas
of ``GET /openapi.json`` and of the API page at ``GET /docs``. Every refusal, whoever makes it, answers
``{"error": reason, "message": ..., "field": ...}``: 400 a value that is not allowed (the field and what it
allows), 401 no valid identity, 403 not allowed, 404 unknown, 409 refused by the book (its field), 421 a
Host of another name on loopback; the transport refuses slow and oversized requests before this app sees
them (``cellbook.cellhttp``).

The pages (calendar, API page, the OpenAPI document) need no identity: a browser cannot send one when it
opens a page, and they hold no data, only what the README already says; the Host check still applies.
"""

# no `from __future__ import annotations`: FastAPI reads the routes' annotations, and those name
# aliases local to cell_app (User, BookingId), which string annotations could not be resolved to
import json
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import asdict, is_dataclass
from datetime import datetime, timedelta
from typing import TYPE_CHECKING, Annotated, Any

import anyio.to_thread
from fastapi import Depends, FastAPI, Path, Request, Security
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException
from starlette.requests import ClientDisconnect
from starlette.types import ASGIApp, Receive, Scope, Send

from cellbook.cellclient import USER_HEADER, CellServiceError
from cellbook.cellpage import FEED_STATES, PAGES, ical_feed, static_page
from cellbook.cellrequests import (
    PATH_PARAMS,
    BookingsQuery,
    BookRequest,
    CancelRequest,
    ChangeRequest,
    EmptyRequest,
    OperatorRequest,
    WindowRequest,
    check_host,
    param_refusal,
    parse_body,
    parse_query,
)
from cellbook.slotbook import BookingRefused, NotFound, PermissionDenied, SlotBookError
from cellbook.slots import MAX_ID, MAX_NAME

if TYPE_CHECKING:
    from cellbook.cellservice import CellService

BODIES = (WindowRequest, BookRequest, ChangeRequest, CancelRequest, OperatorRequest, EmptyRequest)
# the request field a refusal of the book is about, so a form (the calendar page) can point at it
_REFUSED_FIELD = {"overlap": "start", "outside_window": "start", "unknown_model": "models", "unknown_study": "study"}


def _jsonable(value: Any) -> Any:
    """The slot book's records as JSON values: times as ``isoformat()`` (``+00:00``, which the CLI and the
    page read; FastAPI's own encoder would write ``Z``), durations as seconds."""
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


class JSON(JSONResponse):
    """JSON as ``json.dumps`` writes it (``", "`` and ``": "``, ASCII), as the service has always answered."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content).encode()


def _refused(status: int, reason: str | None, message: str, field: str | None = None) -> JSONResponse:
    return JSON({"error": reason, "message": message, "field": field}, status_code=status)


def body(model: type[Any]) -> Any:
    """A route's JSON body as ``model``, parsed by ``parse_body`` (see ``cellbook.cellrequests`` for why
    not by FastAPI); ``takes(model)`` puts its schema on the route's OpenAPI entry."""

    async def read(request: Request) -> Any:
        try:
            raw = await request.body()
        except ClientDisconnect:  # the transport gave up on a body that did not come in time
            raise CellServiceError(408, "request_timeout", "the body did not arrive") from None
        return parse_body(model, raw)

    return Depends(read)


def takes(model: type[Any]) -> dict[str, Any]:
    schema = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {
        "openapi_extra": {
            "requestBody": {"required": model is not EmptyRequest, "content": {"application/json": {"schema": schema}}}
        }
    }


class HostCheck:
    """Refuse (421) a request whose Host is not in ``allowed`` before any route runs (DNS rebinding)."""

    def __init__(self, app: ASGIApp, *, allowed: Callable[[], frozenset[str] | None]) -> None:
        self.app, self.allowed = app, allowed

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        allowed = self.allowed()
        if scope["type"] == "http" and allowed is not None:
            host = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"host"), None)
            try:
                check_host(host, allowed=allowed)
            except CellServiceError as e:
                await _refused(e.status, e.reason, e.message, e.field)(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document with the request bodies' schemas and the refusal's shape, not FastAPI's 422."""
    if app.openapi_schema is None:
        doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        schemas = doc.setdefault("components", {}).setdefault("schemas", {})
        for model in BODIES:
            schemas[model.__name__] = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.pop("HTTPValidationError", None)
        schemas.pop("ValidationError", None)
        schemas["Refusal"] = {
            "type": "object",
            "properties": {
                "error": {"type": "string", "description": "the reason, e.g. bad_time, overlap, forbidden"},
                "message": {"type": "string"},
                "field": {"type": ["string", "null"], "description": "the field refused"},
            },
        }
        refusal = {
            "description": "refused: the reason, and the field where one is to blame",
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Refusal"}}},
        }
        for ops in doc["paths"].values():
            for op in ops.values():
                op["responses"].pop("422", None)
                op["responses"]["4XX"] = refusal
        app.openapi_schema = doc
    return app.openapi_schema


def cell_app(service: "CellService") -> FastAPI:
    from ablations import version

    @asynccontextmanager
    async def lifespan(_: FastAPI) -> AsyncIterator[None]:
        # the endpoints are synchronous (SQLite, Ray, MLflow): this many run at once, the rest wait
        anyio.to_thread.current_default_thread_limiter().total_tokens = service.config.handlers
        yield

    app = FastAPI(
        title="ablations cell service",
        version=version(),
        docs_url=None,
        redoc_url=None,
        openapi_url="/openapi.json",
        lifespan=lifespan,
        default_response_class=JSON,
        description=__doc__.split("\n\n")[1],
    )
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    app.add_middleware(HostCheck, allowed=lambda: service.hosts)
    _handlers(app)

    user_header = APIKeyHeader(name=USER_HEADER, auto_error=False, description="who you are (a user name)")
    bearer = HTTPBearer(auto_error=False, description="your token, where the service has a tokens file")

    async def caller(
        user: Annotated[str | None, Security(user_header)],
        token: Annotated[HTTPAuthorizationCredentials | None, Security(bearer)],
    ) -> str:
        return service.identify(user=user, token=token.credentials if token else None)

    User = Annotated[str, Depends(caller)]
    BookingId = Annotated[int, Path(ge=1, le=MAX_ID, description=PATH_PARAMS["booking_id"][1])]
    JobId = Annotated[str, Path(min_length=1, max_length=MAX_NAME, description=PATH_PARAMS["job_id"][1])]
    b = service.book

    def page(request: Request) -> Any:
        return static_page(request.url.path)

    for path in PAGES:
        app.add_api_route(path, page, methods=["GET"], include_in_schema=False)

    @app.get("/status", summary="the cell, the slot in progress, the studies this cell runs")
    def status(user: User) -> Any:
        return _jsonable(service.status())

    @app.get("/me", summary="who you are here, and whether an operator")
    def me(user: User) -> Any:
        return {"user": user, "operator": b.is_operator(user)}

    @app.get("/calendar.ics", summary="an iCalendar feed of a user's bookings (default: yours)")
    def calendar(user: User, owner: str | None = None) -> Any:
        who = parse_query(BookingsQuery, {"owner": owner or user}).owner
        return ical_feed(
            b.bookings(owner=who, states=list(FEED_STATES)), owner=who, service=service.url.split("://")[1]
        )

    @app.get("/windows", summary="the availability windows")
    def windows(user: User) -> Any:
        return _jsonable(b.windows())

    @app.post("/windows", summary="open a window for bookings (operators)", **takes(WindowRequest))
    def open_window(user: User, w: Annotated[WindowRequest, body(WindowRequest)]) -> Any:
        return _jsonable(b.open_window(by=user, start=w.start, end=w.end, note=w.note))

    @app.get("/bookings", summary="bookings, of an owner and in states if given")
    def bookings(user: User, owner: str | None = None, states: str | None = None) -> Any:
        q = parse_query(BookingsQuery, {"owner": owner, "states": states})
        return _jsonable(b.bookings(owner=q.owner, states=q.states))

    @app.post("/bookings", summary="book a slot for a study's job", **takes(BookRequest))
    def book(user: User, req: Annotated[BookRequest, body(BookRequest)]) -> Any:
        return _jsonable(service.book_slot(req, user=user))

    @app.post(
        "/bookings/{booking_id}/cancel", summary="cancel a booking (its owner or an operator)", **takes(CancelRequest)
    )
    def cancel(user: User, booking_id: BookingId, c: Annotated[CancelRequest, body(CancelRequest)]) -> Any:
        return _jsonable(b.cancel(booking_id, by=user, reason=c.reason))

    @app.post("/bookings/{booking_id}/change", summary="move, resize or retarget a booking", **takes(ChangeRequest))
    def change(user: User, booking_id: BookingId, c: Annotated[ChangeRequest, body(ChangeRequest)]) -> Any:
        return _jsonable(service.change_slot(booking_id, c, user=user))

    @app.get("/jobs/{job_id}", summary="a job: its bookings, budget, progress so far, whether finished")
    def job(user: User, job_id: JobId) -> Any:
        return _jsonable(b.job(job_id))

    @app.post("/operators", summary="grant the operator role (operators)", **takes(OperatorRequest))
    def operators(user: User, o: Annotated[OperatorRequest, body(OperatorRequest)]) -> Any:
        b.grant_operator(o.name, by=user)
        return {"granted": o.name}

    @app.post("/fault/clear", summary="clear the cell's latched fault (operators)", **takes(EmptyRequest))
    def clear_fault(user: User, _: Annotated[EmptyRequest, body(EmptyRequest)]) -> Any:
        return _jsonable(service.clear_fault(user=user))

    return app


def _handlers(app: FastAPI) -> None:
    @app.exception_handler(CellServiceError)
    async def cell_error(_: Request, e: CellServiceError) -> JSONResponse:
        return _refused(e.status, e.reason, e.message, e.field)

    @app.exception_handler(RequestValidationError)
    async def invalid(_: Request, e: RequestValidationError) -> JSONResponse:
        r = param_refusal(list(e.errors()))
        return _refused(r.status, r.reason, r.message, r.field)

    @app.exception_handler(BookingRefused)
    async def refused(_: Request, e: BookingRefused) -> JSONResponse:
        return _refused(409, e.reason, str(e).split(": ", 1)[-1], _REFUSED_FIELD.get(e.reason))

    @app.exception_handler(PermissionDenied)
    async def forbidden(_: Request, e: PermissionDenied) -> JSONResponse:
        return _refused(403, "forbidden", str(e))

    @app.exception_handler(NotFound)
    async def not_found(_: Request, e: NotFound) -> JSONResponse:
        return _refused(404, "not_found", str(e))

    @app.exception_handler(SlotBookError)
    async def slot_book(_: Request, e: SlotBookError) -> JSONResponse:
        return _refused(500, "slot_book", str(e))

    @app.exception_handler(HTTPException)
    async def http(request: Request, e: HTTPException) -> JSONResponse:
        if e.status_code in (404, 405):  # 405 too: a path of another method is no endpoint either
            return _refused(404, "not_found", f"no endpoint {request.method} {request.url.path}")
        return _refused(e.status_code, "http", str(e.detail))

    @app.exception_handler(Exception)
    async def internal(request: Request, e: Exception) -> JSONResponse:
        # answered, never a dropped connection; Starlette then re-raises it, so uvicorn logs the traceback
        return _refused(500, "internal", f"{type(e).__name__}: {e}")
