"""The README's main job, end to end in-process: live lines, then the accuracy table."""

from __future__ import annotations

import io

from mav_ahrs.demo import run_demo


def test_demo_prints_live_lines_and_accuracy_table() -> None:
    out = io.StringIO()
    metrics = run_demo("maneuver", seed=2, speed=0.0, out=out, duration_s=40.0)
    text = out.getvalue()
    assert text.count("roll ") >= 5  # live lines (one per 5 s of a non-tty log)
    assert "accuracy against SITL truth" in text
    assert "maneuver" in text.splitlines()[-2]
    assert "non-finite outputs: 0" in text
    assert metrics.time_to_valid_s < 5.0
    assert metrics.roll_pitch_rmse_deg < 3.0
