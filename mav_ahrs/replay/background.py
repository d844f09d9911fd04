"""Decode a log in a second process while this one fuses: replay on two cores.

Decoding (pymavlink / DFReader / pyulog, then Ingest) and fusion are each single-threaded Python, and
the GIL makes threads useless for either. A child process runs the same reader the in-process replay
would use and sends its items in batches over a pipe; the parent sees an object with the reader's
interface (iteration, ``stats``, ``counters()``, ``params``, ``units_checked``, ``bytes_consumed``), so
the replay loop is the same code either way, and so are its results (tested).

The pipe bounds how far the reader runs ahead (a few batches), so memory stays flat. A reader error in
the child is re-raised in the parent; a child that dies is an error, never a silently short replay.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import threading
from array import array
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from mav_ahrs.io.logs.records import Item, ReadStats
from mav_ahrs.io.mavlink.decode import IngestConfig

BATCH_ITEMS = 2048


def available() -> bool:
    """Two processes help only with two cores, and a daemonic worker (Dask, multiprocessing.Pool) may
    not start children: those replay in-process, as fleets already run one log per core."""
    if (os.cpu_count() or 1) < 2:
        return False
    return not multiprocessing.current_process().daemon


def _reader_main(conn: Any, path: str, fmt: str, ingest_cfg: IngestConfig | None) -> None:
    from mav_ahrs.io.logs import open_source

    try:
        source = open_source(Path(path), fmt, ingest_cfg)
        batch: list[Item] = []
        at = array("q")  # the reader's byte position after each item (progress by bytes)
        for item in source:
            batch.append(item)
            at.append(source.bytes_consumed)
            if len(batch) >= BATCH_ITEMS:
                conn.send(("items", batch, at.tobytes()))
                batch, at = [], array("q")
        conn.send(("items", batch, at.tobytes()))
        conn.send(
            (
                "end",
                {
                    "stats": source.stats,
                    "counters": source.counters(),
                    "params": dict(getattr(source, "params", {}) or {}),
                    "units_checked": dict(getattr(source, "units_checked", {}) or {}),
                },
            )
        )
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
        try:
            conn.send(("error", exc))
        except Exception:  # noqa: BLE001 - an exception that does not pickle: send its text
            conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}")))
    finally:
        conn.close()


class BackgroundSource:
    """Iterate a log's items decoded by a child process. Iterable once."""

    def __init__(self, path: Path, fmt: str, ingest_cfg: IngestConfig | None) -> None:
        # fork starts in milliseconds, but forking a process that has other threads can leave the child
        # holding a lock no thread will release: then spawn (a fresh interpreter, ~0.5 s).
        method = "fork" if os.name == "posix" and threading.active_count() == 1 else "spawn"
        ctx: multiprocessing.context.ForkContext | multiprocessing.context.SpawnContext = (
            multiprocessing.get_context("fork") if method == "fork" else multiprocessing.get_context("spawn")
        )
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(
            target=_reader_main,
            args=(child_conn, str(path), fmt, ingest_cfg),
            name=f"mav-ahrs reader {path.name}",
            daemon=True,
        )
        self._proc.start()
        child_conn.close()
        self.format = fmt
        self.bytes_consumed = 0
        self.stats = ReadStats()
        self.params: dict[str, float] = {}
        self.units_checked: dict[str, str] = {}
        self._counters: dict[str, int] = {}

    def counters(self) -> dict[str, int]:
        return dict(self._counters)

    def __iter__(self) -> Iterator[Item]:
        try:
            while True:
                try:
                    kind, *payload = self._conn.recv()
                except EOFError:
                    self._proc.join(5.0)
                    raise RuntimeError(
                        f"the log reader process ended without finishing (exit code {self._proc.exitcode})"
                    ) from None
                if kind == "items":
                    items, at = payload
                    for item, pos in zip(items, array("q", at), strict=True):
                        self.bytes_consumed = pos
                        yield item
                elif kind == "end":
                    end = payload[0]
                    self.stats = end["stats"]
                    self._counters = end["counters"]
                    self.params = end["params"]
                    self.units_checked = end["units_checked"]
                    return
                else:
                    raise payload[0]
        finally:
            self.close()

    def close(self) -> None:
        self._conn.close()
        self._proc.join(1.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join()
