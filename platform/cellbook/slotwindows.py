"""The slot book's operators and availability windows: who may open the cell, and when it is open.

Only an operator opens or closes windows and grants the operator role (the first operator of a new book
grants itself). Windows may overlap or adjoin; a slot must lie inside their union (``_coverage_gap``).
"""

from __future__ import annotations

import sqlite3
from datetime import datetime

from cellbook.slots import (
    HOLDING,
    BookingRefused,
    NotFound,
    PermissionDenied,
    Window,
    check_name,
    check_text,
    fmt_us,
    from_us,
    to_us,
)
from cellbook.slotstore import SlotStore


class SlotWindows(SlotStore):
    """Operators and windows over the store; ``SlotBook`` adds the bookings in them."""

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
            conn.execute(
                "INSERT OR IGNORE INTO operators (name, granted_by, granted_us) VALUES (?, ?, ?)", (name, by, now)
            )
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
            cur = conn.execute(
                "INSERT INTO windows (start_us, end_us, opened_by, note, created_us) VALUES (?, ?, ?, ?, ?)",
                (s, e, by, note, now),
            )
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
            for b in conn.execute(
                f"SELECT * FROM bookings WHERE state IN ({q}) AND start_us < ? AND end_us > ? AND end_us > ?",
                (*HOLDING, row["end_us"], row["start_us"], self._now_us()),
            ).fetchall():
                gap = self._coverage_gap(conn, max(b["start_us"], self._now_us()), b["end_us"])
                if gap is not None:
                    raise BookingRefused(
                        "window_in_use",
                        f"window {window_id} is needed by booking {b['id']} of "
                        f"{b['owner']!r} ({fmt_us(b['start_us'])}..{fmt_us(b['end_us'])}); cancel or move it first",
                    )
            self._log(conn, self._now_us(), by, "close_window", window_id=window_id)

    def windows(self, *, start: datetime | None = None, end: datetime | None = None) -> list[Window]:
        s = to_us(start, "start") if start else -(2**62)
        e = to_us(end, "end") if end else 2**62
        conn = self._connect()
        try:
            rows = conn.execute(
                "SELECT * FROM windows WHERE start_us < ? AND end_us > ? ORDER BY start_us", (e, s)
            ).fetchall()
        finally:
            conn.close()
        return [
            Window(
                id=r["id"],
                start=from_us(r["start_us"]),
                end=from_us(r["end_us"]),
                opened_by=r["opened_by"],
                note=r["note"],
            )
            for r in rows
        ]

    @staticmethod
    def _coverage_gap(conn: sqlite3.Connection, s: int, e: int) -> int | None:
        """First instant of [s, e) that no window covers, or None (windows may overlap or adjoin)."""
        cursor = s
        for w in conn.execute(
            "SELECT start_us, end_us FROM windows WHERE start_us < ? AND end_us > ? ORDER BY start_us", (e, s)
        ):
            if w["start_us"] > cursor:
                return cursor
            cursor = max(cursor, w["end_us"])
            if cursor >= e:
                return None
        return cursor if cursor < e else None
