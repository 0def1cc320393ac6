"""The slot book's storage: one SQLite file, its schema, and one write transaction per call.

Concurrency: every call opens its own connection and does its reads and writes inside one
``BEGIN IMMEDIATE`` transaction (the database's single write lock, taken up front), in WAL mode so that
readers never block. Two users booking at once, from threads or processes, are serialised by SQLite:
the second sees the first's slot and is refused. Times are timezone-aware datetimes, stored as integer
microseconds since the epoch (UTC), so ordering and overlap are integer comparisons.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime, timedelta, timezone
from pathlib import Path

from cellbook.slots import MAX_ID, Booking, NotFound, PermissionDenied, SlotBookError, from_us, to_us

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS operators (
    name TEXT PRIMARY KEY, granted_by TEXT NOT NULL, granted_us INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS windows (
    id INTEGER PRIMARY KEY, start_us INTEGER NOT NULL, end_us INTEGER NOT NULL, opened_by TEXT NOT NULL,
    note TEXT NOT NULL DEFAULT '', created_us INTEGER NOT NULL, CHECK (end_us > start_us));
CREATE TABLE IF NOT EXISTS bookings (
    id INTEGER PRIMARY KEY, owner TEXT NOT NULL, study TEXT NOT NULL, models TEXT NOT NULL,
    picks INTEGER, epochs INTEGER, start_us INTEGER NOT NULL, end_us INTEGER NOT NULL,
    state TEXT NOT NULL, job_id TEXT NOT NULL, picks_done INTEGER NOT NULL DEFAULT 0,
    epochs_done INTEGER NOT NULL DEFAULT 0, note TEXT NOT NULL DEFAULT '', created_us INTEGER NOT NULL,
    updated_us INTEGER NOT NULL, CHECK (end_us > start_us));
CREATE INDEX IF NOT EXISTS bookings_time ON bookings (start_us, end_us);
CREATE INDEX IF NOT EXISTS bookings_job ON bookings (job_id);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY, at_us INTEGER NOT NULL, who TEXT NOT NULL, what TEXT NOT NULL,
    booking_id INTEGER, window_id INTEGER, detail TEXT NOT NULL DEFAULT '');
"""


class SlotStore:
    """The SQLite file at ``path`` (created on first use), its connections and the lookups the rules share."""

    def __init__(
        self,
        path: str | Path,
        *,
        clock: Callable[[], datetime] | None = None,
        min_length: timedelta = timedelta(minutes=5),
        max_length: timedelta = timedelta(hours=24),
        busy_timeout_s: float = 30.0,
    ) -> None:
        self.path = Path(path)
        self._clock = clock or (lambda: datetime.now(timezone.utc))
        self.min_length, self.max_length = min_length, max_length
        self.busy_timeout_s = busy_timeout_s
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            conn = self._connect()
            try:
                mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    raise SlotBookError(f"{self.path}: cannot switch the slot book to WAL mode (got {mode!r})")
                conn.execute("BEGIN IMMEDIATE")
                version = conn.execute("PRAGMA user_version").fetchone()[0]
                if version > SCHEMA_VERSION:
                    conn.execute("ROLLBACK")
                    raise SlotBookError(f"{self.path}: slot book schema {version} is newer than this code's {SCHEMA_VERSION}")
                for stmt in _SCHEMA.strip().split(";"):
                    if stmt.strip():
                        conn.execute(stmt)
                conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")
                conn.execute("COMMIT")
            finally:
                conn.close()
        except sqlite3.DatabaseError as exc:
            raise SlotBookError(f"{self.path}: not a usable slot book ({exc})") from None

    # ------------------------------------------------------------------------------ plumbing

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=self.busy_timeout_s, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA synchronous=FULL")  # a booking once confirmed survives a power cut
        return conn

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: the lock is taken before the first read, so check-then-insert is atomic."""
        conn = self._connect()
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")
        finally:
            conn.close()

    def _now_us(self, now: datetime | None = None) -> int:
        return to_us(now if now is not None else self._clock(), "now")

    @staticmethod
    def _log(conn: sqlite3.Connection, at_us: int, who: str, what: str, *, booking_id: int | None = None,
             window_id: int | None = None, detail: str = "") -> None:
        conn.execute("INSERT INTO events (at_us, who, what, booking_id, window_id, detail) VALUES (?, ?, ?, ?, ?, ?)",
                     (at_us, who, what, booking_id, window_id, detail))

    @staticmethod
    def _is_operator(conn: sqlite3.Connection, name: str) -> bool:
        return conn.execute("SELECT 1 FROM operators WHERE name = ?", (name,)).fetchone() is not None

    def _require_operator(self, conn: sqlite3.Connection, by: str, action: str) -> None:
        if not self._is_operator(conn, by):
            raise PermissionDenied(f"{by!r} may not {action}: only an operator may")

    @staticmethod
    def _booking(row: sqlite3.Row) -> Booking:
        return Booking(id=row["id"], owner=row["owner"], study=row["study"], models=tuple(json.loads(row["models"])),
                       picks=row["picks"], epochs=row["epochs"], start=from_us(row["start_us"]), end=from_us(row["end_us"]),
                       state=row["state"], job_id=row["job_id"], picks_done=row["picks_done"],
                       epochs_done=row["epochs_done"], note=row["note"], created=from_us(row["created_us"]),
                       updated=from_us(row["updated_us"]))

    def _get(self, conn: sqlite3.Connection, booking_id: int) -> sqlite3.Row:
        if isinstance(booking_id, bool) or not isinstance(booking_id, int) or not 0 < booking_id <= MAX_ID:
            raise NotFound(f"no booking {booking_id!r}: booking ids are whole numbers from 1 to {MAX_ID}")
        row = conn.execute("SELECT * FROM bookings WHERE id = ?", (booking_id,)).fetchone()
        if row is None:
            raise NotFound(f"no booking {booking_id}")
        return row

    def _may_manage(self, conn: sqlite3.Connection, row: sqlite3.Row, by: str, action: str) -> None:
        if by != row["owner"] and not self._is_operator(conn, by):
            raise PermissionDenied(f"{by!r} may not {action} booking {row['id']}: it belongs to {row['owner']!r}; "
                                   "only its owner or an operator may")
