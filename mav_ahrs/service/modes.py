"""Modes (mav_ahrs/service/mode_machine.py: power-on, normal, factory) as the service lives them: the source's
arming state, the end of power-on, what a mode change says and does, and the write lockout that
every parameter and calibration write passes (docs/params.md)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.core.estimator import Estimator
from mav_ahrs.io.mavlink import signing
from mav_ahrs.io.samples import ImuSample
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.mode_machine import Mode, ModeChange, ModeManager
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts

log = logging.getLogger("mav_ahrs.service")


def is_v2(msg: Any) -> bool:
    return bool(msg.get_msgbuf()[:1] == bytes((mavlink2.PROTOCOL_MARKER_V2,)))


class ModeControl:
    """``on_mode`` runs after every mode change (the recording follows the mode)."""

    def __init__(
        self,
        modes: ModeManager,
        *,
        estimator: Estimator,
        signing_state: signing.SigningState | None,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
        on_mode: Callable[[], None] | None = None,
    ) -> None:
        self.modes = modes
        self.vehicle_armed = False
        self._estimator = estimator
        self._signing = signing_state
        self._texts = texts
        self._events = events
        self._counters = counters
        self.on_mode = on_mode

    def source_heartbeat(self, msg: Any, signed: bool) -> None:
        """The source's arming state. In factory mode only a signed armed HEARTBEAT ends the session
        (anyone can send an unsigned one); an unsigned one suspends writes while it stands."""
        armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self.vehicle_armed = armed
        # The vehicle-model aid (rotor drag) needs the airframe and whether its rotors push.
        self._estimator.set_vehicle_type(int(msg.type))
        self._estimator.set_armed(armed)
        was = self.modes.armed_unverified
        self.changed(self.modes.vehicle_armed(armed, signed))
        if self.modes.armed_unverified and not was:
            self._counters["factory_arm_unsigned"] += 1
            src = [msg.get_srcSystem(), msg.get_srcComponent()]
            self._events.occurrence("factory_arm_unsigned", {"src": src})
            self._texts.per_text(4, "AHRS: unsigned armed heartbeat: writes held")

    def imu_accepted(self, sample: ImuSample) -> None:
        """The pipeline's tap after an accepted IMU sample: power-on ends once aligned."""
        del sample
        if self.modes.mode is Mode.POWER_ON and self._estimator.aligned:
            self.changed(self.modes.power_on_complete(self.vehicle_armed))

    def changed(self, change: ModeChange | None) -> None:
        if change is None:
            return
        log.warning("mode -> %s (%s)", change.mode.label, change.reason)
        if self.on_mode is not None:
            self.on_mode()
        if change.refused:
            self._counters["mode_factory_refused"] += 1
            self._events.occurrence("factory_refused", {"reason": change.reason})
        self._texts.per_text(4 if change.refused else 6, f"AHRS: {change.reason}")

    def write_rejected(self, msg: Any, what: str) -> str | None:
        """Why a parameter/calibration write is refused (counted, logged, texted), or None if allowed."""
        detail = {"what": what, "src": [msg.get_srcSystem(), msg.get_srcComponent()]}
        if self.modes.mode is Mode.FACTORY and self.modes.armed_unverified:
            key, text, reason = "param_set_locked", "AHRS: writes held (armed heartbeat)", "armed"
        elif not self.modes.writes_allowed:
            key, text = ("param_set_locked", "AHRS: params locked (normal mode)")
            if what != "PARAM_SET":
                key, text = ("calibration_denied", "AHRS: calibration locked (normal mode)")
            reason = "locked"
        else:
            signed_frame = bool(msg.get_msgbuf()[2] & mavlink2.MAVLINK_IFLAG_SIGNED) if is_v2(msg) else False
            verdict = getattr(msg, "_ahrs_verdict", signing.UNSIGNED)
            if verdict == signing.ACCEPTED:
                if self._signing is not None:
                    self._signing.save()  # before the write applies: after a restart it is a replay
                return None
            detail["signature"] = verdict
            if signed_frame:
                key, text, reason = (
                    "param_set_bad_signature",
                    "AHRS: write refused (bad signature)",
                    "bad_sig",
                )
            else:
                key, text, reason = "param_set_unsigned", "AHRS: write refused (unsigned)", "unsigned"
        self._counters[key] += 1
        self._events.occurrence(f"lockout_{reason}", detail)
        self._texts.per_text(4, text)
        return reason
