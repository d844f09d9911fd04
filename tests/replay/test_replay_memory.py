"""A long log's kept solution is bounded: past MAX_RECORDED_ROWS it is thinned, and the figures hold."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from mav_ahrs.replay import series
from mav_ahrs.replay.engine import ReplayOptions, replay_log
from mav_ahrs.replay.metrics import find_row, summary_rows


def test_kept_solution_is_thinned_past_the_cap_and_metrics_still_hold(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # GIVEN a 60 s SITL tlog with its truth file (3000 outputs at the default 50 Hz)
    tlog = tmp_path / "m.tlog"
    subprocess.run(
        [sys.executable, "-m", "sitl", "--scenario", "maneuver", "--duration", "60", "--tlog", str(tlog),
         "--quiet"],
        check=True,
        cwd=Path(__file__).resolve().parents[2],
    )  # fmt: skip
    full = replay_log(tlog, ReplayOptions())
    # WHEN the cap is far below the log's length
    monkeypatch.setattr(series, "MAX_RECORDED_ROWS", 400)
    capped = replay_log(tlog, ReplayOptions())
    # THEN no more than the cap is kept, the thinning is reported, and the truth figures barely move
    assert full.solution.t_s.size > 2500
    assert capped.solution.t_s.size <= 400
    assert any("thinned" in n for n in capped.notes)
    interval = 1.0 / ReplayOptions().rate_hz
    for quantity in ("roll", "pitch", "heading"):
        a = find_row(summary_rows(full, interval), "truth", quantity)
        b = find_row(summary_rows(capped, interval), "truth", quantity)
        assert a is not None and b is not None
        assert b.rmse == pytest.approx(a.rmse, abs=0.15)
        assert b.coverage > 0.9
