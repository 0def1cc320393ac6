"""The cell's calendar page in a real headless Chromium against a real cell service on loopback: a booking
made on the page is what ``ablations cell list`` lists and the reverse; refusals show the service's reason
and field and leave the book as it was; the iCalendar feed holds one event per booking at its times."""

from __future__ import annotations

import http.client
import subprocess
import sys
import urllib.parse
from datetime import UTC, datetime
from pathlib import Path

import pytest
from cellbook.cellclient import CellClient, CellServiceError

from tests.cdp import Browser, Page
from tests.test_cli_cell import cell  # noqa: F401 - the same real service (operator olga) for this module

ABLATIONS = Path(sys.executable).with_name("ablations")
READY = "document.body.dataset.state === 'ready' && Number(document.body.dataset.loads)"
"""The number of the load the page shows once it is ready (each load asked for is numbered; only the
latest renders), else 0; compared with the page's count of loads asked for (``requested``) before an action."""
SAID = "Number(document.getElementById('message').dataset.said || 0)"
AFTER_SAID = "Number(document.getElementById('message').dataset.saidAt)"


@pytest.fixture(scope="module")
def browser():
    with Browser() as b:
        yield b


def requested(page: Page) -> int:
    return page.evaluate("requested")


def signed_in(browser: Browser, url: str, user: str) -> Page:
    """The page as ``user`` sees it once it has read the calendar."""
    page = browser.open(url + "/calendar")
    page.wait_for(READY, what="the page's first load")
    before = requested(page)
    page.fill("user", user)
    page.click("#sign-in")
    page.wait_for(f"{READY} > {before}", what=f"the calendar as {user}")
    return page


def reloaded(page: Page) -> None:
    before = requested(page)
    page.click("#refresh")
    page.wait_for(f"{READY} > {before}", what="the calendar to reload")


def acted(page: Page, selector: str, *, what: str) -> str:
    """Click a button that asks the service to act, wait for its message and the calendar loaded after it."""
    said = page.evaluate(SAID)
    page.click(selector)
    page.wait_for(f"{SAID} > {said}", what=f"the answer to {what}")
    page.wait_for(f"{READY} > {AFTER_SAID}", what=f"the calendar after {what}")
    return page.text("#message")


def book_on_page(page: Page, *, models: str, start: str, hours: str, picks: str = "5") -> dict:
    """Fill the booking form and submit it; the message the page then shows, with its status and field."""
    for field, value in (("models", models), ("start", start), ("length", hours), ("picks", picks)):
        page.fill(field, value)
    acted(page, "#book", what="the booking")
    return page.evaluate(
        "(() => { const m = document.getElementById('message'); "
        "return {kind: m.dataset.kind, status: m.dataset.status, field: m.dataset.field, "
        "text: m.textContent}; })()"
    )


def rows(page: Page) -> dict[int, dict]:
    """The bookings the page shows: id -> owner, state, and whether it offers a cancel button."""
    found = page.evaluate(
        "[...document.querySelectorAll('tr[data-booking-id]')].map(tr => ({id: "
        "Number(tr.dataset.bookingId), owner: tr.dataset.owner, state: tr.dataset.state, "
        "cancel: !!tr.querySelector('button[data-cancel]'), text: tr.textContent}))"
    )
    return {r["id"]: r for r in found}


def cli(url: str, user: str, *args: str, env: dict[str, str]) -> subprocess.CompletedProcess:
    return subprocess.run(
        [str(ABLATIONS), "cell", *args, "--url", url, "--user", user],
        capture_output=True,
        text=True,
        env={**env, "COLUMNS": "250"},
        timeout=120,
    )


def test_the_page_books_and_cancels_and_agrees_with_the_cli(cell, browser, subprocess_env):
    url, runs = cell
    olga = signed_in(browser, url, "olga")
    assert "operator" in olga.text("#me") and olga.evaluate("!document.getElementById('operator').hidden")
    # the first load asked who she is; signing in answers it, so the page no longer asks
    assert olga.text("#message") == "signed in as olga (operator)"
    olga.fill("win-start", "2031-03-03T08:00")
    olga.fill("win-end", "2031-03-03T18:00")
    assert acted(olga, "#open-window", what="opening a window").endswith(" opened")
    assert [
        (w["start"], w["end"]) for w in CellClient(url, user="olga").windows() if w["start"].startswith("2031-03-03")
    ] == [("2031-03-03T08:00:00+00:00", "2031-03-03T18:00:00+00:00")]

    ben = signed_in(browser, url, "ben")
    assert ben.evaluate("document.getElementById('operator').hidden")  # no operator's view for a user
    shown = book_on_page(
        ben,
        models=f"teacher={runs['teacher']} student={runs['student']}",
        start="2031-03-03T09:00",
        hours="2",
        picks="40",
    )
    assert shown["kind"] == "ok" and "booked" in shown["text"], shown
    mine = CellClient(url, user="ben").bookings(owner="ben")
    assert [(b["start"], b["end"], b["budget"], b["state"]) for b in mine] == [
        ("2031-03-03T09:00:00+00:00", "2031-03-03T11:00:00+00:00", {"picks": 40}, "booked")
    ]
    listed = cli(url, "ben", "list", "--mine", env=subprocess_env)
    line = next(ln for ln in listed.stdout.splitlines() if f"│ {mine[0]['id']} " in ln)
    assert listed.returncode == 0 and "ben" in line and "2031-03-03T09:00:00" in line and "booked" in line

    made = cli(
        url,
        "carl",
        "book",
        "real_eval",
        "--models",
        runs["teacher"],
        "--start",
        "2031-03-03T13:00+00:00",
        "--length",
        "1h",
        "--picks",
        "5",
        env=subprocess_env,
    )
    assert made.returncode == 0, made.stderr
    carls = CellClient(url, user="carl").bookings(owner="carl")[0]["id"]
    reloaded(ben)
    seen = rows(ben)
    assert (
        seen[carls]["owner"] == "carl"
        and seen[carls]["state"] == "booked"
        and seen[carls]["text"].endswith("booked-picks 5")
    )
    assert seen[mine[0]["id"]]["cancel"] and not seen[carls]["cancel"]  # ben may cancel his own only
    reloaded(olga)
    assert rows(olga)[carls]["cancel"]  # an operator may cancel any

    ben.click(f"button[data-cancel='{mine[0]['id']}']")  # the first click only asks again
    assert CellClient(url, user="ben").bookings(owner="ben")[0]["state"] == "booked"
    cancelled = acted(ben, f"button[data-cancel='{mine[0]['id']}']", what="the cancel")
    assert cancelled == f"booking {mine[0]['id']} cancelled"
    assert CellClient(url, user="ben").bookings(owner="ben")[0]["state"] == "cancelled"
    assert mine[0]["id"] not in rows(ben)  # cancelled bookings are hidden unless asked for
    listed = cli(url, "ben", "list", "--mine", env=subprocess_env)
    assert "cancelled" in next(ln for ln in listed.stdout.splitlines() if f"│ {mine[0]['id']} " in ln)


def test_refusals_on_the_page_name_the_reason_and_field_and_leave_the_book_as_it_was(cell, browser):
    url, runs = cell
    CellClient(url, user="olga").open_window(
        start=datetime(2031, 4, 4, 8, tzinfo=UTC), end=datetime(2031, 4, 4, 12, tzinfo=UTC)
    )
    dana = CellClient(url, user="dana")
    dana.book(
        study="real_eval", models=[runs["teacher"]], start=datetime(2031, 4, 4, 9, tzinfo=UTC), length_s=3600, picks=5
    )
    before = CellClient(url, user="olga").bookings()
    eve = signed_in(browser, url, "eve")
    cases = [  # what the page sends -> the status, reason and field the page shows
        (dict(start="2031-04-04T09:30", hours="1"), "409", "overlap", "start"),
        (dict(start="2031-04-04T11:30", hours="2"), "409", "outside_window", "start"),
        (dict(start="2031-04-04T10:00", hours="0"), "400", "bad_time", "length_s"),
        (dict(start="", hours="1"), "400", "bad_time", "start"),
        (dict(start="2031-04-04T10:00", hours="1", picks="2.5"), "400", "bad_quantity", "picks"),
        (dict(start="2031-04-04T10:00", hours="1", picks=""), "409", "bad_quantity", None),  # neither picks nor epochs
    ]
    for sent, status, reason, field in cases:
        shown = book_on_page(eve, models=runs["teacher"], **sent)
        assert (shown["kind"], shown["status"], shown["field"]) == ("error", status, field or ""), (sent, shown)
        assert f"HTTP {status} {reason}" + (f" (field {field}): " if field else ": ") in shown["text"], shown
    shown = book_on_page(eve, models="no-such-run", start="2031-04-04T10:00", hours="1")
    assert (shown["status"], shown["field"]) == ("409", "models") and "unknown_model" in shown["text"]
    assert CellClient(url, user="olga").bookings() == before
    with pytest.raises(CellServiceError) as refused:  # the API says the same to any client
        dana.book(
            study="real_eval",
            models=[runs["teacher"]],
            start=datetime(2031, 4, 4, 9, 30, tzinfo=UTC),
            length_s=600,
            picks=5,
        )
    assert (refused.value.status, refused.value.reason, refused.value.field) == (409, "overlap", "start")


def _events(feed: str) -> list[dict[str, str]]:
    """VEVENTs of an RFC 5545 text: lines end in CRLF and fold with CRLF + a space; NAME[;params]:VALUE."""
    assert feed.startswith("BEGIN:VCALENDAR\r\n") and feed.endswith("END:VCALENDAR\r\n")
    lines = feed.replace("\r\n ", "").split("\r\n")[:-1]
    assert all(len(ln.encode()) <= 75 for ln in feed.split("\r\n")), "a content line longer than 75 octets"
    events, current = [], None
    for line in lines:
        name, _, value = line.partition(":")
        if line == "BEGIN:VEVENT":
            current = {}
        elif line == "END:VEVENT":
            events.append(current)
            current = None
        elif current is not None:
            current[name.split(";")[0]] = value
    return events


def _get(url: str, path: str, headers: dict[str, str]) -> tuple[int, dict[str, str], str]:
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    conn.request("GET", path, headers=headers)
    resp = conn.getresponse()
    out = resp.status, {k.lower(): v for k, v in resp.getheaders()}, resp.read().decode()
    conn.close()
    return out


def test_the_ical_feed_has_one_event_per_booking_at_its_times(cell):
    url, runs = cell
    CellClient(url, user="olga").open_window(
        start=datetime(2031, 5, 5, 8, tzinfo=UTC), end=datetime(2031, 5, 5, 18, tzinfo=UTC)
    )
    fay = CellClient(url, user="fay")
    note = "calibrated; bin, refilled \\ twice\n" + "long " * 40  # escaped and folded, then read back whole
    made = [
        fay.book(
            study="real_eval",
            models=[runs["teacher"]],
            start=datetime(2031, 5, 5, h, tzinfo=UTC),
            length_s=1800 * (i + 1),
            picks=10,
            note=note,
        )
        for i, h in enumerate((9, 11, 14))
    ]
    fay.cancel(made[1]["id"])
    CellClient(url, user="gus").book(
        study="real_eval", models=[runs["teacher"]], length_s=600, picks=3, start=datetime(2031, 5, 5, 16, tzinfo=UTC)
    )
    status, headers, feed = _get(url, "/calendar.ics", {"X-Cell-User": "fay"})  # owner: the caller
    assert status == 200 and headers["content-type"].startswith("text/calendar")
    events = _events(feed)
    assert [(e["DTSTART"], e["DTEND"]) for e in events] == [
        ("20310505T090000Z", "20310505T093000Z"),
        ("20310505T140000Z", "20310505T153000Z"),
    ]
    assert len({e["UID"] for e in events}) == 2 and all(e["SUMMARY"].startswith("real_eval") for e in events)
    assert "calibrated\\; bin\\, refilled \\\\ twice\\n" + "long " * 40 in events[0]["DESCRIPTION"]
    _, _, gus = _get(url, "/calendar.ics?owner=gus", {"X-Cell-User": "fay"})
    assert [e["DTSTART"] for e in _events(gus)] == ["20310505T160000Z"]
    status, _, body = _get(url, "/calendar.ics?owner=fay", {})
    assert status == 401 and "X-Cell-User" in body  # the feed needs an identity like every request
    status, _, body = _get(url, "/calendar.ics?owner=" + "x" * 300, {"X-Cell-User": "fay"})
    assert status == 400 and '"field": "owner"' in body


def test_the_page_needs_no_identity_but_keeps_the_hosts_and_frames_out(cell):
    url, _ = cell
    status, headers, page = _get(url, "/calendar", {})
    assert status == 200 and headers["content-type"].startswith("text/html") and 'src="/calendar.js"' in page
    assert "frame-ancestors 'none'" in headers["content-security-policy"] and headers["x-frame-options"] == "DENY"
    status, headers, script = _get(url, "/calendar.js", {})
    assert status == 200 and headers["content-type"].startswith("text/javascript") and "X-Cell-User" in script
    assert "innerHTML" not in script  # other users' names and notes go in as text only
    status, _, body = _get(url, "/calendar", {"Host": "rebound.example:80"})
    assert status == 421 and '"field": "Host"' in body
    status, _, body = _get(url, "/bookings", {})
    assert status == 401  # the data behind the page still needs who you are
