"""The cell service's calendar page, its API page and iCalendar feed: what a user of the shared robot sees
besides the CLI.

``GET /`` and ``GET /calendar`` answer the page (``static/calendar.html``) and ``GET /calendar.js`` its
script; ``GET /docs`` the API's page (``static/docs.html``, drawn by ``docs.js`` from ``/openapi.json``,
with no script from elsewhere, so the CSP below holds for it too). They need no identity (a browser
cannot send one when it opens a page), and hold no data: the script asks the JSON API for windows,
bookings and status with the user and token typed into the page, as ``X-Cell-User`` and
``Authorization`` headers, so the page has exactly the CLI's rights and the service's checks. A page of
another site cannot do the same: custom headers need a CORS preflight, which the service never grants,
and the Host check on loopback stops DNS rebinding.

``GET /calendar.ics?owner=NAME`` (identity as any request; owner defaults to the caller) is an RFC 5545
calendar of that user's bookings, one ``VEVENT`` per booking that is not cancelled, times in UTC.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from datetime import UTC, datetime
from pathlib import Path

from starlette.responses import Response

from cellbook.slots import Booking, shown_counts

STATIC = Path(__file__).with_name("static")
_PAGES = {
    "/": ("calendar.html", "text/html; charset=utf-8"),
    "/calendar": ("calendar.html", "text/html; charset=utf-8"),
    "/calendar.js": ("calendar.js", "text/javascript; charset=utf-8"),
    "/docs": ("docs.html", "text/html; charset=utf-8"),
    "/docs.js": ("docs.js", "text/javascript; charset=utf-8"),
}
PAGES = tuple(_PAGES)
"""The paths of the static pages and scripts."""
# the page runs only its own script and talks only to this service; no other site may frame it (its
# buttons book and cancel, so a framing page could trick a click)
_PAGE_HEADERS = (
    (
        "Content-Security-Policy",
        "default-src 'none'; script-src 'self'; connect-src 'self'; "
        "style-src 'self' 'unsafe-inline'; img-src 'self' data:; frame-ancestors 'none'",
    ),
    ("X-Content-Type-Options", "nosniff"),
    ("X-Frame-Options", "DENY"),
    ("Referrer-Policy", "no-referrer"),
    ("Cache-Control", "no-cache"),
)
_SAFE = re.compile(r"[^A-Za-z0-9_.-]")  # a user name in a header: no quote, newline or other byte to escape
FEED_STATES = ("booked", "running", "interrupted", "done")
"""States a feed lists: every booking still meant or already run; a cancelled slot leaves the calendar."""


def static_page(path: str) -> Response:
    """The page or script at ``path``, one of ``PAGES``."""
    name, content_type = _PAGES[path]
    return Response((STATIC / name).read_bytes(), media_type=content_type, headers=dict(_PAGE_HEADERS))


def _escape(text: str) -> str:
    """A TEXT value (RFC 5545 3.3.11): backslash, semicolon, comma and newline escaped."""
    return (
        text.replace("\\", "\\\\")
        .replace(";", "\\;")
        .replace(",", "\\,")
        .replace("\r\n", "\\n")
        .replace("\n", "\\n")
        .replace("\r", "\\n")
    )


def _fold(line: str) -> str:
    """One content line folded at 75 octets (RFC 5545 3.1), never inside a UTF-8 character."""
    out, current = [], ""
    for ch in line:
        limit = 75 if not out else 74  # a continuation line starts with one space
        if len((current + ch).encode()) > limit:
            out.append(current)
            current = ""
        current += ch
    out.append(current)
    return "\r\n ".join(out)


def _utc(value: datetime) -> str:
    return value.astimezone(UTC).strftime("%Y%m%dT%H%M%SZ")


def ical_feed(bookings: Iterable[Booking], *, owner: str, service: str) -> Response:
    """The calendar of ``owner``'s ``bookings``; ``service`` (host:port) makes each event's UID unique to
    this cell, so two cells' booking 7 stay two events in one calendar app."""
    lines = [
        "BEGIN:VCALENDAR",
        "VERSION:2.0",
        "PRODID:-//grasping-student//ablations cell//EN",
        "CALSCALE:GREGORIAN",
        f"X-WR-CALNAME:{_escape(f'robot cell: {owner}')}",
    ]
    for b in bookings:
        description = (
            f"booking {b.id}, {b.state}; budget {shown_counts(b.budget)}; done {shown_counts(b.progress)}; "
            f"job {b.job_id}; "
            f"models {' '.join(b.models)}" + (f"; {b.note}" if b.note else "")
        )
        lines += [
            "BEGIN:VEVENT",
            f"UID:booking-{b.id}@{_escape(service)}",
            f"DTSTAMP:{_utc(b.updated)}",
            f"DTSTART:{_utc(b.start)}",
            f"DTEND:{_utc(b.end)}",
            f"SUMMARY:{_escape(f'{b.study} on the robot cell ({b.state})')}",
            f"DESCRIPTION:{_escape(description)}",
            "STATUS:CONFIRMED",
            "END:VEVENT",
        ]
    lines.append("END:VCALENDAR")
    text = "".join(_fold(line) + "\r\n" for line in lines)
    return Response(
        text.encode(),
        media_type="text/calendar; charset=utf-8",
        headers={
            "Content-Disposition": f'inline; filename="cell-{_SAFE.sub("_", owner)}.ics"',
            "Cache-Control": "no-store",
        },
    )
