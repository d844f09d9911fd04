"""The service's counters: one flat dict of named events, and the messages by type in and out."""

from __future__ import annotations

from dataclasses import dataclass, field

from mav_ahrs.io.mavlink import signing

Counters = dict[str, int]

SERVICE_COUNTERS = (
    "rx_messages",
    "rx_bad_data",
    "rx_mavlink1",
    "rx_seq_lost",
    "internal_errors",
    "commands_for_us",
    "commands_not_for_us",
    "tx_messages",
    "tx_nonfinite_skipped",
    "statustext",
    "statustext_suppressed",
    "validity_pushes",
    "bit_events",
    "faultlog_rows",
    "faultlog_errors",
    "mode_factory_refused",
    "param_reads",
    "param_unknown",
    "param_set_locked",
    "param_set_unsigned",
    "param_set_bad_signature",
    "param_set_invalid",
    "param_set_accepted",
    "params_file_errors",
    "calibration_denied",
    "calibration_refused",
    "uncalibrated",
    "selftest_failed",
    "site_learned",
    "record_refused",
    "record_errors",
    "record_frames",
    "param_set_no_store",
    "src_messages",
    "command_unauthorized",
    "reply_rate_limited",
    "factory_arm_unsigned",
    "input_stale",
    "stream_requests",
    *signing.VERDICTS,
)


@dataclass
class ServiceStats:
    """``counters`` starts with SERVICE_COUNTERS at 0 (the app adds its parts' names after them)."""

    counters: Counters = field(default_factory=lambda: dict.fromkeys(SERVICE_COUNTERS, 0))
    rx_by_type: dict[str, int] = field(default_factory=dict)
    tx_by_type: dict[str, int] = field(default_factory=dict)
