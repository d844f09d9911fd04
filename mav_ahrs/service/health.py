"""Wall-clocked health: HEARTBEAT, SYS_STATUS, ESTIMATOR_STATUS and the MQTT health topic, and the
outage check (the IMU silent for STALE_AFTER_S of wall clock: nothing is valid while it lasts).

:class:`Liveness` is the input's wall-clock side (when the last IMU sample came) and our HEARTBEAT;
:class:`Health` the tasks that send on the wall clock so that silence shows.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Callable

from mav_ahrs.calibration.status import CalibrationStatus
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.health.bit import BitMonitor, FaultEvent, Severity
from mav_ahrs.health.selftest import SelfTest
from mav_ahrs.io.mavlink.encode import SYSTEM_STATUS_FOR as system_status_for
from mav_ahrs.io.mavlink.health_bits import fault_bits, uncalibrated_bits
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.mode_machine import ModeManager
from mav_ahrs.service.outputs import MSG_SYS_STATUS, WALL_CLOCKED, Outputs
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tx import EncoderRef, Send

STALE_AFTER_S = 0.5  # IMU silence (wall clock) after which every output says the solution is stale
HEALTH_POLL_S = 0.1  # the health task looks for staleness this often (outage flagged well within 1 s)
_VALID = HealthFlags.ATTITUDE_VALID | HealthFlags.HEADING_VALID | HealthFlags.ALTITUDE_VALID


class Liveness:
    def __init__(self, estimator: Estimator, encoder: EncoderRef, modes: ModeManager) -> None:
        self.estimator = estimator
        self._encoder = encoder
        self._modes = modes
        self.last_imu_wall: float | None = None

    def imu_seen(self) -> None:
        self.last_imu_wall = time.monotonic()

    def stale(self) -> bool:
        """The IMU stream has been silent for STALE_AFTER_S of wall clock (after its first sample)."""
        last = self.last_imu_wall
        return last is not None and time.monotonic() - last > STALE_AFTER_S

    def wall_output(self, with_aid_status: bool = True) -> EstimatorOutput:
        """The solution for the wall-clocked outputs: nothing is valid while the input is silent."""
        out = self.estimator.output(with_aid_status=with_aid_status)
        if self.stale() and out.flags & _VALID:
            out = dataclasses.replace(out, flags=out.flags & ~_VALID)
        return out

    def heartbeat_bytes(self) -> bytes:
        enc = self._encoder()
        assert enc is not None
        out = self.wall_output(with_aid_status=False)
        return enc.heartbeat(system_status_for(out.flags), int(self._modes.mode))


def drop_rate_centi_percent(counters: Counters, input_dropped: int) -> int:
    """SYS_STATUS drop_rate_comm: lost / (lost + received), in units of 0.01 %."""
    lost = counters["rx_seq_lost"] + input_dropped
    total = lost + counters["src_messages"]
    return min(int(10000 * lost / total), 10000) if total else 0


@dataclasses.dataclass(frozen=True)
class SysStatusFields:
    """SYS_STATUS's fields beside the solution, read when it is sent: the drop rate, the bad-data
    count, and the health bits cleared for an active fault or an uncalibrated sensor."""

    counters: Counters
    input_dropped: Callable[[], int]
    bit: BitMonitor
    calibration: Callable[[], CalibrationStatus]

    def __call__(self) -> tuple[int, int, int]:
        c = self.counters
        clear = fault_bits(self.bit.active_scopes).sys_status_clear
        clear |= uncalibrated_bits(self.calibration().uncalibrated)
        return drop_rate_centi_percent(c, self.input_dropped()), c["rx_bad_data"], clear


@dataclasses.dataclass(frozen=True)
class HealthSources:
    """What the MQTT health topic reports beside the solution."""

    counters: Callable[[], dict[str, int]]
    modes: ModeManager
    bit: BitMonitor
    selftest: SelfTest
    calibration: Callable[[], CalibrationStatus]


class Health:
    def __init__(
        self,
        liveness: Liveness,
        outputs: Outputs,
        *,
        heartbeat_hz: float,
        encoder: EncoderRef,
        send: Send,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
        sources: HealthSources,
    ) -> None:
        self.liveness = liveness
        self._outputs = outputs
        self._heartbeat_period = 1.0 / heartbeat_hz
        self._encoder = encoder
        self._send = send
        self._texts = texts
        self._events = events
        self._counters = counters
        self._sources = sources
        self._stale_reported = False

    def stale_check(self) -> bool:
        """An outage starts or ends: say so at once (HEARTBEAT, STATUSTEXT, fault log). True on a change."""
        stale = self.liveness.stale()
        if stale == self._stale_reported:
            return False
        self._stale_reported = stale
        silent_s = time.monotonic() - (self.liveness.last_imu_wall or 0.0)
        if stale:
            self._counters["input_stale"] += 1
        self._events.add(
            FaultEvent(
                "input_stale",
                int(Severity.CRITICAL if stale else Severity.INFO),
                "set" if stale else "cleared",
                self.liveness.estimator.output(with_aid_status=False).time_s,
                time.time(),
                1,
                {"silent_s": round(silent_s, 3)},
            )
        )
        if self._encoder() is not None:
            self._send(self.liveness.heartbeat_bytes(), "HEARTBEAT")
        text = "AHRS: no IMU input: solution stale" if stale else "AHRS: IMU input back"
        self._texts.send(2 if stale else 6, text, "stale")
        return True

    def health_tick(self) -> None:
        """SYS_STATUS, ESTIMATOR_STATUS and the MQTT health topic, once."""
        out = self.liveness.wall_output()
        outputs = self._outputs
        for msg_id in WALL_CLOCKED:
            if outputs.intervals_s.get(msg_id) is not None:
                outputs.emit(msg_id, out)
        if outputs.mqtt is not None:
            from mav_ahrs.io.mqtt import health_payload

            src = self._sources
            payload = health_payload(
                out,
                src.counters(),
                src.modes.mode.label,
                src.bit.active_summary() + src.selftest.active_faults(),
                calibration=src.calibration().as_dict(),
                selftest=src.selftest.summary(),
            )
            outputs.mqtt.publish_nowait("health", payload)

    async def heartbeat_task(self) -> None:
        while True:
            try:
                if self._encoder() is not None:
                    self._send(self.liveness.heartbeat_bytes(), "HEARTBEAT")
            except Exception as e:  # noqa: BLE001 - counted and logged; the next heartbeat comes anyway
                self._events.unexpected("heartbeat", e)
            await asyncio.sleep(self._heartbeat_period)

    async def health_task(self) -> None:
        next_tick = time.monotonic()
        while True:
            await asyncio.sleep(HEALTH_POLL_S)
            try:
                changed = self.stale_check()
                now = time.monotonic()
                interval = self._outputs.intervals_s.get(MSG_SYS_STATUS) or 1.0
                if changed or now >= next_tick:
                    next_tick = now + interval
                    self.health_tick()
            except Exception as e:  # noqa: BLE001 - counted and logged; the next tick comes anyway
                self._events.unexpected("health", e)
