"""The fault log: built-in-test events in SQLite, durable across ``kill -9``, bounded by rotation.

WAL journal with ``synchronous=NORMAL``: each committed batch is in the WAL file before ``write``
returns, so killing the process loses nothing committed (an OS crash or power loss may lose the
last batches since the previous checkpoint's fsync). The service batches events and writes them at
5 Hz, so at most the last 0.2 s of events is lost on ``kill -9``. Rotation deletes the oldest rows
beyond ``max_rows`` in the same transaction.

Table ``fault_events``: ``id`` (increasing), ``name``, ``severity`` (MAV_SEVERITY), ``event``
(``set`` / ``cleared`` / ``occurrence``), ``t_s`` (sample time, s), ``wall_s`` (Unix time),
``wall_iso`` (UTC ISO 8601), ``count`` (failing evaluations so far), ``detail`` (JSON).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

from mav_ahrs.health.bit import FaultEvent

__all__ = ["COLUMNS", "FaultLog", "parse_since", "rows_to_csv", "rows_to_json"]

COLUMNS = ("id", "name", "severity", "event", "t_s", "wall_s", "wall_iso", "count", "detail")
_SCHEMA = """
CREATE TABLE IF NOT EXISTS fault_events (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL,
    severity INTEGER NOT NULL,
    event TEXT NOT NULL,
    t_s REAL,
    wall_s REAL NOT NULL,
    wall_iso TEXT NOT NULL,
    count INTEGER NOT NULL,
    detail TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS fault_events_wall ON fault_events (wall_s);
"""


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_safe(x) for x in v]
    return v


class FaultLog:
    """One SQLite database. ``write`` may run in a worker thread (one at a time)."""

    def __init__(self, path: str | Path, max_rows: int = 100_000, readonly: bool = False) -> None:
        if max_rows < 1:
            raise ValueError(f"max_rows: must be >= 1 (got {max_rows})")
        self.path = Path(path)
        self.max_rows = max_rows
        if readonly:
            if not self.path.exists():
                raise FileNotFoundError(f"no fault log at {self.path}")
            uri = f"file:{self.path.resolve()}?mode=ro"
            self._db = sqlite3.connect(uri, uri=True, check_same_thread=False)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)  # the default state directory, at first use
            self._db = sqlite3.connect(self.path, check_same_thread=False, timeout=5.0)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=NORMAL")
            self._db.executescript(_SCHEMA)
            self._db.commit()
        self.rows_written = 0
        self._lock = threading.Lock()  # a worker-thread write may still run while the service closes

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> FaultLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def write(self, events: Sequence[FaultEvent]) -> int:
        """Append a batch in one transaction, then rotate. Returns the rows written."""
        if not events:
            return 0
        rows = [
            (
                e.name,
                int(e.severity),
                e.event,
                e.t_s if math.isfinite(e.t_s) else None,
                e.wall_s,
                e.wall_iso,
                int(e.count),
                json.dumps(_json_safe(e.detail), allow_nan=False),
            )
            for e in events
        ]
        with self._lock, self._db:
            self._db.executemany(
                "INSERT INTO fault_events (name, severity, event, t_s, wall_s, wall_iso, count, detail)"
                " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                rows,
            )
            self._db.execute(
                "DELETE FROM fault_events WHERE id <= (SELECT MAX(id) FROM fault_events) - ?",
                (self.max_rows,),
            )
        self.rows_written += len(rows)
        return len(rows)

    def count(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM fault_events").fetchone()[0])

    def query(
        self, since_wall_s: float | None = None, name: str | None = None, limit: int | None = None
    ) -> list[dict[str, Any]]:
        """Events oldest first, optionally since a Unix time and / or of one fault name."""
        sql = f"SELECT {', '.join(COLUMNS)} FROM fault_events"
        where: list[str] = []
        args: list[Any] = []
        if since_wall_s is not None:
            where.append("wall_s >= ?")
            args.append(since_wall_s)
        if name is not None:
            where.append("name = ?")
            args.append(name)
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY id"
        if limit is not None:
            sql = f"SELECT * FROM ({sql} DESC LIMIT {int(limit)}) ORDER BY id"
        out = []
        for row in self._db.execute(sql, args):
            d = dict(zip(COLUMNS, row, strict=True))
            d["detail"] = json.loads(d["detail"]) if d["detail"] else {}
            out.append(d)
        return out


def parse_since(text: str, now: float | None = None) -> float:
    """``--since``: a number of seconds before now, or an ISO 8601 time (naive = UTC). -> Unix time."""
    now = time.time() if now is None else now
    try:
        return now - float(text)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text)
    except ValueError:
        raise ValueError(f"--since: {text!r} is neither seconds nor an ISO 8601 time") from None
    if dt.tzinfo is None:
        from datetime import UTC

        dt = dt.replace(tzinfo=UTC)
    return dt.timestamp()


def rows_to_json(rows: Iterable[dict[str, Any]]) -> str:
    return json.dumps([_json_safe(r) for r in rows], indent=1, allow_nan=False)


def rows_to_csv(rows: Iterable[dict[str, Any]], fh: TextIO | None = None) -> str:
    buf = fh if fh is not None else io.StringIO()
    w = csv.writer(buf)
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([json.dumps(r[c]) if c == "detail" else r[c] for c in COLUMNS])
    return buf.getvalue() if isinstance(buf, io.StringIO) else ""
