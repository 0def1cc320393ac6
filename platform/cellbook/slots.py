"""What the slot book holds and how it refuses: availability windows, bookings, jobs across bookings,
the errors it raises, and the checks of times, names, budgets and progress that every entry point shares.

A job's budget (how much cell work it wants in all) and a slot's progress are the step's own: mappings
of names the step chooses to whole numbers (e.g. ``{"picks": 400}`` and ``{"picks_done": 12}``). The book
stores, sums and shows them and gives no name a meaning."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

STATES = ("booked", "running", "interrupted", "done", "cancelled")
HOLDING = ("booked", "running", "interrupted")  # states whose time is taken
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)

# Limits of what the book stores, shared by every entry point (the HTTP requests check the same ones):
# each bounds the book's size or keeps a value inside what SQLite's integers and datetime can hold.
MAX_NAME = 200
"""Characters of a user, study, model or job name."""
MAX_TEXT = 1000
"""Characters of a free text (a window's or booking's note, a cancellation's reason)."""
MAX_MODELS = 16
"""Models one booking may name."""
MAX_QUANTITY = 10_000_000
"""The largest amount of a budget's entry (the paper's evaluation is 25 000 picks per model)."""
MAX_BUDGET_KEYS = 16
"""Entries of one budget or one slot's progress."""
TIME_MIN = datetime(2000, 1, 1, tzinfo=UTC)
TIME_MAX = datetime(2200, 1, 1, tzinfo=UTC)
"""Times the book accepts: far from datetime's limits, so a slot's end (start + length) always exists."""
MAX_ID = 2**63 - 1
"""The largest row id SQLite holds."""


class SlotBookError(Exception):
    """Base of the slot book's errors."""


class BookingRefused(SlotBookError):
    """A request cannot be honoured; ``reason`` is a short code, ``str()`` says why in words."""

    def __init__(self, reason: str, message: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {message}")


class PermissionDenied(SlotBookError):
    """The caller is neither the booking's owner nor an operator (or not an operator where one is needed)."""


class NotFound(SlotBookError):
    """No booking, window or job with that id."""


@dataclass(frozen=True)
class Window:
    """A span of time in which the cell is open for bookings."""

    id: int
    start: datetime
    end: datetime
    opened_by: str
    note: str


@dataclass(frozen=True)
class Booking:
    """One slot of cell time and what it is for."""

    id: int
    owner: str
    study: str
    models: tuple[str, ...]
    budget: Mapping[str, int]
    """What the job wants in all, in its step's units (e.g. ``{"picks": 400}``)."""
    start: datetime
    end: datetime
    state: str
    job_id: str
    progress: Mapping[str, int]
    """What this booking's slot has done, as the step reported it (e.g. ``{"picks_done": 12}``)."""
    note: str
    created: datetime
    updated: datetime

    @property
    def length(self) -> timedelta:
        return self.end - self.start


@dataclass(frozen=True)
class JobProgress:
    """A job across its bookings: what it wants and what all its slots have done so far."""

    job_id: str
    owner: str
    study: str
    budget: Mapping[str, int]
    """The budget of the job's latest booking."""
    progress: Mapping[str, int]
    """Each entry of its slots' progress, summed over the job's bookings."""
    booking_ids: tuple[int, ...]
    finished: bool
    """True once a booking of the job ended with the job done."""


def shown_counts(counts: Mapping[str, int]) -> str:
    """A budget or progress for people: ``picks 400, epochs 2`` (``-`` for none)."""
    return ", ".join(f"{name} {count}" for name, count in counts.items()) or "-"


def to_us(value: datetime, field: str) -> int:
    if not isinstance(value, datetime):
        raise BookingRefused("bad_time", f"{field}={value!r}: must be a datetime")
    if value.tzinfo is None or value.utcoffset() is None:
        raise BookingRefused("bad_time", f"{field}={value.isoformat()}: must be timezone-aware (e.g. UTC)")
    if not TIME_MIN <= value < TIME_MAX:
        raise BookingRefused(
            "bad_time", f"{field}={value.isoformat()}: must lie from {TIME_MIN.date()} to {TIME_MAX.date()} (UTC)"
        )
    return (value - _EPOCH) // timedelta(microseconds=1)


def from_us(us: int) -> datetime:
    return _EPOCH + timedelta(microseconds=us)


def fmt_us(us: int) -> str:
    return from_us(us).isoformat(timespec="minutes")


def _shown(value: Any) -> str:
    """``value`` for a message: its repr, cut short (a refused 10 MB note is not echoed back)."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:40]}... ({len(value) if isinstance(value, str) else len(text)} chars)"


def check_name(value: Any, field: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > MAX_NAME:
        raise BookingRefused(
            "bad_request", f"{field}={_shown(value)}: must be a non-empty name of at most {MAX_NAME} characters"
        )
    return value.strip()


def check_text(value: Any, field: str) -> str:
    if not isinstance(value, str) or len(value) > MAX_TEXT:
        raise BookingRefused("bad_request", f"{field}={_shown(value)}: must be a text of at most {MAX_TEXT} characters")
    return value


def check_models(value: Any, field: str = "models") -> list[str]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not 1 <= len(value) <= MAX_MODELS:
        raise BookingRefused("bad_request", f"{field}={_shown(value)}: must be a list of 1 to {MAX_MODELS} model names")
    return [check_name(m, f"{field}[{i}]") for i, m in enumerate(value)]


def check_quantity(value: Any, field: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not 1 <= value <= MAX_QUANTITY:
        raise BookingRefused(
            "bad_quantity", f"{field}={_shown(value)}: must be a whole number from 1 to {MAX_QUANTITY}"
        )
    return value


def _check_counts(value: Any, field: str) -> Mapping[str, Any]:
    if not isinstance(value, Mapping) or len(value) > MAX_BUDGET_KEYS:
        raise BookingRefused(
            "bad_quantity",
            f"{field}={_shown(value)}: must be a mapping of at most {MAX_BUDGET_KEYS} names to whole numbers",
        )
    for key in value:
        check_name(key, f"{field} key")
    return value


def check_budget(value: Any, field: str = "budget") -> dict[str, int]:
    """A job's budget: 1 to ``MAX_BUDGET_KEYS`` names, each with a whole number from 1 to ``MAX_QUANTITY``."""
    if not _check_counts(value, field):
        raise BookingRefused(
            "bad_quantity",
            f'{field}={{}}: give how much cell work the job is for, in its step\'s units (e.g. {{"picks": 400}})',
        )
    return {key.strip(): check_quantity(amount, f"{field}.{key}") for key, amount in value.items()}


def check_progress(value: Any, recorded: Mapping[str, int], field: str = "progress") -> dict[str, int]:
    """``recorded`` updated by ``value``: whole numbers, none below what was recorded before."""
    out = dict(recorded)
    for key, count in _check_counts(value, field).items():
        before = recorded.get(key, 0)
        if not isinstance(count, int) or isinstance(count, bool) or not before <= count <= MAX_ID:
            raise BookingRefused(
                "bad_quantity", f"{field}.{key}={_shown(count)}: must be a whole number >= the recorded {before}"
            )
        out[key] = count
    if len(out) > MAX_BUDGET_KEYS:
        raise BookingRefused("bad_quantity", f"{field}: at most {MAX_BUDGET_KEYS} names in all (has {sorted(out)})")
    return out
