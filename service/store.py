"""Embedded job store: one SQLite file (stdlib sqlite3, WAL) with a ``jobs`` table.

JSON columns hold the already-encoded documents, so a plan resource is assembled without re-encoding
its arrays. All calls are short and made from the event-loop thread (one connection).
"""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path
from typing import Any

from service.core.status import TERMINAL, UNFINISHED

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id       TEXT PRIMARY KEY,
    status   TEXT NOT NULL,
    created  REAL NOT NULL,
    updated  REAL NOT NULL,
    scenario TEXT NOT NULL,
    options  TEXT NOT NULL,
    guess    TEXT,
    refined  TEXT,
    timings  TEXT,
    error    TEXT
);
CREATE INDEX IF NOT EXISTS jobs_status ON jobs (status);
CREATE INDEX IF NOT EXISTS jobs_updated ON jobs (updated);
"""

COLUMNS = ("id", "status", "created", "updated", "scenario", "options", "guess", "refined", "timings", "error")
BUSY_TIMEOUT_MS = 5000  # waits on another connection's write lock (a second process on the same file)


def _placeholders(values: frozenset) -> tuple[str, list[str]]:
    ordered = sorted(values)
    return ", ".join("?" * len(ordered)), ordered


class JobStore:
    def __init__(self, path: str | Path):
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # durable across a crash of the process
        self._db.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        self._db.executescript(SCHEMA)

    def close(self) -> None:
        self._db.close()

    def insert(self, row: dict[str, Any]) -> None:
        cols = [c for c in COLUMNS if c in row]
        self._db.execute(
            f"INSERT INTO jobs ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})",
            [row[c] for c in cols],
        )

    def update(self, job_id: str, **fields: Any) -> None:
        fields.setdefault("updated", time.time())
        bad = set(fields) - set(COLUMNS)
        if bad:
            raise KeyError(f"unknown job columns {sorted(bad)}")
        sets = ", ".join(f"{k} = ?" for k in fields)
        self._db.execute(f"UPDATE jobs SET {sets} WHERE id = ?", [*fields.values(), job_id])

    def get(self, job_id: str, ttl_s: float | None = None) -> dict[str, Any] | None:
        row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            return None
        out = dict(row)
        if ttl_s is not None and out["status"] in TERMINAL and out["updated"] < time.time() - ttl_s:
            return None  # expired; the sweeper deletes it
        return out

    def unfinished(self) -> list[dict[str, Any]]:
        """Jobs left queued or running, oldest first."""
        marks, statuses = _placeholders(UNFINISHED)
        rows = self._db.execute(f"SELECT * FROM jobs WHERE status IN ({marks}) ORDER BY created", statuses).fetchall()
        return [dict(r) for r in rows]

    def expire(self, ttl_s: float, now: float | None = None) -> int:
        """Delete finished jobs that ended more than ttl_s ago; returns how many."""
        cutoff = (now if now is not None else time.time()) - ttl_s
        marks, statuses = _placeholders(TERMINAL)
        cur = self._db.execute(f"DELETE FROM jobs WHERE status IN ({marks}) AND updated < ?", [*statuses, cutoff])
        return cur.rowcount

    def count(self, status: str | None = None) -> int:
        if status is None:
            return self._db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
        return self._db.execute("SELECT COUNT(*) FROM jobs WHERE status = ?", (status,)).fetchone()[0]
