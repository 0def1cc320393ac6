"""The slot book: a durable schedule of real-cell time in one SQLite file on the cell's host.

Operators open availability windows (``cellbook.slotwindows``); users book slots inside them (who,
study, models, the job's budget, start, length). Slots never overlap. A job runs only inside its slot:
the book answers which booking is active now and how long it has left, records per-booking progress
and state (booked -> running -> interrupted | done, or cancelled; ``cellbook.slotruns``), and gives
every booking a job id that spans the bookings of one owner and study, so a job stopped at the end of
one slot resumes in its owner's next slot. Budget and progress are the step's own counts, opaque here
(``cellbook.slots``). The storage and its concurrency: ``cellbook.slotstore``.

Identity: ``who`` / ``by`` are user names as the caller authenticated them (the cell service passes the
requesting user); the book enforces roles: only an operator opens or closes windows and grants the
operator role, and only a booking's owner or an operator may change or cancel it.
"""

from __future__ import annotations

import json
import sqlite3
import uuid
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime, timedelta

from cellbook.slotruns import SlotRuns
from cellbook.slots import (
    HOLDING,
    STATES,
    Booking,
    BookingRefused,
    JobProgress,
    NotFound,
    PermissionDenied,
    SlotBookError,
    Window,
    check_budget,
    check_models,
    check_name,
    check_text,
    fmt_us,
    from_us,
    to_us,
)
from cellbook.slotstore import SCHEMA_VERSION
from cellbook.slotwindows import SlotWindows

__all__ = [
    "SCHEMA_VERSION",
    "STATES",
    "HOLDING",
    "Booking",
    "BookingRefused",
    "JobProgress",
    "NotFound",
    "PermissionDenied",
    "SlotBook",
    "SlotBookError",
    "Window",
]


class SlotBook(SlotRuns, SlotWindows):
    """The schedule: operators, windows, bookings and the runs in them, with the rules of who may do what."""

    def _check_slot(self, conn: sqlite3.Connection, s: int, e: int, *, exclude: int | None = None) -> None:
        length = timedelta(microseconds=e - s)
        if e <= s:
            raise BookingRefused("bad_time", f"the slot's length {length} must be positive")
        if length < self.min_length or length > self.max_length:
            raise BookingRefused(
                "bad_time", f"the slot's length {length} must lie in [{self.min_length}, {self.max_length}]"
            )
        now = self._now_us()
        if s < now - 60_000_000:
            raise BookingRefused("bad_time", f"the slot starts at {fmt_us(s)}, in the past (now {fmt_us(now)})")
        gap = self._coverage_gap(conn, s, e)
        if gap is not None:
            raise BookingRefused(
                "outside_window",
                f"the slot {fmt_us(s)}..{fmt_us(e)} is not inside an availability window "
                f"(uncovered from {fmt_us(gap)}); see the open windows",
            )
        q = ",".join("?" * len(HOLDING))
        clash = conn.execute(
            f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us < ? AND end_us > ? AND id != ? "
            "ORDER BY start_us LIMIT 1",
            (*HOLDING, e, s, -1 if exclude is None else exclude),
        ).fetchone()
        if clash is not None:
            raise BookingRefused(
                "overlap",
                f"the slot {fmt_us(s)}..{fmt_us(e)} overlaps booking {clash['id']} of "
                f"{clash['owner']!r} ({fmt_us(clash['start_us'])}..{fmt_us(clash['end_us'])})",
            )

    def book(
        self,
        *,
        who: str,
        study: str,
        models: Sequence[str],
        start: datetime,
        length: timedelta,
        budget: Mapping[str, int],
        job_id: str | None = None,
        new_job: bool = False,
        note: str = "",
    ) -> Booking:
        """Book ``[start, start + length)``; refused (with the reason) on overlap, outside windows, or bad input.

        The booking joins the owner's unfinished job for ``study`` (or ``job_id`` when given), so its
        progress adds to the slots before it; ``new_job=True`` starts a fresh job instead.
        """
        who, study, note = check_name(who, "who"), check_name(study, "study"), check_text(note, "note")
        models = check_models(models)
        if job_id is not None:
            job_id = check_name(job_id, "job_id")
        budget = check_budget(budget)
        if not isinstance(length, timedelta):
            raise BookingRefused("bad_time", f"length={length!r}: must be a timedelta")
        s = to_us(start, "start")
        e = s + length // timedelta(microseconds=1)
        with self._tx() as conn:
            self._check_slot(conn, s, e)
            job = self._job_for(conn, who, study, job_id=job_id, new_job=new_job)
            now = self._now_us()
            cur = conn.execute(
                "INSERT INTO bookings (owner, study, models, budget, start_us, end_us, state, job_id, note, "
                "created_us, updated_us) VALUES (?, ?, ?, ?, ?, ?, 'booked', ?, ?, ?, ?)",
                (who, study, json.dumps(models), json.dumps(budget), s, e, job, note, now, now),
            )
            self._log(conn, now, who, "book", booking_id=cur.lastrowid, detail=f"{fmt_us(s)}..{fmt_us(e)} job {job}")
            return self._booking(self._get(conn, cur.lastrowid))

    def _job_for(self, conn: sqlite3.Connection, who: str, study: str, *, job_id: str | None, new_job: bool) -> str:
        if job_id is not None:
            rows = conn.execute("SELECT owner, study, state FROM bookings WHERE job_id = ?", (job_id,)).fetchall()
            if not rows:
                raise NotFound(f"no job {job_id!r}")
            if rows[0]["owner"] != who or rows[0]["study"] != study:
                raise PermissionDenied(f"job {job_id!r} belongs to {rows[0]['owner']!r} for study {rows[0]['study']!r}")
            if any(r["state"] == "done" for r in rows):
                raise BookingRefused("job_done", f"job {job_id!r} is finished; book without job_id to start a new one")
            return job_id
        if not new_job:
            q = ",".join("?" * len(HOLDING))
            row = conn.execute(
                f"SELECT job_id FROM bookings b WHERE owner = ? AND study = ? AND state IN ({q}) AND NOT EXISTS "
                "(SELECT 1 FROM bookings d WHERE d.job_id = b.job_id AND d.state = 'done') "
                "ORDER BY created_us DESC LIMIT 1",
                (who, study, *HOLDING),
            ).fetchone()
            if row is not None:
                return row["job_id"]
        return "job-" + uuid.uuid4().hex[:12]

    def change(
        self,
        booking_id: int,
        *,
        by: str,
        start: datetime | None = None,
        length: timedelta | None = None,
        budget: Mapping[str, int] | None = None,
        models: Sequence[str] | None = None,
    ) -> Booking:
        """Move, resize or retarget a booking that has not started (its owner or an operator)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            self._may_manage(conn, row, by, "change")
            if row["state"] != "booked":
                raise BookingRefused(
                    "bad_state", f"booking {booking_id} is {row['state']}; only a booked slot can be changed"
                )
            s = to_us(start, "start") if start is not None else row["start_us"]
            if length is not None and not isinstance(length, timedelta):
                raise BookingRefused("bad_time", f"length={length!r}: must be a timedelta")
            e = s + (length // timedelta(microseconds=1) if length is not None else row["end_us"] - row["start_us"])
            self._check_slot(conn, s, e, exclude=booking_id)
            new_budget = json.dumps(check_budget(budget)) if budget is not None else row["budget"]
            new_models = row["models"]
            if models is not None:
                new_models = json.dumps(check_models(models))
            now = self._now_us()
            conn.execute(
                "UPDATE bookings SET start_us = ?, end_us = ?, budget = ?, models = ?, updated_us = ? WHERE id = ?",
                (s, e, new_budget, new_models, now, booking_id),
            )
            self._log(conn, now, by, "change", booking_id=booking_id, detail=f"{fmt_us(s)}..{fmt_us(e)}")
            return self._booking(self._get(conn, booking_id))

    def cancel(self, booking_id: int, *, by: str, reason: str = "") -> Booking:
        """Cancel a booked or running slot (its owner or an operator); a running job sees ``should_stop``."""
        reason = check_text(reason, "reason")
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            self._may_manage(conn, row, by, "cancel")
            if row["state"] not in ("booked", "running", "interrupted"):
                raise BookingRefused("bad_state", f"booking {booking_id} is already {row['state']}")
            now = self._now_us()
            conn.execute("UPDATE bookings SET state = 'cancelled', updated_us = ? WHERE id = ?", (now, booking_id))
            self._log(conn, now, by, "cancel", booking_id=booking_id, detail=reason)
            return self._booking(self._get(conn, booking_id))

    # ------------------------------------------------------------------------------ queries

    def get(self, booking_id: int) -> Booking:
        conn = self._connect()
        try:
            return self._booking(self._get(conn, booking_id))
        finally:
            conn.close()

    def bookings(
        self,
        *,
        owner: str | None = None,
        study: str | None = None,
        states: Iterable[str] | None = None,
        start: datetime | None = None,
        end: datetime | None = None,
    ) -> list[Booking]:
        """Bookings in time order, filtered by owner, study, states and the span they touch."""
        where, args = (
            ["start_us < ?", "end_us > ?"],
            [to_us(end, "end") if end else 2**62, to_us(start, "start") if start else -(2**62)],
        )
        if owner is not None:
            where.append("owner = ?")
            args.append(owner)
        if study is not None:
            where.append("study = ?")
            args.append(study)
        if states is not None:
            states = list(states)
            bad = [s for s in states if s not in STATES]
            if bad:
                raise BookingRefused("bad_request", f"states {bad}: allowed {list(STATES)}")
            where.append(f"state IN ({','.join('?' * len(states))})")
            args.extend(states)
        conn = self._connect()
        try:
            rows = conn.execute(
                f"SELECT * FROM bookings WHERE {' AND '.join(where)} ORDER BY start_us", args
            ).fetchall()
        finally:
            conn.close()
        return [self._booking(r) for r in rows]

    def active(self, now: datetime | None = None) -> Booking | None:
        """The booking whose slot contains ``now`` and that may run (booked, running or interrupted), if any."""
        t = self._now_us(now)
        q = ",".join("?" * len(HOLDING))
        conn = self._connect()
        try:
            row = conn.execute(
                f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us <= ? AND end_us > ?", (*HOLDING, t, t)
            ).fetchone()
        finally:
            conn.close()
        return self._booking(row) if row is not None else None

    def time_left(self, booking_id: int, now: datetime | None = None) -> timedelta:
        """Time until the booking's slot ends (zero once it has; the whole slot if it has not begun)."""
        b = self.get(booking_id)
        t = from_us(self._now_us(now))
        return max(b.end - max(t, b.start), timedelta(0))

    def should_stop(self, booking_id: int, now: datetime | None = None, *, margin: timedelta = timedelta(0)) -> bool:
        """True when a running job must wind down: its slot ends within ``margin``, or it was cancelled."""
        b = self.get(booking_id)
        t = from_us(self._now_us(now))
        return b.state != "running" or t + margin >= b.end

    def job(self, job_id: str) -> JobProgress:
        """A job's budget (from its latest booking) and progress (each entry summed over its bookings)."""
        conn = self._connect()
        try:
            rows = conn.execute("SELECT * FROM bookings WHERE job_id = ? ORDER BY start_us", (job_id,)).fetchall()
        finally:
            conn.close()
        if not rows:
            raise NotFound(f"no job {job_id!r}")
        latest = max(rows, key=lambda r: r["created_us"])
        progress: dict[str, int] = {}
        for r in rows:
            for key, count in json.loads(r["progress"]).items():
                progress[key] = progress.get(key, 0) + count
        return JobProgress(
            job_id=job_id,
            owner=latest["owner"],
            study=latest["study"],
            budget=json.loads(latest["budget"]),
            progress=progress,
            booking_ids=tuple(r["id"] for r in rows),
            finished=any(r["state"] == "done" for r in rows),
        )
