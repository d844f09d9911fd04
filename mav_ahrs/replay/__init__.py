"""Replay recorded logs through the live estimator; compare with the autopilot's own solution."""

from mav_ahrs.replay.engine import ReplayOptions, ReplayResult, replay_log

__all__ = ["ReplayOptions", "ReplayResult", "replay_log"]
