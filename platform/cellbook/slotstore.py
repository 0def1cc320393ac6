"""The slot book's storage: one SQLite file, its schema, and one write transaction per call.

Concurrency: every call opens its own connection and does its reads and writes inside one
``BEGIN IMMEDIATE`` transaction (the database's single write lock, taken up front), in WAL mode so that
readers never block. Two users booking at once, from threads or processes, are serialised by SQLite:
the second sees the first's slot and is refused. Times are timezone-aware datetimes, stored as integer
microseconds since the epoch (UTC), so ordering and overlap are integer comparisons. A booking's budget
and progress are JSON objects (the step's own names, ``cellbook.slots``).

Schema 1 (before the budget was the step's own) had ``picks``/``epochs`` and ``picks_done``/``epochs_done``
columns; opening such a book rewrites its bookings once, to budget ``{"picks": N, "epochs": M}`` (the
given ones) and progress ``{"picks_done": N, "epochs_done": M}``, the names the evaluation step uses.
"""

from __future__ import annotations

import json
import sqlite3
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from pathlib import Path

from cellbook.slots import MAX_ID, Booking, NotFound, PermissionDenied, SlotBookError, from_us, to_us

SCHEMA_VERSION = 2

_SCHEMA = """
CREATE TABLE IF NOT EXISTS operators (
    name TEXT PRIMARY KEY, granted_by TEXT NOT NULL, granted_us INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS windows (
    id INTEGER PRIMARY KEY, start_us INTEGER NOT NULL, end_us INTEGER NOT NULL, opened_by TEXT NOT NULL,
    note TEXT NOT NULL DEFAULT '', created_us INTEGER NOT NULL, CHECK (end_us > start_us));
CREATE TABLE IF NOT EXISTS bookings (
    id INTEGER PRIMARY KEY, owner TEXT NOT NULL, study TEXT NOT NULL, models TEXT NOT NULL,
    budget TEXT NOT NULL, start_us INTEGER NOT NULL, end_us INTEGER NOT NULL, state TEXT NOT NULL,
    job_id TEXT NOT NULL, progress TEXT NOT NULL DEFAULT '{}', note TEXT NOT NULL DEFAULT '',
    created_us INTEGER NOT NULL, updated_us INTEGER NOT NULL, CHECK (end_us > start_us));
CREATE INDEX IF NOT EXISTS bookings_time ON bookings (start_us, end_us);
CREATE INDEX IF NOT EXISTS bookings_job ON bookings (job_id);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY, at_us INTEGER NOT NULL, who TEXT NOT NULL, what TEXT NOT NULL,
    booking_id INTEGER, window_id INTEGER, detail TEXT NOT NULL DEFAULT '');
"""
_V1_COLUMNS = ("picks", "epochs", "picks_done", "epochs_done")
_V2_COLUMNS = (
    "id, owner, study, models, budget, start_us, end_us, state, job_id, progress, note, created_us, updated_us"
)


def _migrate_v1(conn: sqlite3.Connection) -> None:
    """Schema 1's bookings to schema 2's: the picks/epochs columns become the budget and progress objects."""
    rows = conn.execute("SELECT * FROM bookings").fetchall()
    conn.execute("ALTER TABLE bookings RENAME TO bookings_v1")
    conn.execute("DROP INDEX IF EXISTS bookings_time")
    conn.execute("DROP INDEX IF EXISTS bookings_job")
    for stmt in _SCHEMA.strip().split(";"):
        if stmt.strip():
            conn.execute(stmt)
    for r in rows:
        budget = {k: r[k] for k in ("picks", "epochs") if r[k] is not None}
        progress = {f"{k}_done": r[f"{k}_done"] for k in ("picks", "epochs") if r[f"{k}_done"] or r[k] is not None}
        conn.execute(
            f"INSERT INTO bookings ({_V2_COLUMNS}) VALUES ({', '.join('?' * 13)})",
            (
                r["id"],
                r["owner"],
                r["study"],
                r["models"],
                json.dumps(budget),
                r["start_us"],
                r["end_us"],
                r["state"],
                r["job_id"],
                json.dumps(progress),
                r["note"],
                r["created_us"],
                r["updated_us"],
            ),
        )
    conn.execute("DROP TABLE bookings_v1")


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
        self._clock = clock or (lambda: datetime.now(UTC))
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
                    raise SlotBookError(
                        f"{self.path}: slot book schema {version} is newer than this code's {SCHEMA_VERSION}"
                    )
                columns = {r["name"] for r in conn.execute("PRAGMA table_info(bookings)")}
                if version == 1 and set(_V1_COLUMNS) <= columns:
                    _migrate_v1(conn)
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
    def _log(
        conn: sqlite3.Connection,
        at_us: int,
        who: str,
        what: str,
        *,
        booking_id: int | None = None,
        window_id: int | None = None,
        detail: str = "",
    ) -> None:
        conn.execute(
            "INSERT INTO events (at_us, who, what, booking_id, window_id, detail) VALUES (?, ?, ?, ?, ?, ?)",
            (at_us, who, what, booking_id, window_id, detail),
        )

    @staticmethod
    def _is_operator(conn: sqlite3.Connection, name: str) -> bool:
        return conn.execute("SELECT 1 FROM operators WHERE name = ?", (name,)).fetchone() is not None

    def _require_operator(self, conn: sqlite3.Connection, by: str, action: str) -> None:
        if not self._is_operator(conn, by):
            raise PermissionDenied(f"{by!r} may not {action}: only an operator may")

    @staticmethod
    def _booking(row: sqlite3.Row) -> Booking:
        return Booking(
            id=row["id"],
            owner=row["owner"],
            study=row["study"],
            models=tuple(json.loads(row["models"])),
            budget=json.loads(row["budget"]),
            start=from_us(row["start_us"]),
            end=from_us(row["end_us"]),
            state=row["state"],
            job_id=row["job_id"],
            progress=json.loads(row["progress"]),
            note=row["note"],
            created=from_us(row["created_us"]),
            updated=from_us(row["updated_us"]),
        )

    def _get(self, conn: sqlite3.Connection, booking_id: int) -> sqlite3.Row:
        if isinstance(booking_id, bool) or not isinstance(booking_id, int) or not 0 < booking_id <= MAX_ID:
            raise NotFound(f"no booking {booking_id!r}: booking ids are whole numbers from 1 to {MAX_ID}")
        row = conn.execute("SELECT * FROM bookings WHERE id = ?", (booking_id,)).fetchone()
        if row is None:
            raise NotFound(f"no booking {booking_id}")
        return row

    def _may_manage(self, conn: sqlite3.Connection, row: sqlite3.Row, by: str, action: str) -> None:
        if by != row["owner"] and not self._is_operator(conn, by):
            raise PermissionDenied(
                f"{by!r} may not {action} booking {row['id']}: it belongs to {row['owner']!r}; "
                "only its owner or an operator may"
            )
