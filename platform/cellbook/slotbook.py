"""The slot book: a durable schedule of real-cell time in one SQLite file on the cell's host.

Operators open availability windows; users book slots inside them (who, study, models, picks and/or
epochs, start, length). Slots never overlap. A job runs only inside its slot: the book answers which
booking is active now and how long it has left, records per-booking progress (picks and epochs done)
and state (booked -> running -> interrupted | done, or cancelled), and gives every booking a job id
that spans the bookings of one owner and study, so a job stopped at the end of one slot resumes in its
owner's next slot. The storage and its concurrency: ``cellbook.slotstore``.

Identity: ``who`` / ``by`` are user names as the caller authenticated them (the cell service passes the
requesting user); the book enforces roles: only an operator opens or closes windows and grants the
operator role, and only a booking's owner or an operator may change or cancel it.
"""

from __future__ import annotations

import json
import sqlite3
import uuid
from collections.abc import Iterable, Sequence
from datetime import datetime, timedelta
from typing import Any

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
    check_models,
    check_name,
    check_quantity,
    check_text,
    fmt_us,
    from_us,
    to_us,
)
from cellbook.slotstore import SCHEMA_VERSION, SlotStore

__all__ = ["SCHEMA_VERSION", "STATES", "HOLDING", "Booking", "BookingRefused", "JobProgress", "NotFound",
           "PermissionDenied", "SlotBook", "SlotBookError", "Window"]


class SlotBook(SlotStore):
    """The schedule: operators, windows, bookings and the runs in them, with the rules of who may do what."""

    # ------------------------------------------------------------------------------ operators

    def grant_operator(self, name: str, *, by: str) -> None:
        """Make ``name`` an operator. The first operator of a new book grants itself (``by == name``)."""
        name, by = check_name(name, "name"), check_name(by, "by")
        with self._tx() as conn:
            has_any = conn.execute("SELECT 1 FROM operators LIMIT 1").fetchone() is not None
            if has_any:
                self._require_operator(conn, by, "grant the operator role")
            elif by != name:
                raise PermissionDenied(f"the book has no operator yet: the first one must grant itself (by={name!r})")
            now = self._now_us()
            conn.execute("INSERT OR IGNORE INTO operators (name, granted_by, granted_us) VALUES (?, ?, ?)", (name, by, now))
            self._log(conn, now, by, "grant_operator", detail=name)

    def revoke_operator(self, name: str, *, by: str) -> None:
        with self._tx() as conn:
            self._require_operator(conn, by, "revoke the operator role")
            if conn.execute("SELECT COUNT(*) FROM operators").fetchone()[0] == 1 and self._is_operator(conn, name):
                raise BookingRefused("last_operator", f"{name!r} is the last operator; grant another one first")
            conn.execute("DELETE FROM operators WHERE name = ?", (name,))
            self._log(conn, self._now_us(), by, "revoke_operator", detail=name)

    def operators(self) -> list[str]:
        conn = self._connect()
        try:
            return [r["name"] for r in conn.execute("SELECT name FROM operators ORDER BY granted_us, name")]
        finally:
            conn.close()

    def is_operator(self, name: str) -> bool:
        conn = self._connect()
        try:
            return self._is_operator(conn, name)
        finally:
            conn.close()

    # ------------------------------------------------------------------------------ windows

    def open_window(self, *, by: str, start: datetime, end: datetime, note: str = "") -> Window:
        """Open the cell for bookings from ``start`` to ``end`` (operators only)."""
        by, note = check_name(by, "by"), check_text(note, "note")
        s, e = to_us(start, "start"), to_us(end, "end")
        if e <= s:
            raise BookingRefused("bad_time", f"window end {fmt_us(e)} is not after its start {fmt_us(s)}")
        with self._tx() as conn:
            self._require_operator(conn, by, "open an availability window")
            now = self._now_us()
            if e <= now:
                raise BookingRefused("bad_time", f"window end {fmt_us(e)} is in the past")
            cur = conn.execute("INSERT INTO windows (start_us, end_us, opened_by, note, created_us) VALUES (?, ?, ?, ?, ?)",
                               (s, e, by, note, now))
            self._log(conn, now, by, "open_window", window_id=cur.lastrowid, detail=f"{fmt_us(s)}..{fmt_us(e)}")
            return Window(id=cur.lastrowid, start=from_us(s), end=from_us(e), opened_by=by, note=note)

    def close_window(self, window_id: int, *, by: str) -> None:
        """Withdraw a window; refused while a booking still needs it (cancel or move that booking first)."""
        with self._tx() as conn:
            self._require_operator(conn, by, "close an availability window")
            row = conn.execute("SELECT * FROM windows WHERE id = ?", (window_id,)).fetchone()
            if row is None:
                raise NotFound(f"no window {window_id}")
            conn.execute("DELETE FROM windows WHERE id = ?", (window_id,))
            q = ",".join("?" * len(HOLDING))
            for b in conn.execute(f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us < ? AND end_us > ? AND end_us > ?",
                                  (*HOLDING, row["end_us"], row["start_us"], self._now_us())).fetchall():
                gap = self._coverage_gap(conn, max(b["start_us"], self._now_us()), b["end_us"])
                if gap is not None:
                    raise BookingRefused("window_in_use", f"window {window_id} is needed by booking {b['id']} of "
                                         f"{b['owner']!r} ({fmt_us(b['start_us'])}..{fmt_us(b['end_us'])}); cancel or move it first")
            self._log(conn, self._now_us(), by, "close_window", window_id=window_id)

    def windows(self, *, start: datetime | None = None, end: datetime | None = None) -> list[Window]:
        s = to_us(start, "start") if start else -(2**62)
        e = to_us(end, "end") if end else 2**62
        conn = self._connect()
        try:
            rows = conn.execute("SELECT * FROM windows WHERE start_us < ? AND end_us > ? ORDER BY start_us", (e, s)).fetchall()
        finally:
            conn.close()
        return [Window(id=r["id"], start=from_us(r["start_us"]), end=from_us(r["end_us"]), opened_by=r["opened_by"], note=r["note"])
                for r in rows]

    @staticmethod
    def _coverage_gap(conn: sqlite3.Connection, s: int, e: int) -> int | None:
        """First instant of [s, e) that no window covers, or None (windows may overlap or adjoin)."""
        cursor = s
        for w in conn.execute("SELECT start_us, end_us FROM windows WHERE start_us < ? AND end_us > ? ORDER BY start_us",
                              (e, s)):
            if w["start_us"] > cursor:
                return cursor
            cursor = max(cursor, w["end_us"])
            if cursor >= e:
                return None
        return cursor if cursor < e else None

    # ------------------------------------------------------------------------------ booking

    def _check_slot(self, conn: sqlite3.Connection, s: int, e: int, *, exclude: int | None = None) -> None:
        length = timedelta(microseconds=e - s)
        if e <= s:
            raise BookingRefused("bad_time", f"the slot's length {length} must be positive")
        if length < self.min_length or length > self.max_length:
            raise BookingRefused("bad_time", f"the slot's length {length} must lie in [{self.min_length}, {self.max_length}]")
        now = self._now_us()
        if s < now - 60_000_000:
            raise BookingRefused("bad_time", f"the slot starts at {fmt_us(s)}, in the past (now {fmt_us(now)})")
        gap = self._coverage_gap(conn, s, e)
        if gap is not None:
            raise BookingRefused("outside_window", f"the slot {fmt_us(s)}..{fmt_us(e)} is not inside an availability window "
                                 f"(uncovered from {fmt_us(gap)}); see the open windows")
        q = ",".join("?" * len(HOLDING))
        clash = conn.execute(f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us < ? AND end_us > ? AND id != ? "
                             "ORDER BY start_us LIMIT 1", (*HOLDING, e, s, -1 if exclude is None else exclude)).fetchone()
        if clash is not None:
            raise BookingRefused("overlap", f"the slot {fmt_us(s)}..{fmt_us(e)} overlaps booking {clash['id']} of "
                                 f"{clash['owner']!r} ({fmt_us(clash['start_us'])}..{fmt_us(clash['end_us'])})")

    def book(
        self,
        *,
        who: str,
        study: str,
        models: Sequence[str],
        start: datetime,
        length: timedelta,
        picks: int | None = None,
        epochs: int | None = None,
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
        picks, epochs = check_quantity(picks, "picks"), check_quantity(epochs, "epochs")
        if picks is None and epochs is None:
            raise BookingRefused("bad_quantity", "give picks or epochs (or both): how much cell work the slot is for")
        if not isinstance(length, timedelta):
            raise BookingRefused("bad_time", f"length={length!r}: must be a timedelta")
        s = to_us(start, "start")
        e = s + length // timedelta(microseconds=1)
        with self._tx() as conn:
            self._check_slot(conn, s, e)
            job = self._job_for(conn, who, study, job_id=job_id, new_job=new_job)
            now = self._now_us()
            cur = conn.execute(
                "INSERT INTO bookings (owner, study, models, picks, epochs, start_us, end_us, state, job_id, note, created_us, "
                "updated_us) VALUES (?, ?, ?, ?, ?, ?, ?, 'booked', ?, ?, ?, ?)",
                (who, study, json.dumps(models), picks, epochs, s, e, job, note, now, now))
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
                "(SELECT 1 FROM bookings d WHERE d.job_id = b.job_id AND d.state = 'done') ORDER BY created_us DESC LIMIT 1",
                (who, study, *HOLDING)).fetchone()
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
        picks: int | None = None,
        epochs: int | None = None,
        models: Sequence[str] | None = None,
    ) -> Booking:
        """Move, resize or retarget a booking that has not started (its owner or an operator)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            self._may_manage(conn, row, by, "change")
            if row["state"] != "booked":
                raise BookingRefused("bad_state", f"booking {booking_id} is {row['state']}; only a booked slot can be changed")
            s = to_us(start, "start") if start is not None else row["start_us"]
            if length is not None and not isinstance(length, timedelta):
                raise BookingRefused("bad_time", f"length={length!r}: must be a timedelta")
            e = s + (length // timedelta(microseconds=1) if length is not None else row["end_us"] - row["start_us"])
            self._check_slot(conn, s, e, exclude=booking_id)
            new_picks = check_quantity(picks, "picks") if picks is not None else row["picks"]
            new_epochs = check_quantity(epochs, "epochs") if epochs is not None else row["epochs"]
            new_models = row["models"]
            if models is not None:
                new_models = json.dumps(check_models(models))
            now = self._now_us()
            conn.execute("UPDATE bookings SET start_us = ?, end_us = ?, picks = ?, epochs = ?, models = ?, updated_us = ? "
                         "WHERE id = ?", (s, e, new_picks, new_epochs, new_models, now, booking_id))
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
        where, args = ["start_us < ?", "end_us > ?"], [to_us(end, "end") if end else 2**62, to_us(start, "start") if start else -(2**62)]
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
            rows = conn.execute(f"SELECT * FROM bookings WHERE {' AND '.join(where)} ORDER BY start_us", args).fetchall()
        finally:
            conn.close()
        return [self._booking(r) for r in rows]

    def active(self, now: datetime | None = None) -> Booking | None:
        """The booking whose slot contains ``now`` and that may run (booked, running or interrupted), if any."""
        t = self._now_us(now)
        q = ",".join("?" * len(HOLDING))
        conn = self._connect()
        try:
            row = conn.execute(f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us <= ? AND end_us > ?",
                               (*HOLDING, t, t)).fetchone()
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
        """A job's target (from its latest booking) and progress (summed over its bookings)."""
        conn = self._connect()
        try:
            rows = conn.execute("SELECT * FROM bookings WHERE job_id = ? ORDER BY start_us", (job_id,)).fetchall()
        finally:
            conn.close()
        if not rows:
            raise NotFound(f"no job {job_id!r}")
        latest = max(rows, key=lambda r: r["created_us"])
        return JobProgress(job_id=job_id, owner=latest["owner"], study=latest["study"], picks_target=latest["picks"],
                           epochs_target=latest["epochs"], picks_done=sum(r["picks_done"] for r in rows),
                           epochs_done=sum(r["epochs_done"] for r in rows), booking_ids=tuple(r["id"] for r in rows),
                           finished=any(r["state"] == "done" for r in rows))

    # ------------------------------------------------------------------------------ running

    def start_run(self, booking_id: int, *, by: str, now: datetime | None = None) -> Booking:
        """Mark the booking running; only inside its slot, by its owner or an operator (the cell service)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            self._may_manage(conn, row, by, "run")
            t = self._now_us(now)
            if not row["start_us"] <= t < row["end_us"]:
                raise BookingRefused("outside_slot", f"booking {booking_id} runs only in {fmt_us(row['start_us'])}.."
                                     f"{fmt_us(row['end_us'])}; now is {fmt_us(t)}")
            if row["state"] not in ("booked", "interrupted"):
                raise BookingRefused("bad_state", f"booking {booking_id} is {row['state']}; it cannot start")
            if any(r["state"] == "done" for r in conn.execute("SELECT state FROM bookings WHERE job_id = ?", (row["job_id"],))):
                raise BookingRefused("job_done", f"job {row['job_id']} of booking {booking_id} is already finished")
            conn.execute("UPDATE bookings SET state = 'running', updated_us = ? WHERE id = ?", (t, booking_id))
            self._log(conn, t, by, "start_run", booking_id=booking_id)
            return self._booking(self._get(conn, booking_id))

    def record_progress(self, booking_id: int, *, picks_done: int | None = None, epochs_done: int | None = None) -> Booking:
        """Record what this slot has done so far (absolute counts for this booking, never decreasing)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            if row["state"] != "running":
                raise BookingRefused("bad_state", f"booking {booking_id} is {row['state']}; progress is recorded while running")
            p, ep = self._progress(row, picks_done, epochs_done)
            conn.execute("UPDATE bookings SET picks_done = ?, epochs_done = ?, updated_us = ? WHERE id = ?",
                         (p, ep, self._now_us(), booking_id))
            return self._booking(self._get(conn, booking_id))

    @staticmethod
    def _progress(row: sqlite3.Row, picks_done: int | None, epochs_done: int | None) -> tuple[int, int]:
        out = []
        for field, value in (("picks_done", picks_done), ("epochs_done", epochs_done)):
            if value is None:
                out.append(row[field])
                continue
            if not isinstance(value, int) or isinstance(value, bool) or value < row[field]:
                raise BookingRefused("bad_quantity", f"{field}={value!r}: must be a whole number >= the recorded {row[field]}")
            out.append(value)
        return out[0], out[1]

    def end_run(
        self,
        booking_id: int,
        *,
        finished: bool,
        picks_done: int | None = None,
        epochs_done: int | None = None,
        now: datetime | None = None,
    ) -> Booking:
        """End a running slot: ``done`` if the job finished (its later bookings are released), else ``interrupted``."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            if row["state"] not in ("running", "cancelled"):
                raise BookingRefused("bad_state", f"booking {booking_id} is {row['state']}; only a running slot can end")
            p, ep = self._progress(row, picks_done, epochs_done)
            t = self._now_us(now)
            # a cancelled slot keeps its state; its progress still counts towards the job
            state = row["state"] if row["state"] == "cancelled" else ("done" if finished else "interrupted")
            conn.execute("UPDATE bookings SET state = ?, picks_done = ?, epochs_done = ?, updated_us = ? WHERE id = ?",
                         (state, p, ep, t, booking_id))
            self._log(conn, t, row["owner"], "end_run", booking_id=booking_id, detail=state)
            if state == "done":
                for later in conn.execute("SELECT id FROM bookings WHERE job_id = ? AND state = 'booked' AND id != ?",
                                          (row["job_id"], booking_id)).fetchall():
                    conn.execute("UPDATE bookings SET state = 'cancelled', updated_us = ? WHERE id = ?", (t, later["id"]))
                    self._log(conn, t, row["owner"], "cancel", booking_id=later["id"], detail=f"job {row['job_id']} done")
            return self._booking(self._get(conn, booking_id))

    def expire(self, now: datetime | None = None) -> list[int]:
        """Mark running bookings whose slot has ended as interrupted (a runner that died cannot do it itself)."""
        with self._tx() as conn:
            t = self._now_us(now)
            ids = [r["id"] for r in conn.execute("SELECT id FROM bookings WHERE state = 'running' AND end_us <= ?", (t,))]
            for i in ids:
                conn.execute("UPDATE bookings SET state = 'interrupted', updated_us = ? WHERE id = ?", (t, i))
                self._log(conn, t, "slotbook", "expire", booking_id=i)
            return ids

    def events(self, *, booking_id: int | None = None) -> list[dict[str, Any]]:
        """The audit log: who did what, when."""
        conn = self._connect()
        try:
            sql, args = "SELECT * FROM events", ()
            if booking_id is not None:
                sql, args = sql + " WHERE booking_id = ?", (booking_id,)
            rows = conn.execute(sql + " ORDER BY id", args).fetchall()
        finally:
            conn.close()
        return [{"at": from_us(r["at_us"]), "who": r["who"], "what": r["what"], "booking_id": r["booking_id"],
                 "window_id": r["window_id"], "detail": r["detail"]} for r in rows]
