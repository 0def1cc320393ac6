"""The cell API's requests as data: every body, query, path and header value the service takes is checked
here, field by field, before anything runs: types, ranges, lengths, finite numbers, times the slot book can
hold, JSON nesting, the Host header. A refusal names the field and what it allows (HTTP 400, or 421 for a
Host of another name), never an internal error.

The pydantic models below are the FastAPI app's request schemas (``cellbook.cellapi``, so they are the
OpenAPI page's too); a body is parsed by ``parse_body`` rather than by FastAPI, because FastAPI would parse
it with ``json.loads`` (NaN, lone surrogates and any nesting accepted, a deep one a RecursionError) and
validate in Python mode, where a strict model takes no ISO time. The limits themselves are the slot
book's (``cellbook.slots``), so the book refuses the same values when it is called directly.
"""

from __future__ import annotations

import json
import re
from datetime import datetime
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
)

from cellbook.cellclient import CellServiceError
from cellbook.slots import (
    MAX_BUDGET_KEYS,
    MAX_ID,
    MAX_MODELS,
    MAX_NAME,
    MAX_QUANTITY,
    MAX_TEXT,
    STATES,
    TIME_MAX,
    TIME_MIN,
)

MAX_DEPTH = 8
"""JSON nesting a request body may have (the deepest real one is 2: the object and its models list)."""
MAX_SECONDS = 366 * 86400
"""Longest length a request may give; the book then applies its own min and max slot."""
USER_FIELD = "X-Cell-User"


def _in_book_range(value: datetime) -> datetime:
    if not TIME_MIN <= value < TIME_MAX:
        raise ValueError(f"the time must lie from {TIME_MIN.date()} to {TIME_MAX.date()} (UTC)")
    return value


Name = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=MAX_NAME)]
Text = Annotated[str, StringConstraints(max_length=MAX_TEXT)]
Time = Annotated[AwareDatetime, AfterValidator(_in_book_range)]
Seconds = Annotated[float, Field(gt=0, le=MAX_SECONDS)]
Quantity = Annotated[int, Field(ge=1, le=MAX_QUANTITY)]
Models = Annotated[list[Name], Field(min_length=1, max_length=MAX_MODELS)]
Budget = Annotated[dict[Name, Quantity], Field(min_length=1, max_length=MAX_BUDGET_KEYS)]

_NAME = f"a name of at most {MAX_NAME} characters, not empty"
_TEXT = f"a text of at most {MAX_TEXT} characters"
_TIME = f"an ISO 8601 time with a zone, from {TIME_MIN.date()} to {TIME_MAX.date()}, e.g. 2030-05-06T08:00:00+00:00"
_SECONDS = f"seconds, a finite number above 0 and at most {MAX_SECONDS}"
_QUANTITY = f"a whole number, at least 1 and at most {MAX_QUANTITY}, or null"
_BUDGET = (
    f"an object of 1 to {MAX_BUDGET_KEYS} of the study step's budget names, each a whole number from 1 to "
    f'{MAX_QUANTITY}, e.g. {{"picks": 400}}, or null'
)
_MODELS = f"a list of 1 to at most {MAX_MODELS} MLflow run ids (NAME=RUN_ID), each {_NAME}"


class _Request(BaseModel):
    # strict: no "5" for 5 or true for 1; no NaN or Infinity; unknown fields are refused, not ignored
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)


class WindowRequest(_Request):
    """``POST /windows``: open the cell for bookings (operators)."""

    start: Time = Field(description=_TIME)
    end: Time = Field(description=_TIME)
    note: Text = Field("", description=_TEXT)


class BookRequest(_Request):
    """``POST /bookings``: book a slot for a study's job."""

    study: Name = Field(description=f"a study this cell runs, {_NAME}")
    models: Models = Field(description=_MODELS)
    start: Time = Field(description=_TIME)
    length_s: Seconds = Field(description=_SECONDS)
    budget: Budget | None = Field(None, description=_BUDGET)
    picks: Quantity | None = Field(None, description=f"budget entry picks, shorthand: {_QUANTITY}")
    epochs: Quantity | None = Field(None, description=f"budget entry epochs, shorthand: {_QUANTITY}")
    note: Text = Field("", description=_TEXT)
    new_job: bool = Field(False, description="true or false")
    job_id: Name | None = Field(None, description=f"a job id, {_NAME}, or null")


class ChangeRequest(_Request):
    """``POST /bookings/ID/change``: move, resize or retarget a booking; omitted fields stay."""

    start: Time | None = Field(None, description=_TIME)
    length_s: Seconds | None = Field(None, description=_SECONDS)
    budget: Budget | None = Field(None, description=_BUDGET)
    picks: Quantity | None = Field(None, description=f"budget entry picks, shorthand: {_QUANTITY}")
    epochs: Quantity | None = Field(None, description=f"budget entry epochs, shorthand: {_QUANTITY}")
    models: Models | None = Field(None, description=_MODELS)


BUDGET_SHORTHANDS = ("picks", "epochs")
"""Request fields that stand for a budget entry of that name (what users typed before budgets were the
step's own); the study's step must still declare the name."""


def requested_budget(req: BookRequest | ChangeRequest) -> dict[str, int] | None:
    """The request's budget with its shorthand fields merged in (None: it gives none)."""
    shorthand = {name: getattr(req, name) for name in BUDGET_SHORTHANDS if getattr(req, name) is not None}
    if req.budget is None and not shorthand:
        return None
    return {**(req.budget or {}), **shorthand}


class CancelRequest(_Request):
    """``POST /bookings/ID/cancel``."""

    reason: Text = Field("", description=_TEXT)


class OperatorRequest(_Request):
    """``POST /operators``: grant the operator role."""

    name: Name = Field(description=_NAME)


class EmptyRequest(_Request):
    """A request that takes no fields (``POST /fault/clear``)."""


def _comma_list(value: Any) -> Any:
    return value.split(",") if isinstance(value, str) and value else value or None


class BookingsQuery(_Request):
    """``GET /bookings?owner=NAME&states=booked,running`` (and the owner of ``GET /calendar.ics``)."""

    owner: Name | None = Field(None, description=_NAME)
    states: Annotated[list[Literal[STATES]] | None, BeforeValidator(_comma_list)] = Field(
        None, description=f"a comma-separated list of {', '.join(STATES)}"
    )


PATH_PARAMS = {"booking_id": ("booking id", f"a whole number from 1 to {MAX_ID}"), "job_id": ("job id", _NAME)}
"""A path parameter's name in a refusal and what it allows; FastAPI checks them by the constraints the
routes declare (``cellbook.cellapi``) and ``param_refusal`` words its error."""


# the reason codes the slot book uses for the same fields, so a client sees one vocabulary
_REASONS = {
    "budget": "bad_quantity",
    "picks": "bad_quantity",
    "epochs": "bad_quantity",
    "start": "bad_time",
    "end": "bad_time",
    "length_s": "bad_time",
}
_STRING = re.compile(r'"[^"\\]*(?:\\.[^"\\]*)*"|[\[\]{}]')  # a JSON string (skipped whole) or a bracket
_COLON = re.compile(r"\s*:")
_POSITION = re.compile(r"at line (\d+) column (\d+)")
R = TypeVar("R", bound=_Request)


def refuse(field: str | None, message: str, *, status: int = 400) -> CellServiceError:
    return CellServiceError(status, _REASONS.get(field or "", "bad_request"), message, field=field)


def _shown(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (int, float, str, bool, type(None))) else repr(value)
    return text if len(text) <= 60 else f"{text[:40]}... ({len(text)} characters)"


def _top_level_keys(text: str) -> list[tuple[int, str]]:
    """(offset, name) of each key of the body's object; refuses nesting past ``MAX_DEPTH`` naming the key."""
    depth, keys = 0, []
    for m in _STRING.finditer(text):
        token = m.group()
        if token[0] in "[{":
            depth += 1
            if depth > MAX_DEPTH:
                field = keys[-1][1] if keys else None
                raise refuse(field, f"{field or 'the body'}: the body nests deeper than {MAX_DEPTH} levels of JSON")
        elif token[0] in "]}":
            depth -= 1
        elif depth == 1 and _COLON.match(text, m.end()):
            try:
                keys.append((m.start(), str(json.loads(token))))
            except ValueError:
                keys.append((m.start(), token[1:-1]))
    return keys


def _field_at(text: str, keys: list[tuple[int, str]], detail: str) -> str | None:
    """The key whose value holds the position a JSON error names ("at line L column C"), if any."""
    m = _POSITION.search(detail)
    if m is None:
        return None
    line, column = int(m.group(1)), int(m.group(2))
    offset = sum(len(s) + 1 for s in text.split("\n")[: line - 1]) + column - 1
    before = [name for at, name in keys if at <= offset]
    return before[-1] if before else None


def parse_body(model: type[R], raw: bytes) -> R:
    """The request ``model`` from a JSON body (empty: no fields), or a 400 naming the field and what it allows."""
    try:
        text = raw.decode("utf-8") if raw.strip() else "{}"
    except UnicodeDecodeError as e:
        raise refuse(None, f"the body is not UTF-8 (byte {e.start}): send JSON text") from None
    keys = _top_level_keys(text)
    try:
        return model.model_validate_json(text)
    except ValidationError as e:
        raise _refusal(model, e, text=text, keys=keys) from None


def parse_query(model: type[R], values: dict[str, Any]) -> R:
    try:
        return model.model_validate(values)
    except ValidationError as e:
        raise _refusal(model, e, text="", keys=[]) from None


def _refusal(
    model: type[_Request], error: ValidationError, *, text: str, keys: list[tuple[int, str]]
) -> CellServiceError:
    errors = error.errors(include_url=False)
    # an unknown field first: it is most likely a misspelt one, which also makes the real one look missing
    err = next((e for e in errors if e["type"] == "extra_forbidden"), errors[0])
    loc = [str(p) for p in err["loc"]]
    if err["type"] == "json_invalid":
        field = _field_at(text, keys, err["msg"])
        return refuse(
            field, f"{field + ': ' if field else ''}the body is not valid JSON ({err['msg'].split(': ', 1)[-1]})"
        )
    if not loc:
        return refuse(None, f"the body must be a JSON object with the fields {sorted(model.model_fields)}")
    field = loc[0]
    where = field + "".join(f"[{p}]" if p.isdigit() else f".{p}" for p in loc[1:] if "[" not in p)
    if err["type"] == "extra_forbidden":
        return refuse(field, f"{field}: not a field of this request; allowed fields: {sorted(model.model_fields)}")
    allowed = model.model_fields[field].description
    if err["type"] == "missing":
        return refuse(field, f"{field}: required; allowed: {allowed}")
    msg = err["msg"].removeprefix("Value error, ")
    return refuse(field, f"{where}={_shown(err.get('input'))}: {msg}; allowed: {allowed}")


def check_user(value: str | None) -> str:
    """The user the ``X-Cell-User`` header names (stripped); 401 without one, 400 for one too long."""
    user = (value or "").strip()
    if not user:
        raise CellServiceError(401, "unauthenticated", f"say who you are in the {USER_FIELD} header (--user)")
    if len(user) > MAX_NAME:
        raise refuse(USER_FIELD, f"{USER_FIELD}={_shown(user)}: allowed: {_NAME}")
    return user


def param_refusal(errors: list[dict[str, Any]]) -> CellServiceError:
    """A 400 naming the path or query parameter that FastAPI's checks refused, and what it allows."""
    err = errors[0]
    name = str(err["loc"][-1])
    field, allowed = PATH_PARAMS.get(name, (name, None))
    msg = err["msg"].removeprefix("Value error, ")
    return refuse(field, f"{field} {_shown(err.get('input'))}: {msg}" + (f"; allowed: {allowed}" if allowed else ""))


def loopback_hosts(port: int, *, bound: str = "127.0.0.1") -> frozenset[str]:
    """The Host headers a service on loopback answers: the loopback names and the address it is ``bound``
    to (e.g. 127.0.0.2), each with its port, lower case."""
    names = ("127.0.0.1", "localhost", "[::1]", f"[{bound.lower()}]" if ":" in bound else bound.lower())
    return frozenset({f"{n}:{port}" for n in names} | (set(names) if port == 80 else set()))


def check_host(value: str | None, *, allowed: frozenset[str]) -> None:
    """Refuse (421) a request whose Host is another name: a page of another site that a DNS rebinding
    pointed at 127.0.0.1 sends its own name, so it cannot drive a service that trusts loopback."""
    if (value or "").strip().lower() not in allowed:
        raise refuse(
            "Host",
            f"Host {_shown(value or '')} is not this service's name; on loopback it answers only "
            f"{', '.join(sorted(allowed))}",
            status=421,
        )
