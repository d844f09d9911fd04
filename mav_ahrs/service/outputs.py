"""Our outputs: the sample-clocked ones (attitude, altitude, AHRS2, MQTT attitude and altitude) due at
an IMU sample by the pipeline's SampleClock, the wall-clocked health messages when the health part
asks, the flag notices (STATUSTEXT) and the validity push; SET_MESSAGE_INTERVAL and REQUEST_MESSAGE
change and ask for them.

MQTT topics have their own schedules (config rates, str keys of the clock), fed from the estimator's
output: a ground station's SET_MESSAGE_INTERVAL changes MAVLink only.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.config import RatesConfig
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.health.bit import BitMonitor
from mav_ahrs.io.mavlink.encode import NonFiniteOutput
from mav_ahrs.io.mavlink.health_bits import fault_bits
from mav_ahrs.pipeline import SampleClock
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tx import EncoderRef, Send

log = logging.getLogger("mav_ahrs.service")

MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ALTITUDE = mavlink2.MAVLINK_MSG_ID_ALTITUDE
MSG_AHRS2 = mavlink2.MAVLINK_MSG_ID_AHRS2
MSG_SYS_STATUS = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
MSG_ESTIMATOR_STATUS = mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS
MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MQTT_ATTITUDE = "mqtt:attitude"
MQTT_ALTITUDE = "mqtt:altitude"
SAMPLE_CLOCKED: tuple[int | str, ...] = (
    MSG_ATTITUDE_QUATERNION,
    MSG_ATTITUDE,
    MSG_ALTITUDE,
    MSG_AHRS2,
    MQTT_ATTITUDE,
    MQTT_ALTITUDE,
)
WALL_CLOCKED = (MSG_SYS_STATUS, MSG_ESTIMATOR_STATUS)
# A change of these pushes ESTIMATOR_STATUS and HEARTBEAT at once (Outputs.push_validity).
VALIDITY = HealthFlags.ATTITUDE_VALID | HealthFlags.HEADING_VALID | HealthFlags.ALTITUDE_VALID
VALIDITY_PUSH_MIN_S = 0.2
VALIDITY_LOSS_MIN_S = 0.02
# Flag changes worth a STATUSTEXT (severity per MAV_SEVERITY).
NOTICES: tuple[tuple[HealthFlags, str, str, int], ...] = (
    (HealthFlags.ATTITUDE_VALID, "AHRS: attitude valid", "AHRS: attitude INVALID", 2),
    (HealthFlags.HEADING_VALID, "AHRS: heading valid", "AHRS: heading invalid", 4),
    (HealthFlags.ALTITUDE_VALID, "AHRS: altitude valid", "AHRS: altitude invalid", 4),
    (HealthFlags.MAG_DISTURBED, "AHRS: mag disturbed, heading on gyro", "AHRS: mag ok", 4),
    (HealthFlags.TIME_JUMP, "AHRS: IMU time jump", "", 4),
    (HealthFlags.BAD_INPUT, "AHRS: bad sensor input rejected", "", 4),
)
# Shortest intervals a command may ask for: the sample-clocked outputs at the IMU rate at most, the
# wall-clocked health messages at 10 Hz (a stranger once made SYS_STATUS 613/s).
MIN_INTERVAL_S = {MSG_SYS_STATUS: 0.1, MSG_ESTIMATOR_STATUS: 0.1}
MIN_SAMPLE_INTERVAL_S = 0.005


def default_intervals(rates: RatesConfig, mqtt_on: bool) -> dict[int | str, float | None]:
    return {
        MSG_ATTITUDE_QUATERNION: 1.0 / rates.attitude_hz,
        MSG_ATTITUDE: 1.0 / rates.attitude_hz,
        MSG_ALTITUDE: 1.0 / rates.altitude_hz,
        MSG_AHRS2: 1.0 / rates.ahrs2_hz if rates.ahrs2_hz > 0 else None,  # off by default
        MSG_SYS_STATUS: 1.0 / rates.health_hz,
        MSG_ESTIMATOR_STATUS: 1.0 / rates.health_hz,
        MQTT_ATTITUDE: 1.0 / rates.attitude_hz if mqtt_on else None,
        MQTT_ALTITUDE: 1.0 / rates.altitude_hz if mqtt_on else None,
    }


class Outputs:
    """What goes out for a solution. ``sys_status`` gives SYS_STATUS's (drop rate, bad-data count,
    health-clear bits) when it is sent; ``heartbeat`` our HEARTBEAT's bytes."""

    def __init__(
        self,
        rates: RatesConfig,
        mqtt_on: bool,
        *,
        estimator: Estimator,
        encoder: EncoderRef,
        send: Send,
        texts: StatusTexts,
        counters: Counters,
        bit: BitMonitor,
        sys_status: Callable[[], tuple[int, int, int]],
        heartbeat: Callable[[], bytes],
        on_output: Callable[[EstimatorOutput], None] | None = None,
    ) -> None:
        self.intervals_s = default_intervals(rates, mqtt_on)
        self._defaults = dict(self.intervals_s)
        self.clock: SampleClock[int | str] = SampleClock(self.intervals_s, SAMPLE_CLOCKED)
        self.mqtt: Any = None  # mav_ahrs.io.mqtt.MqttPublisher, opened by the app's run()
        self.on_output = on_output
        self._estimator = estimator
        self._encoder = encoder
        self._send = send
        self._texts = texts
        self._counters = counters
        self._bit = bit
        self._sys_status = sys_status
        self._heartbeat = heartbeat
        self._last_flags = HealthFlags.NONE
        self._last_validity_push = -math.inf
        self._validity_pending = self._validity_lost = False

    def due(self, out: EstimatorOutput, due: list[Any]) -> None:
        """The sample-clocked outputs the pipeline's clock made due at this IMU sample."""
        # Flags first: a validity loss must reach the ground station before this sample's attitude.
        self._notice(out)
        self.push_validity(out)
        for msg_id in due:
            self.emit(msg_id, out)
        if self.on_output is not None:
            self.on_output(out)

    def emit(self, msg_id: int | str, out: EstimatorOutput) -> None:
        if isinstance(msg_id, str):
            self._publish_mqtt(msg_id, out)
            return
        enc = self._encoder()
        if enc is None:
            return
        t_ms = int(max(out.time_s, 0.0) * 1000.0) & 0xFFFFFFFF
        t_us = int(max(out.time_s, 0.0) * 1e6)
        try:
            if msg_id == MSG_ATTITUDE_QUATERNION:
                data, name = enc.attitude_quaternion(out, t_ms), "ATTITUDE_QUATERNION"
            elif msg_id == MSG_ATTITUDE:
                data, name = enc.attitude(out, t_ms), "ATTITUDE"
            elif msg_id == MSG_ALTITUDE:
                data, name = enc.altitude(out, t_us), "ALTITUDE"
            elif msg_id == MSG_AHRS2:
                p = self._estimator.params
                data, name = enc.ahrs2(out, p.latitude_deg, p.longitude_deg), "AHRS2"
            elif msg_id == MSG_SYS_STATUS:
                drop, bad, clear = self._sys_status()
                data, name = enc.sys_status(out, 0, drop, bad, health_clear=clear), "SYS_STATUS"
            elif msg_id == MSG_ESTIMATOR_STATUS:
                bits = fault_bits(self._bit.active_scopes)
                data = enc.estimator_status(
                    out, t_us, bits.estimator_set, bits.estimator_clear, bits.mag_ratio_floor
                )
                name = "ESTIMATOR_STATUS"
            else:
                return
        except NonFiniteOutput:
            self._counters["tx_nonfinite_skipped"] += 1
            return
        self._send(data, name)

    def _publish_mqtt(self, key: str, out: EstimatorOutput) -> None:
        if self.mqtt is None:
            return
        from mav_ahrs.io.mqtt import altitude_payload, attitude_payload

        if key == MQTT_ATTITUDE:
            self.mqtt.publish_nowait("attitude", attitude_payload(out))
        elif key == MQTT_ALTITUDE:
            self.mqtt.publish_nowait("altitude", altitude_payload(out))

    def _notice(self, out: EstimatorOutput) -> None:
        changed = out.flags ^ self._last_flags
        self._last_flags = out.flags
        if not changed:
            return
        if changed & VALIDITY:
            self._validity_pending = True
            self._validity_lost |= bool(changed & VALIDITY & ~out.flags)
            self.push_validity(out)
        for flag, on_text, off_text, severity in NOTICES:
            if not changed & flag:
                continue
            text = on_text if out.flags & flag else off_text
            if text:
                self._texts.send(severity, text)

    def push_validity(self, out: EstimatorOutput) -> None:
        """ESTIMATOR_STATUS and HEARTBEAT at once when a validity flag changed: a ground station must not
        go on trusting a solution for up to a health interval after it became invalid. A loss goes out
        at once (VALIDITY_LOSS_MIN_S apart at most), a gain after VALIDITY_PUSH_MIN_S; one held back
        goes out at a later sample (``_validity_pending``), so a flapping flag cannot flood the link."""
        if not self._validity_pending or self._encoder() is None:
            return
        now = time.monotonic()
        if now - self._last_validity_push < (
            VALIDITY_LOSS_MIN_S if self._validity_lost else VALIDITY_PUSH_MIN_S
        ):
            return
        self._validity_pending = self._validity_lost = False
        self._last_validity_push = now
        self._counters["validity_pushes"] += 1
        if self.intervals_s.get(MSG_ESTIMATOR_STATUS) is not None:
            self.emit(MSG_ESTIMATOR_STATUS, out)
        self._send(self._heartbeat(), "HEARTBEAT")

    # ------------------------------------------------------------------ commands
    def set_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: its MAV_RESULT."""
        if msg_id not in self.intervals_s:  # an MQTT schedule has a str key: not reachable from here
            return int(mavlink2.MAV_RESULT_DENIED)
        if interval_us == -1:
            self.intervals_s[msg_id] = None
        elif interval_us == 0:
            self.intervals_s[msg_id] = self._defaults[msg_id]
        elif interval_us > 0 and math.isfinite(interval_us):
            floor = MIN_INTERVAL_S.get(msg_id, MIN_SAMPLE_INTERVAL_S)
            self.intervals_s[msg_id] = min(max(interval_us * 1e-6, floor), 3600.0)
        else:
            return int(mavlink2.MAV_RESULT_DENIED)
        self.clock.restart(msg_id)
        log.info("message %d interval -> %s s", msg_id, self.intervals_s[msg_id])
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    def request_message(self, msg_id: int) -> int:
        """MAV_CMD_REQUEST_MESSAGE: its MAV_RESULT."""
        if msg_id == MSG_HEARTBEAT:
            assert self._encoder() is not None
            self._send(self._heartbeat(), "HEARTBEAT")
            return int(mavlink2.MAV_RESULT_ACCEPTED)
        if msg_id not in self.intervals_s:
            return int(mavlink2.MAV_RESULT_DENIED)
        self.emit(msg_id, self._estimator.output())
        return int(mavlink2.MAV_RESULT_ACCEPTED)
