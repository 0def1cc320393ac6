"""A booking while its job runs: started inside its slot, its progress recorded, ended done or interrupted.

Progress is the step's own mapping of counts (``cellbook.slots``): each entry of a slot's progress only
grows, and a job's progress is their sum over its bookings (``SlotBook.job``).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from datetime import datetime
from typing import Any

from cellbook.slots import Booking, BookingRefused, check_progress, fmt_us, from_us
from cellbook.slotstore import SlotStore


class SlotRuns(SlotStore):
    """The running side of the book: what the cell service's job runner calls."""

    def start_run(self, booking_id: int, *, by: str, now: datetime | None = None) -> Booking:
        """Mark the booking running; only inside its slot, by its owner or an operator (the cell service)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            self._may_manage(conn, row, by, "run")
            t = self._now_us(now)
            if not row["start_us"] <= t < row["end_us"]:
                raise BookingRefused(
                    "outside_slot",
                    f"booking {booking_id} runs only in {fmt_us(row['start_us'])}.."
                    f"{fmt_us(row['end_us'])}; now is {fmt_us(t)}",
                )
            if row["state"] not in ("booked", "interrupted"):
                raise BookingRefused("bad_state", f"booking {booking_id} is {row['state']}; it cannot start")
            if any(
                r["state"] == "done"
                for r in conn.execute("SELECT state FROM bookings WHERE job_id = ?", (row["job_id"],))
            ):
                raise BookingRefused("job_done", f"job {row['job_id']} of booking {booking_id} is already finished")
            conn.execute("UPDATE bookings SET state = 'running', updated_us = ? WHERE id = ?", (t, booking_id))
            self._log(conn, t, by, "start_run", booking_id=booking_id)
            return self._booking(self._get(conn, booking_id))

    def record_progress(self, booking_id: int, *, progress: Mapping[str, int]) -> Booking:
        """Record what this slot has done so far (counts for this booking, each never decreasing)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            if row["state"] != "running":
                raise BookingRefused(
                    "bad_state", f"booking {booking_id} is {row['state']}; progress is recorded while running"
                )
            done = check_progress(progress, json.loads(row["progress"]))
            conn.execute(
                "UPDATE bookings SET progress = ?, updated_us = ? WHERE id = ?",
                (json.dumps(done), self._now_us(), booking_id),
            )
            return self._booking(self._get(conn, booking_id))

    def end_run(
        self, booking_id: int, *, finished: bool, progress: Mapping[str, int] | None = None, now: datetime | None = None
    ) -> Booking:
        """End a running slot: ``done`` if the job finished (its later bookings are released), else
        ``interrupted``; a slot cancelled while it ran stays ``cancelled`` (its progress still counts)."""
        with self._tx() as conn:
            row = self._get(conn, booking_id)
            if row["state"] not in ("running", "cancelled"):
                raise BookingRefused(
                    "bad_state", f"booking {booking_id} is {row['state']}; only a running slot can end"
                )
            done = check_progress(progress or {}, json.loads(row["progress"]))
            t = self._now_us(now)
            # a cancelled slot keeps its state; its progress still counts towards the job
            state = row["state"] if row["state"] == "cancelled" else ("done" if finished else "interrupted")
            conn.execute(
                "UPDATE bookings SET state = ?, progress = ?, updated_us = ? WHERE id = ?",
                (state, json.dumps(done), t, booking_id),
            )
            self._log(conn, t, row["owner"], "end_run", booking_id=booking_id, detail=state)
            if state == "done":
                for later in conn.execute(
                    "SELECT id FROM bookings WHERE job_id = ? AND state = 'booked' AND id != ?",
                    (row["job_id"], booking_id),
                ).fetchall():
                    conn.execute(
                        "UPDATE bookings SET state = 'cancelled', updated_us = ? WHERE id = ?", (t, later["id"])
                    )
                    self._log(
                        conn, t, row["owner"], "cancel", booking_id=later["id"], detail=f"job {row['job_id']} done"
                    )
            return self._booking(self._get(conn, booking_id))

    def expire(self, now: datetime | None = None) -> list[int]:
        """Mark running bookings whose slot has ended as interrupted (a runner that died cannot do it itself)."""
        with self._tx() as conn:
            t = self._now_us(now)
            ids = [
                r["id"] for r in conn.execute("SELECT id FROM bookings WHERE state = 'running' AND end_us <= ?", (t,))
            ]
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
        return [
            {
                "at": from_us(r["at_us"]),
                "who": r["who"],
                "what": r["what"],
                "booking_id": r["booking_id"],
                "window_id": r["window_id"],
                "detail": r["detail"],
            }
            for r in rows
        ]
