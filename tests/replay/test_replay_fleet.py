"""Fleet reprocessing: local processes and a Dask cluster give the same table; a bad log gets a row."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest

from mav_ahrs.replay.fleet import Settings, run_fleet, write_fleet

REAL = Path(__file__).resolve().parents[3] / "shared/data/real"
needs_real = pytest.mark.skipif(
    not REAL.is_dir(), reason=f"real logs not present at {REAL} (shared/data/real)"
)
LOGS = ("ardusub_bluerov2_small.BIN", "px4_auav_x21_sample.ulg", "ardusub_bluerov2_small.tlog")


def _table(path: Path) -> list[dict[str, str]]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


@pytest.fixture
def fleet(tmp_path: Path) -> list[str]:
    corrupt = tmp_path / "corrupt.bin"
    corrupt.write_bytes(b"\xa3\x95\x80" + bytes(range(256)) * 8)  # a DataFlash header, then garbage
    return [str(REAL / n) for n in LOGS] + [str(corrupt)]


@needs_real
def test_jobs_and_dask_give_the_same_fleet_table(tmp_path: Path, fleet: list[str]) -> None:
    distributed = pytest.importorskip("distributed")
    settings = Settings(plots=False)
    # WHEN the fleet runs on 2 local processes
    progress: list[tuple[int, int, str]] = []
    rows_jobs = run_fleet(
        fleet, tmp_path / "jobs", settings, jobs=2, on_done=lambda i, n, r: progress.append((i, n, r.log))
    )
    csv_jobs, html_jobs = write_fleet(rows_jobs, tmp_path / "jobs")
    # AND on a Dask LocalCluster of 2 worker processes (loopback only)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        rows_dask = run_fleet(fleet, tmp_path / "dask", settings, dask=cluster.scheduler_address)
    csv_dask, _ = write_fleet(rows_dask, tmp_path / "dask")
    # THEN both give the same table, a row per log, in the order given
    assert [r.log for r in rows_jobs] == [r.log for r in rows_dask] == list(fleet)
    # AND progress was reported once per log as each finished
    assert [(i, n) for i, n, _ in progress] == [(k + 1, len(fleet)) for k in range(len(fleet))]
    assert sorted(log for *_, log in progress) == sorted(fleet)
    a, b = _table(csv_jobs), _table(csv_dask)
    assert len(a) == len(fleet)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "log"} for r in rows]  # noqa: E731
    assert strip(a) == strip(b)
    by_name = {Path(r["log"]).name: r for r in a}
    # AND the corrupt file got a row with its error instead of sinking the batch
    assert by_name["corrupt.bin"]["status"] == "error" and by_name["corrupt.bin"]["error"]
    assert by_name["ardusub_bluerov2_small.BIN"]["status"] == "ok"
    assert by_name["ardusub_bluerov2_small.tlog"]["status"] == "no solution"
    assert float(by_name["px4_auav_x21_sample.ulg"]["roll_rmse_deg"]) < 0.6
    assert "corrupt.bin" in html_jobs.read_text()
    assert (tmp_path / "jobs" / "px4_auav_x21_sample_ulg" / "report.html").exists()
