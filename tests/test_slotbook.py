"""The slot book on a real SQLite file: windows, bookings, roles, progress across slots, and concurrency.

Concurrency is tested with real threads and real processes booking on one file at the same moment.
"""

import subprocess
import sys
import textwrap
import threading
import time
from datetime import UTC, datetime, timedelta

import pytest
from cellbook.slotbook import BookingRefused, NotFound, PermissionDenied, SlotBook, SlotBookError

T0 = datetime(2030, 5, 6, 8, 0, tzinfo=UTC)
H = timedelta(hours=1)


class Clock:
    def __init__(self, t):
        self.t = t

    def __call__(self):
        return self.t


@pytest.fixture
def clock():
    return Clock(T0 - timedelta(days=1))


@pytest.fixture
def book(tmp_path, clock):
    b = SlotBook(tmp_path / "slots.sqlite", clock=clock)
    b.grant_operator("olga", by="olga")
    b.open_window(by="olga", start=T0, end=T0 + 8 * H, note="Tuesday")
    return b


def _book(b, who="ann", study="real_eval", start=T0, length=H, **kw):
    kw.setdefault("budget", {"picks": 100})
    return b.book(who=who, study=study, models=["teacher", "student"], start=start, length=length, **kw)


def test_book_and_refusals_name_their_reason(book):
    a = _book(book, start=T0 + H, length=2 * H)
    assert (
        a.state == "booked" and a.length == 2 * H and a.models == ("teacher", "student") and a.budget == {"picks": 100}
    )
    with pytest.raises(BookingRefused, match=rf"overlap: .*overlaps booking {a.id} of 'ann'") as info:
        _book(book, who="bob", start=T0 + 2 * H, length=2 * H)
    assert info.value.reason == "overlap"
    with pytest.raises(BookingRefused, match="outside_window: .*not inside an availability window") as info:
        _book(book, who="bob", start=T0 + 7 * H, length=2 * H)  # runs past the window's end
    assert info.value.reason == "outside_window"
    with pytest.raises(
        BookingRefused, match=r"bad_quantity: budget.picks=0: must be a whole number from 1 to 10000000"
    ):
        _book(book, who="bob", start=T0 + 4 * H, budget={"picks": 0})
    with pytest.raises(BookingRefused, match="bad_quantity: budget={}: give how much cell work the job is for"):
        _book(book, who="bob", start=T0 + 4 * H, budget={})
    with pytest.raises(BookingRefused, match=r"bad_quantity: budget=\['picks'\]: must be a mapping"):
        _book(book, who="bob", start=T0 + 4 * H, budget=["picks"])
    with pytest.raises(BookingRefused, match="bad_time: start=.*must be timezone-aware"):
        _book(book, who="bob", start=datetime(2030, 5, 6, 12, 0))
    with pytest.raises(BookingRefused, match=r"bad_time: the slot's length 0:00:00 must be positive"):
        _book(book, who="bob", start=T0 + 4 * H, length=timedelta(0))
    with pytest.raises(BookingRefused, match="bad_request: models"):
        book.book(who="bob", study="s", models=[], start=T0 + 4 * H, length=H, budget={"picks": 5})
    # adjoining slots are fine: [1h, 3h) and [3h, 4h) do not overlap
    b = _book(book, who="bob", start=T0 + 3 * H, length=H, budget={"epochs": 2})
    assert b.budget == {"epochs": 2} and b.progress == {}
    assert [x.id for x in book.bookings()] == [a.id, b.id]


def test_values_past_the_books_limits_are_refused_naming_the_field(book, tmp_path):
    """Called directly (not over HTTP), the book refuses what it cannot hold, never an OverflowError or an
    unbounded write: 10^30 picks, year 9999, a 10^30 booking id, a 10 MB note or reason."""
    size = sum(p.stat().st_size for p in tmp_path.glob("slots.sqlite*"))
    with pytest.raises(
        BookingRefused, match=r"bad_quantity: budget.picks=1000000000000000000000000000000: .* to 10000000"
    ):
        _book(book, start=T0 + H, budget={"picks": 10**30})
    with pytest.raises(BookingRefused, match=r"bad_time: start=9999-12-31T22:00:00\+00:00: must lie from 2000-01-01"):
        _book(book, start=datetime(9999, 12, 31, 22, tzinfo=UTC))
    with pytest.raises(BookingRefused, match=r"bad_time: end=9999-12-31T23:00:00\+00:00"):
        book.open_window(by="olga", start=T0, end=datetime(9999, 12, 31, 23, tzinfo=UTC))
    with pytest.raises(NotFound, match="no booking 1000000000000000000000000000000: booking ids are whole numbers"):
        book.cancel(10**30, by="olga")
    with pytest.raises(
        BookingRefused, match=r"bad_request: note='nnnn.*\(10000000 chars\): must be a text of at most 1000"
    ):
        _book(book, start=T0 + H, note="n" * 10_000_000)
    a = _book(book, start=T0 + H, note="n" * 1000)
    with pytest.raises(BookingRefused, match=r"bad_request: reason=.*at most 1000 characters"):
        book.cancel(a.id, by="ann", reason="r" * 10_000_000)
    with pytest.raises(BookingRefused, match=r"bad_request: note=.*at most 1000 characters"):
        book.open_window(by="olga", start=T0 + 9 * H, end=T0 + 10 * H, note="w" * 1001)
    with pytest.raises(BookingRefused, match=r"bad_request: models=.*a list of 1 to 16 model names"):
        book.book(
            who="ann", study="s", models=[f"m{i}" for i in range(17)], start=T0 + 3 * H, length=H, budget={"picks": 5}
        )
    assert sum(p.stat().st_size for p in tmp_path.glob("slots.sqlite*")) - size < 100_000


def test_windows_adjoin_and_only_operators_open_them(book):
    book.open_window(by="olga", start=T0 + 8 * H, end=T0 + 12 * H)
    spanning = _book(book, start=T0 + 7 * H, length=2 * H)  # across two adjoining windows
    assert spanning.end == T0 + 9 * H
    with pytest.raises(PermissionDenied, match="only an operator"):
        book.open_window(by="ann", start=T0 + 20 * H, end=T0 + 22 * H)
    book.open_window(by="olga", start=T0 + 14 * H, end=T0 + 16 * H)
    with pytest.raises(BookingRefused, match=r"outside_window: .*uncovered from 2030-05-06T20:00"):
        _book(book, who="bob", start=T0 + 11 * H, length=4 * H)  # the gap 12h..14h
    w = book.windows()[-1]
    slot = _book(book, who="bob", start=T0 + 14 * H, length=H)
    with pytest.raises(BookingRefused, match=f"window_in_use: .*booking {slot.id}"):
        book.close_window(w.id, by="olga")
    book.cancel(slot.id, by="bob")
    book.close_window(w.id, by="olga")
    assert len(book.windows()) == 2


def test_only_the_owner_or_an_operator_changes_or_cancels(book):
    a = _book(book, start=T0, length=H)
    with pytest.raises(PermissionDenied, match="belongs to 'ann'"):
        book.cancel(a.id, by="bob")
    with pytest.raises(PermissionDenied, match="belongs to 'ann'"):
        book.change(a.id, by="bob", start=T0 + 5 * H)
    moved = book.change(a.id, by="ann", start=T0 + 30 * timedelta(minutes=1))  # overlaps only itself: fine
    assert moved.start == T0 + timedelta(minutes=30) and moved.end == T0 + timedelta(minutes=90)
    assert book.get(a.id).budget == {"picks": 100}
    other = _book(book, who="bob", start=T0 + 3 * H)
    with pytest.raises(BookingRefused, match=f"overlap: .*booking {other.id}"):
        book.change(a.id, by="ann", start=T0 + 3 * H)
    cancelled = book.cancel(other.id, by="olga", reason="maintenance")  # operators may cancel anyone's
    assert cancelled.state == "cancelled"
    assert book.change(a.id, by="ann", start=T0 + 3 * H).start == T0 + 3 * H  # the freed time can be taken
    with pytest.raises(BookingRefused, match="already cancelled"):
        book.cancel(other.id, by="bob")
    with pytest.raises(NotFound):
        book.cancel(9999, by="olga")
    assert [e["what"] for e in book.events(booking_id=other.id)] == ["book", "cancel"]


def test_a_job_stops_at_its_slot_end_and_resumes_in_the_next_slot(book, clock):
    first = _book(book, start=T0, length=H, budget={"picks": 300})
    second = _book(book, start=T0 + 4 * H, length=H, budget={"picks": 300})
    bob = _book(book, who="bob", start=T0 + 2 * H, length=H)
    assert first.job_id == second.job_id != bob.job_id
    # before the slot: nothing active, and the job may not start
    clock.t = T0 - timedelta(minutes=10)
    assert book.active() is None
    with pytest.raises(BookingRefused, match="outside_slot"):
        book.start_run(first.id, by="ann")
    # inside it
    clock.t = T0 + timedelta(minutes=15)
    assert book.active().id == first.id
    assert book.time_left(first.id) == timedelta(minutes=45)
    with pytest.raises(PermissionDenied):
        book.start_run(first.id, by="bob")
    book.start_run(first.id, by="ann")
    book.record_progress(first.id, progress={"picks_done": 120})
    with pytest.raises(BookingRefused, match="progress.picks_done=100: must be a whole number >= the recorded 120"):
        book.record_progress(first.id, progress={"picks_done": 100})
    assert not book.should_stop(first.id)
    clock.t = T0 + timedelta(minutes=58)
    assert book.should_stop(first.id, margin=timedelta(minutes=5))  # wind down before the end
    ended = book.end_run(first.id, finished=False, progress={"picks_done": 140})
    assert ended.state == "interrupted" and ended.progress == {"picks_done": 140}
    job = book.job(first.job_id)
    assert (job.budget, job.progress, job.finished) == ({"picks": 300}, {"picks_done": 140}, False)
    # the next slot of the same owner+study continues the job
    clock.t = T0 + 4 * H
    assert book.active().id == second.id
    book.start_run(second.id, by="olga")  # the cell service, as an operator
    book.end_run(second.id, finished=True, progress={"picks_done": 160, "epochs_done": 9})
    job = book.job(first.job_id)
    assert job.finished and job.progress == {"picks_done": 300, "epochs_done": 9}
    assert job.booking_ids == (first.id, second.id)
    # a new booking after the job is done starts a new job
    third = _book(book, start=T0 + 6 * H, length=H)
    assert third.job_id != first.job_id


def test_finishing_a_job_releases_its_later_slots_and_a_dead_runner_expires(book, clock):
    a = _book(book, start=T0, length=H, budget={"epochs": 10})
    b = _book(book, start=T0 + 2 * H, length=H, budget={"epochs": 10})
    c = _book(book, start=T0 + 4 * H, length=H, budget={"epochs": 10})
    clock.t = T0 + timedelta(minutes=5)
    book.start_run(a.id, by="ann")
    clock.t = T0 + timedelta(minutes=70)  # the runner died and never ended its slot
    assert book.expire() == [a.id] and book.get(a.id).state == "interrupted"
    clock.t = T0 + 2 * H + timedelta(minutes=1)
    book.start_run(b.id, by="ann")
    book.end_run(b.id, finished=True, progress={"epochs_done": 10})
    assert book.get(c.id).state == "cancelled"  # no longer needed: the cell is free for others
    assert _book(book, who="bob", start=T0 + 4 * H).state == "booked"


def test_a_schema_1_book_opens_with_its_picks_and_epochs_as_budget_and_progress(tmp_path):
    """A book written before budgets were the step's own (picks/epochs columns) is migrated on open: each
    booking keeps its id, slot, state and job, its picks/epochs become its budget and its counts its progress."""
    import sqlite3

    path = tmp_path / "old.sqlite"
    conn = sqlite3.connect(path)
    conn.executescript("""
        CREATE TABLE bookings (
            id INTEGER PRIMARY KEY, owner TEXT NOT NULL, study TEXT NOT NULL, models TEXT NOT NULL,
            picks INTEGER, epochs INTEGER, start_us INTEGER NOT NULL, end_us INTEGER NOT NULL,
            state TEXT NOT NULL, job_id TEXT NOT NULL, picks_done INTEGER NOT NULL DEFAULT 0,
            epochs_done INTEGER NOT NULL DEFAULT 0, note TEXT NOT NULL DEFAULT '', created_us INTEGER NOT NULL,
            updated_us INTEGER NOT NULL, CHECK (end_us > start_us));
        CREATE INDEX bookings_time ON bookings (start_us, end_us);
        CREATE INDEX bookings_job ON bookings (job_id);
        PRAGMA user_version=1;""")
    us = int((T0 - datetime(1970, 1, 1, tzinfo=UTC)) / timedelta(microseconds=1))
    hour = 3600 * 10**6
    conn.executemany(
        "INSERT INTO bookings VALUES (?, 'ann', 'real_eval', '[\"t\", \"s\"]', ?, ?, ?, ?, ?, 'job-1', ?, ?, "
        "'old', ?, ?)",
        [
            (3, 300, None, us, us + hour, "interrupted", 140, 2, us, us),
            (5, 300, 20, us + 2 * hour, us + 3 * hour, "booked", 0, 0, us, us),
        ],
    )
    conn.commit()
    conn.close()
    book = SlotBook(path, clock=Clock(T0 - H))
    first, second = book.bookings()
    assert (first.id, first.state, first.job_id, first.note) == (3, "interrupted", "job-1", "old")
    assert first.budget == {"picks": 300} and first.progress == {"picks_done": 140, "epochs_done": 2}
    assert second.budget == {"picks": 300, "epochs": 20} and second.progress == {"picks_done": 0, "epochs_done": 0}
    assert book.job("job-1").progress == {"picks_done": 140, "epochs_done": 2}
    assert SlotBook(path).get(3).budget == {"picks": 300}  # migrated once: a second open finds schema 2
    with sqlite3.connect(path) as conn:
        assert conn.execute("PRAGMA user_version").fetchone()[0] == 2
        assert "picks" not in {r[1] for r in conn.execute("PRAGMA table_info(bookings)")}


def test_corrupt_file_is_refused(tmp_path):
    bad = tmp_path / "slots.sqlite"
    bad.write_bytes(b"this is not a database" * 100)
    with pytest.raises(SlotBookError, match="not a usable slot book"):
        SlotBook(bad)


def test_the_first_operator_grants_itself(tmp_path):
    b = SlotBook(tmp_path / "s.sqlite")
    with pytest.raises(PermissionDenied, match="first one must grant itself"):
        b.grant_operator("mallory", by="eve")
    b.grant_operator("olga", by="olga")
    with pytest.raises(PermissionDenied):
        b.grant_operator("eve", by="eve")
    b.grant_operator("pat", by="olga")
    assert b.is_operator("pat") and not b.is_operator("eve")


def test_two_threads_booking_at_once_get_non_overlapping_slots(book):
    barrier = threading.Barrier(2)
    results = {}

    def worker(name, start):
        other = SlotBook(book.path, clock=book._clock)  # each user has its own handle on the file
        barrier.wait()
        try:
            results[name] = _book(other, who=name, start=start, length=2 * H)
        except BookingRefused as exc:
            results[name] = exc

    threads = [
        threading.Thread(target=worker, args=("ann", T0 + H)),
        threading.Thread(target=worker, args=("bob", T0 + 2 * H)),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    won = [r for r in results.values() if not isinstance(r, Exception)]
    lost = [r for r in results.values() if isinstance(r, Exception)]
    assert len(won) == 1 and len(lost) == 1 and lost[0].reason == "overlap"
    assert [b.owner for b in book.bookings()] == [won[0].owner]


_CHILD = textwrap.dedent("""
    import random, sys, time
    from datetime import datetime, timedelta, timezone
    from cellbook.slotbook import BookingRefused, SlotBook
    path, who, go_at = sys.argv[1], sys.argv[2], float(sys.argv[3])
    t0 = datetime(2030, 5, 6, 8, 0, tzinfo=timezone.utc)
    book = SlotBook(path, clock=lambda: t0 - timedelta(days=1))
    rng = random.Random(who)
    while time.time() < go_at:
        time.sleep(0.001)
    won = lost = 0
    for i in range(25):
        start = t0 + timedelta(minutes=15 * rng.randrange(0, 28)) if i else t0  # everyone first tries the same slot
        try:
            length = timedelta(minutes=15 * rng.randint(1, 4))
            book.book(who=who, study="s", models=["m"], start=start, length=length, budget={"picks": 10})
            won += 1
        except BookingRefused as exc:
            assert exc.reason == "overlap", exc
            lost += 1
    print(won, lost)
""")


def test_processes_booking_at_once_get_non_overlapping_slots(book, tmp_path):
    script = tmp_path / "child.py"
    script.write_text(_CHILD)
    go_at = time.time() + 1.5  # after every child has started and opened the book
    procs = [
        subprocess.Popen(
            [sys.executable, str(script), str(book.path), who, str(go_at)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for who in ("ann", "bob", "cyd")
    ]
    outs = [p.communicate(timeout=60) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1] for o in outs]
    counts = [tuple(map(int, o[0].split())) for o in outs]
    print("\nprocess (won, refused):", counts)
    assert all(won + lost == 25 for won, lost in counts)
    slots = sorted((b.start, b.end, b.owner) for b in book.bookings(states=["booked"]))
    assert sum(w for w, _ in counts) == len(slots) >= 3
    assert sum(1 for s in slots if s[0] == T0) == 1  # the slot all three wanted went to exactly one
    for (s1, e1, _), (s2, e2, _) in zip(slots, slots[1:]):
        assert e1 <= s2, f"overlap: {s1}..{e1} and {s2}..{e2}"
