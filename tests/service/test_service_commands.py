"""Commands with garbage parameters are refused with an ack, never an internal error."""

from __future__ import annotations

import math

import pytest
from conftest import CaptureLink
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.service import Service


@pytest.mark.parametrize(
    ("command", "param1", "param2", "expected"),
    [
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, math.nan, 1000.0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 1e30, 1000.0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 31.0, math.inf, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 31.0, -7.0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 999.0, 1000.0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 31.0, 20000.0, mavlink2.MAV_RESULT_ACCEPTED),
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, -math.inf, 0.0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.MAV_CMD_REQUEST_MESSAGE, 0.0, 0.0, mavlink2.MAV_RESULT_ACCEPTED),
    ],
)
def test_bad_command_parameters_are_denied_not_crashed(
    command: int, param1: float, param2: float, expected: int
) -> None:
    service = Service(load_config(None, ["system_id=1"]))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    msg = gcs.command_long_encode(1, 200, command, 0, param1, param2, 0, 0, 0, 0, 0)
    service.feed_bytes(msg.pack(gcs))
    acks = [m for m in capture.messages if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(command, expected)]
    assert service.stats.counters["internal_errors"] == 0
