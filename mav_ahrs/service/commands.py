"""COMMAND_LONG addressed to us: SET_MESSAGE_INTERVAL and REQUEST_MESSAGE (signed, or from a
configured ground station), the calibration commands (factory mode, through the write lockout, to
the compass calibration), UNSUPPORTED for anything else; each answered with a COMMAND_ACK."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.mavlink import signing
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.mode_machine import Mode, ModeManager
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.tx import EncoderRef, Reply

MAG_CAL_COMMANDS = frozenset(
    (
        mavlink2.MAV_CMD_DO_START_MAG_CAL,
        mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL,
        mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL,
    )
)
CALIBRATION_COMMANDS = MAG_CAL_COMMANDS | {mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION}
OUTPUT_COMMANDS = frozenset((mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE))


class Commands:
    """``set_interval``/``request_message`` are the outputs'; ``calibrate`` the compass
    calibration's (an allowed command's MAV_RESULT); ``write_rejected`` the mode lockout."""

    def __init__(
        self,
        *,
        component_id: int,
        system_id: Callable[[], int | None],
        encoder: EncoderRef,
        reply: Reply,
        modes: ModeManager,
        signed_only: bool,
        gcs_systems: frozenset[int] | tuple[int, ...],
        set_interval: Callable[[int, float], int],
        request_message: Callable[[int], int],
        calibrate: Callable[[Any], int],
        write_rejected: Callable[[Any, str], str | None],
        events: FaultEvents,
        counters: Counters,
    ) -> None:
        self._component_id = component_id
        self._system_id = system_id
        self._encoder = encoder
        self._reply = reply
        self._modes = modes
        self._signed_only = signed_only
        self._gcs_systems = gcs_systems
        self._set_interval = set_interval
        self._request_message = request_message
        self._calibrate = calibrate
        self._write_rejected = write_rejected
        self._events = events
        self._counters = counters

    def on_command(self, msg: Any) -> None:
        c = self._counters
        if not self._for_us(msg):
            c["commands_not_for_us"] += 1
            return
        c["commands_for_us"] += 1
        enc = self._encoder()
        assert enc is not None
        result = self._result(msg)
        ack = enc.command_ack(msg.command, result, msg.get_srcSystem(), msg.get_srcComponent())
        self._reply(ack, "COMMAND_ACK")

    def _for_us(self, msg: Any) -> bool:
        # A compass calibration broadcast to every component (MAVProxy's `magcal start` sends it so) is
        # ours too, but only in factory mode: in normal use it is the autopilot's, and not ours to deny.
        broadcast_cal = (
            msg.target_component == 0 and msg.command in MAG_CAL_COMMANDS and self._modes.mode is Mode.FACTORY
        )
        sysid = self._system_id()
        return not (
            sysid is None
            or msg.target_system != sysid
            or (msg.target_component != self._component_id and not broadcast_cal)
        )

    def _result(self, msg: Any) -> int:
        param1_ok = math.isfinite(msg.param1) and 0 <= msg.param1 < 1 << 24
        if msg.command in OUTPUT_COMMANDS and not param1_ok:
            return int(mavlink2.MAV_RESULT_DENIED)  # NaN or absurd message id: refuse, don't raise
        if msg.command in OUTPUT_COMMANDS and not self._authorized(msg):
            return int(mavlink2.MAV_RESULT_DENIED)
        if msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(int(msg.param1), float(msg.param2))
        if msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(int(msg.param1))
        if msg.command in CALIBRATION_COMMANDS:
            if self._write_rejected(msg, f"COMMAND_LONG {msg.command}") is not None:
                return int(mavlink2.MAV_RESULT_DENIED)
            return self._calibrate(msg)  # PREFLIGHT_CALIBRATION: UNSUPPORTED there
        return int(mavlink2.MAV_RESULT_UNSUPPORTED)

    def _authorized(self, msg: Any) -> bool:
        """Output-changing commands: signed when a key is set, else from a configured ground station."""
        if self._signed_only:
            ok = getattr(msg, "_ahrs_verdict", signing.UNSIGNED) == signing.ACCEPTED
        else:
            ok = msg.get_srcSystem() in self._gcs_systems
        if not ok:
            self._counters["command_unauthorized"] += 1
            self._events.report_once(
                "command_unauthorized",
                {"command": int(msg.command), "src": [msg.get_srcSystem(), msg.get_srcComponent()]},
            )
        return ok
