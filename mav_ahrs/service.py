"""The asyncio service: autopilot MAVLink in, fused attitude and altitude out to ground stations and MQTT.

One deterministic sequence per received chunk: parse -> ingest (wire units -> SI, once) -> estimator
-> outputs that fall due *by sample time* (so latency is one IMU sample, and a replayed log gives
the same outputs). Heartbeat and health run on the wall clock so that silence is visible too.
Nothing queues without bound: links shed their oldest chunk when the loop falls behind.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import functools
import logging
import math
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs import mavparams, signing
from mav_ahrs.bit import BitLimits, BitMonitor, FaultEvent, Severity
from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.status import (
    NOT_CONFIGURED,
    CalibrationStatus,
    calibration_status,
)
from mav_ahrs.calibration.store import (
    CalibrationError,
    CalibrationRecord,
    load_calibration,
    save_calibration,
)
from mav_ahrs.config import ServiceConfig
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.wmm import geomagnetic_field
from mav_ahrs.io.ingest import Ingest, site_sample
from mav_ahrs.io.mavlink_out import SYSTEM_STATUS_FOR as system_status_for
from mav_ahrs.io.mavlink_out import NonFiniteOutput, OutputEncoder
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample, Position, Sample
from mav_ahrs.io.stream_requests import StreamRequester, reboot_count
from mav_ahrs.io.transports import Link, open_link
from mav_ahrs.magcal import COUNTERS as MAGCAL_COUNTERS
from mav_ahrs.magcal import MagCalLink
from mav_ahrs.modes import Mode, ModeChange, ModeManager, parse_key_hex
from mav_ahrs.pipeline import SampleClock, SamplePipeline, SiteHooks, Taps
from mav_ahrs.recorder import TlogRecorder
from mav_ahrs.selftest import SEVERITY as SELFTEST_SEVERITY
from mav_ahrs.selftest import ItemResult, SelfTest
from mav_ahrs.survey import Site, SiteLearner

log = logging.getLogger("mav_ahrs.service")

MSG_ATTITUDE_QUATERNION = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
MSG_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
MSG_ALTITUDE = mavlink2.MAVLINK_MSG_ID_ALTITUDE
MSG_AHRS2 = mavlink2.MAVLINK_MSG_ID_AHRS2
MSG_SYS_STATUS = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
MSG_ESTIMATOR_STATUS = mavlink2.MAVLINK_MSG_ID_ESTIMATOR_STATUS
MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
# MQTT topics have their own schedules (config rates), so a ground station's SET_MESSAGE_INTERVAL
# changes MAVLink only.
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
# A change of these pushes ESTIMATOR_STATUS and HEARTBEAT at once (Service._push_validity).
_VALIDITY = HealthFlags.ATTITUDE_VALID | HealthFlags.HEADING_VALID | HealthFlags.ALTITUDE_VALID
VALIDITY_PUSH_MIN_S = 0.2
VALIDITY_LOSS_MIN_S = 0.02
# Flag changes worth a STATUSTEXT (severity per MAV_SEVERITY).
_NOTICES: tuple[tuple[HealthFlags, str, str, int], ...] = (
    (HealthFlags.ATTITUDE_VALID, "AHRS: attitude valid", "AHRS: attitude INVALID", 2),
    (HealthFlags.HEADING_VALID, "AHRS: heading valid", "AHRS: heading invalid", 4),
    (HealthFlags.ALTITUDE_VALID, "AHRS: altitude valid", "AHRS: altitude invalid", 4),
    (HealthFlags.MAG_DISTURBED, "AHRS: mag disturbed, heading on gyro", "AHRS: mag ok", 4),
    (HealthFlags.TIME_JUMP, "AHRS: IMU time jump", "", 4),
    (HealthFlags.BAD_INPUT, "AHRS: bad sensor input rejected", "", 4),
)
STATUSTEXT_MIN_INTERVAL_S = 0.5
STALE_AFTER_S = 0.5  # IMU silence (wall clock) after which every output says the solution is stale
HEALTH_POLL_S = 0.1  # the health task looks for staleness this often (outage flagged well within 1 s)
_VALID = HealthFlags.ATTITUDE_VALID | HealthFlags.HEADING_VALID | HealthFlags.ALTITUDE_VALID
# Shortest intervals a command may ask for: the sample-clocked outputs at the IMU rate at most, the
# wall-clocked health messages at 10 Hz (a stranger once made SYS_STATUS 613/s).
MIN_INTERVAL_S = {MSG_SYS_STATUS: 0.1, MSG_ESTIMATOR_STATUS: 0.1}
MIN_SAMPLE_INTERVAL_S = 0.005
REPLY_BUCKET = 120.0  # reply messages (PARAM_VALUE, COMMAND_ACK) in a burst...
REPLY_RATE_HZ = 60.0  # ...and per second after: requests cannot be amplified without bound
PARAM_LIST_MIN_INTERVAL_S = 1.0
REPORT_INTERVAL_S = 10.0  # a named input rejection is fault-logged at most this often per kind
SIGNING_SAVE_S = 1.0  # the signing state is persisted at most this often (and before a write applies)
# Ingest rejections worth a fault-log row (named, counted): the clock and source checks.
REPORTED_INGEST = tuple(
    f"{s}_{e}"
    for s in ("imu", "mag", "baro")
    for e in ("time_invalid", "time_jump", "time_back", "two_clocks", "clock_changes", "reboots")
) + ("wrong_source", "wrong_component", "unsigned_refused", "source_changes", "boot_changes")
BIT_TEXT_QUEUE = 32  # built-in-test STATUSTEXTs waiting for the rate limit; the oldest is shed beyond


@dataclass
class ServiceStats:
    counters: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys(
            (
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
                *MAGCAL_COUNTERS,
            ),
            0,
        )
    )
    rx_by_type: dict[str, int] = field(default_factory=dict)
    tx_by_type: dict[str, int] = field(default_factory=dict)


class Service:
    """Composition root. ``await Service(cfg).run(stop_event)``."""

    def __init__(
        self, cfg: ServiceConfig, on_output: Callable[[EstimatorOutput], None] | None = None
    ) -> None:
        self.cfg = cfg
        # Modes and the pending parameter set (docs/params.md): pending values apply at power-on.
        self.modes = ModeManager(cfg.factory, parse_key_hex(cfg.factory_key_hex))
        self.pending_params: dict[str, float] = {}
        self._params_file_error: str | None = None
        if cfg.params_file is not None:
            try:
                self.pending_params = mavparams.load(cfg.params_file, cfg.estimator)
                cfg = dataclasses.replace(
                    cfg, estimator=mavparams.validate(cfg.estimator, self.pending_params)
                )
            except mavparams.ParamStoreError as e:
                self._params_file_error = str(e)
                log.error("params file refused, running on the configured values: %s", e)
        self.active_estimator_params = cfg.estimator
        # The calibration store: refused files leave us uncalibrated (flagged), never on garbage.
        self.calibration: CalibrationRecord | None = None
        self.calibration_error: CalibrationError | None = None
        if cfg.calibration_file is not None:
            try:
                self.calibration = load_calibration(cfg.calibration_file, cfg.sensor_id)
            except CalibrationError as e:
                self.calibration_error = e
                if cfg.calibration_required:
                    raise
                log.error("calibration refused, running uncalibrated: %s", e)
        corrector = Corrector() if self.calibration is None else Corrector.from_record(self.calibration)
        self.pending_calibration: CalibrationRecord | None = None  # CAL_* writes, in effect at power-on
        self.pipeline = self._sample_pipeline(cfg, corrector)  # its output clock: below, with the intervals
        self.ingest = Ingest(cfg.ingest)
        self.stats = ServiceStats()
        self.streams = StreamRequester(cfg.streams, cfg.ingest, time.monotonic())  # asks the autopilot
        # One signature verifier for every link (a frame replayed on another link is a replay), its
        # state next to the params file so that frames of an earlier session stay refused.
        self.signing: signing.SigningState | None = None
        if self.modes.key is not None:
            self.signing = signing.SigningState(self.modes.key, signing.state_file_for(cfg.params_file))
            self.ingest.require_signed = cfg.ingest.require_signed
        self._signing_saved = time.monotonic()
        self._last_imu_wall: float | None = None
        self._stale_reported = False
        self._reply_tokens = REPLY_BUCKET
        self._reply_wall = time.monotonic()
        self._param_list_wall = -math.inf
        self._reported: dict[str, tuple[int, float]] = {}  # ingest counter -> (value, wall) last logged
        self._unexpected_kinds: dict[str, int] = {}
        self.on_output = on_output
        self.magcal = MagCalLink(self)  # the MAVLink compass calibration (mav_ahrs/magcal.py)
        # One parser per link: a stream link (serial, TCP) delivers frames in pieces, and a shared parser
        # would splice another link's datagram into the middle of a half-received frame.
        self._parsers: dict[Link | None, Any] = {}
        self._encoder: OutputEncoder | None = None
        self._system_id: int | None = cfg.system_id
        self._inputs: list[Link] = []
        self._outputs: list[Link] = []
        self._mqtt: Any = None
        self.vehicle_armed = False
        mqtt_on = cfg.mqtt.url is not None
        self.intervals_s: dict[int | str, float | None] = {
            MSG_ATTITUDE_QUATERNION: 1.0 / cfg.rates.attitude_hz,
            MSG_ATTITUDE: 1.0 / cfg.rates.attitude_hz,
            MSG_ALTITUDE: 1.0 / cfg.rates.altitude_hz,
            MSG_AHRS2: 1.0 / cfg.rates.ahrs2_hz if cfg.rates.ahrs2_hz > 0 else None,  # off by default
            MSG_SYS_STATUS: 1.0 / cfg.rates.health_hz,
            MSG_ESTIMATOR_STATUS: 1.0 / cfg.rates.health_hz,
            MQTT_ATTITUDE: 1.0 / cfg.rates.attitude_hz if mqtt_on else None,
            MQTT_ALTITUDE: 1.0 / cfg.rates.altitude_hz if mqtt_on else None,
        }
        self._defaults = dict(self.intervals_s)
        self._clock = self.pipeline.clock = SampleClock(self.intervals_s, SAMPLE_CLOCKED)
        self._last_flags = HealthFlags.NONE
        self._last_validity_push = -math.inf
        self._validity_pending = self._validity_lost = False
        self._last_seq: dict[tuple[int, int], int] = {}
        self._started_wall = time.monotonic()
        # Built-in test: input checks per sample, the rest at faults.flush_hz; events -> STATUSTEXT + log.
        est = cfg.estimator
        self.bit = BitMonitor(
            BitLimits(
                gyro_full_scale_rad_s=est.gyro_range_rad_s,
                accel_full_scale_m_s2=est.accel_range_m_s2,
                time_jump_s=est.imu_max_dt_s,
            )
        )
        self.faultlog: Any = None  # mav_ahrs.faultlog.FaultLog, opened by run()
        self._fault_batch: list[FaultEvent] = []
        self._bit_texts: collections.deque[tuple[int, str]] = collections.deque(maxlen=BIT_TEXT_QUEUE)
        self.bit_text_min_interval_s = STATUSTEXT_MIN_INTERVAL_S
        self._last_text_wall: dict[str, float] = {}
        if self._params_file_error is not None:
            self.stats.counters["params_file_errors"] += 1
            self._lockout_event("params_file_refused", {"error": self._params_file_error})
        # Power-on (docs/calibration.md "At power-on"): the calibration state is announced and stays
        # visible; the self-test starts with run(); the site may come from the autopilot's GPS; a
        # recording waits for the mode decision.
        self._announce_calibration()
        self.selftest = SelfTest(cfg.selftest, self.bit.limits)
        self.recorder: TlogRecorder | None = None
        self._record_failure_reported = False
        if cfg.record_tlog is not None:
            self.recorder = TlogRecorder(cfg.record_tlog, int(cfg.record_max_mb * 1e6))

    # ------------------------------------------------------------------ lifecycle
    async def run(self, stop: asyncio.Event | None = None) -> None:
        stop = stop or asyncio.Event()
        cfg = self.cfg
        if cfg.mqtt.url is not None:  # a missing extra is the one start-up line, before any link opens
            from mav_ahrs.extras import require

            require("aiomqtt", "mqtt", "--mqtt (mqtt.url)")
        self.selftest.start()
        async with contextlib.AsyncExitStack() as stack:
            if cfg.faults.db is not None:
                from mav_ahrs.faultlog import FaultLog

                try:
                    self.faultlog = FaultLog(cfg.faults.db, cfg.faults.max_rows)
                except Exception:  # an unwritable log must not stop the AHRS: run, loudly, without it
                    self.stats.counters["faultlog_errors"] += 1
                    log.exception("fault log %s cannot be opened: running without it", cfg.faults.db)
                else:
                    stack.callback(self._close_faultlog)
            if self.recorder is not None:
                stack.callback(self._stop_recording)  # before the fault log closes: its events get written
            self._inputs = [await stack.enter_async_context(open_link(cfg.input, cfg.input_queue))]
            for text in cfg.outputs:
                self._outputs.append(await stack.enter_async_context(open_link(text, 64)))
            if cfg.mqtt.url is not None:
                from mav_ahrs.io.mqtt import MqttPublisher

                m = cfg.mqtt
                self._mqtt = await stack.enter_async_context(
                    MqttPublisher(
                        cfg.mqtt.url,
                        username=m.username,
                        password=m.password,
                        ca_file=m.ca_file,
                        insecure=m.insecure,
                        client_id=m.client_id,
                        queue_size=m.queue_size,
                    )
                )
            log.info("service up: input=%s outputs=%s mqtt=%s", cfg.input, list(cfg.outputs), cfg.mqtt.url)
            async with asyncio.TaskGroup() as tg:
                bodies: list[tuple[str, Callable[[], Any]]] = [
                    (f"receive {link.name}", functools.partial(self._receive, link))
                    for link in (*self._inputs, *self._outputs)
                ]
                bodies += [
                    ("heartbeat", self._heartbeat),
                    ("health", self._health),
                    ("bit", self._bit_task),
                    ("magcal", self.magcal.run),
                    ("streams", self._stream_requests),
                ]
                tasks = [tg.create_task(self._supervised(name, body), name=name) for name, body in bodies]
                await stop.wait()
                for task in tasks:
                    task.cancel()
        if self.signing is not None:
            self.signing.save()
        links = {link.name: link.counters for link in (*self._inputs, *self._outputs)}
        log.info(
            "service down: counters=%s estimator=%s ingest=%s links=%s",
            self.stats.counters,
            self.estimator.counters,
            self.ingest.counters,
            links,
        )

    async def _supervised(self, name: str, body: Callable[[], Any]) -> None:
        """Run a task body for good: what escapes it is counted, logged and fault-logged (once per
        kind), and the body starts again. No input can end the service."""
        while True:
            try:
                await body()
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self.unexpected(name, e)
                await asyncio.sleep(0.05)  # no hot loop if it fails at once again

    def unexpected(self, where: str, exc: BaseException) -> None:
        """An exception nobody expected: counted, logged with its traceback and written to the fault
        log the first time per kind (where + type), counted only after."""
        self.stats.counters["internal_errors"] += 1
        kind = f"{where}: {type(exc).__name__}"
        n = self._unexpected_kinds.get(kind, 0)
        self._unexpected_kinds[kind] = n + 1
        if n:
            log.debug("again (%d): %s: %s", n + 1, kind, exc)
            return
        log.error("unexpected error in %s (carrying on)", where, exc_info=exc)
        self._fault_batch.append(
            FaultEvent(
                "internal_error",
                int(Severity.ERROR),
                "occurrence",
                math.nan,
                time.time(),
                1,
                {"where": where, "error": f"{type(exc).__name__}: {exc}"[:200]},
            )
        )

    # ------------------------------------------------------------------ input path
    async def _receive(self, link: Link) -> None:
        async for chunk in link:
            self.feed_bytes(chunk, link)

    def feed_bytes(self, chunk: bytes, link: Link | None = None) -> None:
        """Parse one received chunk and run everything it makes due. Never raises on bad bytes."""
        try:
            parser = self._parser_for(link)
            if link is not None and link.datagrams:
                _reset_parser(parser)  # a datagram holds whole frames: damage cannot spill into the next
            messages = parser.parse_buffer(chunk) or []
        except Exception:  # pymavlink raises on some corrupt frames even when robust
            self.stats.counters["rx_bad_data"] += 1
            return
        rec = self.recorder
        for msg in messages:
            if rec is not None and rec.active and (link is None or link in self._inputs):
                if msg.get_type() != "BAD_DATA":
                    rec.frame(bytes(msg.get_msgbuf()))
            try:
                self._on_message(msg, link)
            except Exception as e:
                # One bad message must never take the service down: count it, log it, carry on.
                self.unexpected(f"handling {msg.get_type()}", e)

    def _parser_for(self, link: Link | None) -> Any:
        parser = self._parsers.get(link)
        if parser is None:
            parser = self._parsers[link] = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            # No key on the parser: signatures are checked once, by self.signing, for every link.
        return parser

    def _on_message(self, msg: Any, link: Link | None) -> None:
        c = self.stats.counters
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            c["rx_bad_data"] += 1
            return
        c["rx_messages"] += 1
        self.stats.rx_by_type[mtype] = self.stats.rx_by_type.get(mtype, 0) + 1
        if msg.get_msgbuf()[:1] == b"\xfe":
            c["rx_mavlink1"] += 1
        src = msg.get_srcSystem()
        now = time.monotonic()
        verdict = signing.UNSIGNED
        if self.signing is not None:
            verdict = self.signing.verdict(msg.get_msgbuf(), src, msg.get_srcComponent())
            c[verdict] += 1
        msg._ahrs_verdict = verdict  # read by the write and command checks
        signed = verdict == signing.ACCEPTED
        if mtype == "HEARTBEAT":
            self.ingest.feed(msg, now, signed)
            self._follow_source()
            if msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID and self.ingest.is_source(msg):
                self._count_source_seq(msg)
                self.streams.observe(msg, now)
                self._source_heartbeat(msg, signed)
            return
        if self.ingest.is_source(msg):
            self._count_source_seq(msg)
            self.streams.observe(msg, now)
        if mtype == "COMMAND_LONG":
            self._on_command(msg, link)
            return
        if mtype in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            self._on_param(msg, link)
            return
        for sample in self.ingest.feed(msg, now, signed):
            self.pipeline.push(sample)
        if mtype in SURVEY_MESSAGES and src == self._system_id:  # the site: only our own system's GPS
            site = site_sample(msg, _msg_time_s(msg))
            if site is not None:
                self.pipeline.push(site)
        self._follow_source()

    def _count_source_seq(self, msg: Any) -> None:
        """Sequence gaps of the sensor source only count messages lost upstream (radio, kernel buffer,
        our shedding): another sender's interleaved numbers cannot drive drop_rate_comm."""
        c = self.stats.counters
        c["src_messages"] += 1
        key = (msg.get_srcSystem(), msg.get_srcComponent())
        seq = msg.get_seq()
        last = self._last_seq.get(key)
        if last is not None:
            gap = (seq - last - 1) % 256
            if gap < 128:  # a larger "gap" is a duplicate or reordering, not loss
                c["rx_seq_lost"] += gap
        self._last_seq[key] = seq

    def _follow_source(self) -> None:
        """Without a configured system id we are a component of the source's system."""
        if self.cfg.system_id is not None:
            return
        sysid = self.ingest.locked_system
        if sysid is not None and sysid != self._system_id:
            self._system_id = sysid
            self._encoder = None
            self._last_seq.clear()

    def _source_heartbeat(self, msg: Any, signed: bool) -> None:
        """The source's arming state. In factory mode only a signed armed HEARTBEAT ends the session
        (anyone can send an unsigned one); an unsigned one suspends writes while it stands."""
        armed = bool(msg.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)
        self.vehicle_armed = armed
        # The vehicle-model aid (rotor drag) needs the airframe and whether its rotors push.
        self.pipeline.estimator.set_vehicle_type(int(msg.type))
        self.pipeline.estimator.set_armed(armed)
        was = self.modes.armed_unverified
        self._mode_changed(self.modes.vehicle_armed(armed, signed))
        if self.modes.armed_unverified and not was:
            self.stats.counters["factory_arm_unsigned"] += 1
            src = [msg.get_srcSystem(), msg.get_srcComponent()]
            self._lockout_event("factory_arm_unsigned", {"src": src})
            self._text(4, "AHRS: unsigned armed heartbeat: writes held")

    def _sample_pipeline(self, cfg: ServiceConfig, corrector: Corrector) -> SamplePipeline:
        """The one sample path (mav_ahrs/pipeline): the taps below, the calibration, the estimator, the
        site from the autopilot's GPS (the receiver's clock for its date if the autopilot sends none)."""
        return SamplePipeline(
            Estimator(cfg.estimator),
            corrector,
            taps=Taps(
                imu=self._tap_imu, mag=self._tap_mag, baro=self._tap_baro, imu_accepted=self._imu_accepted
            ),
            on_output=self._outputs_due,
            site=SiteLearner(cfg.estimator),
            site_hooks=SiteHooks(learned=self._site_learned, refused=self._site_refused),
            wall_clock=time.time,
        )

    @property
    def estimator(self) -> Estimator:
        return self.pipeline.estimator

    @property
    def corrector(self) -> Corrector:
        """The calibration correction in use (replaced when a compass calibration is accepted)."""
        return self.pipeline.corrector

    @corrector.setter
    def corrector(self, value: Corrector) -> None:
        self.pipeline.corrector = value

    def push_sample(self, sample: Sample) -> None:
        """One SI sample through the pipeline: the taps below, the calibration, the estimator."""
        self.pipeline.push(sample)

    # The BIT and the self-test judge the raw sample (saturation is a property of the sensor's
    # output); the estimator gets it calibrated.
    def _tap_imu(self, sample: ImuSample) -> None:
        self._last_imu_wall = time.monotonic()
        self.bit.imu(sample)
        if self.selftest.collecting:
            self.selftest.imu(sample)

    def _tap_mag(self, sample: MagSample) -> None:
        self.magcal.raw_sample(sample)  # the compass calibration fits raw, uncorrected readings
        self.bit.mag(sample)
        if self.selftest.collecting:
            self.selftest.mag(sample)

    def _tap_baro(self, sample: BaroSample) -> None:
        self.bit.baro(sample)
        if self.selftest.collecting:
            self.selftest.baro(sample)

    def _imu_accepted(self, sample: ImuSample) -> None:
        del sample
        if self.modes.mode is Mode.POWER_ON and self.estimator.aligned:
            self._mode_changed(self.modes.power_on_complete(self.vehicle_armed))

    # ------------------------------------------------------------------ outputs
    @property
    def encoder(self) -> OutputEncoder | None:
        if self._encoder is None and self._system_id is not None:
            self._encoder = OutputEncoder(self._system_id, self.cfg.component_id)
        return self._encoder

    def _outputs_due(self, out: EstimatorOutput, due: list[Any]) -> None:
        """The sample-clocked outputs the pipeline's clock made due at this IMU sample."""
        for msg_id in due:
            self._emit(msg_id, out)
        if self.on_output is not None:
            self.on_output(out)
        self._notice(out)
        self._push_validity(out)

    def _emit(self, msg_id: int | str, out: EstimatorOutput) -> None:
        if isinstance(msg_id, str):
            self._publish_mqtt(msg_id, out)
            return
        enc = self.encoder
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
                p = self.estimator.params
                data, name = enc.ahrs2(out, p.latitude_deg, p.longitude_deg), "AHRS2"
            elif msg_id == MSG_SYS_STATUS:
                data, name = (
                    enc.sys_status(
                        out,
                        0,
                        self._drop_rate_centi_percent(),
                        self.stats.counters["rx_bad_data"],
                        health_clear=self.bit.sys_status_clear | self.calibration_state.sys_status_clear,
                    ),
                    "SYS_STATUS",
                )
            elif msg_id == MSG_ESTIMATOR_STATUS:
                bit = self.bit
                data = enc.estimator_status(
                    out, t_us, bit.estimator_set, bit.estimator_clear, bit.mag_ratio_floor
                )
                name = "ESTIMATOR_STATUS"
            else:
                return
        except NonFiniteOutput:
            self.stats.counters["tx_nonfinite_skipped"] += 1
            return
        self._send(data, name)

    def _publish_mqtt(self, key: str, out: EstimatorOutput) -> None:
        if self._mqtt is None:
            return
        from mav_ahrs.io.mqtt import altitude_payload, attitude_payload

        if key == MQTT_ATTITUDE:
            self._mqtt.publish_nowait("attitude", attitude_payload(out))
        elif key == MQTT_ALTITUDE:
            self._mqtt.publish_nowait("altitude", altitude_payload(out))

    def _drop_rate_centi_percent(self) -> int:
        """SYS_STATUS drop_rate_comm: lost / (lost + received), in units of 0.01 %."""
        c = self.stats.counters
        lost = c["rx_seq_lost"] + sum(link.counters["rx_dropped"] for link in self._inputs)
        total = lost + c["src_messages"]
        return min(int(10000 * lost / total), 10000) if total else 0

    def _send(self, data: bytes, name: str) -> None:
        for link in self._outputs:
            link.send(data)
        if self.cfg.output_to_input:
            for link in self._inputs:
                link.send(data)
        self.stats.counters["tx_messages"] += 1
        self.stats.tx_by_type[name] = self.stats.tx_by_type.get(name, 0) + 1

    def _notice(self, out: EstimatorOutput) -> None:
        changed = out.flags ^ self._last_flags
        self._last_flags = out.flags
        if not changed:
            return
        if changed & _VALIDITY:
            self._validity_pending = True
            self._validity_lost |= bool(changed & _VALIDITY & ~out.flags)
            self._push_validity(out)
        for flag, on_text, off_text, severity in _NOTICES:
            if not changed & flag:
                continue
            text = on_text if out.flags & flag else off_text
            if text:
                self.statustext(severity, text)

    def _push_validity(self, out: EstimatorOutput) -> None:
        """ESTIMATOR_STATUS and HEARTBEAT at once when a validity flag changed: a ground station must not
        go on trusting a solution for up to a health interval after it became invalid. A loss goes out
        at once (VALIDITY_LOSS_MIN_S apart at most), a gain after VALIDITY_PUSH_MIN_S; one held back
        goes out at a later sample (``_validity_pending``), so a flapping flag cannot flood the link."""
        if not self._validity_pending or self.encoder is None:
            return
        now = time.monotonic()
        if now - self._last_validity_push < (
            VALIDITY_LOSS_MIN_S if self._validity_lost else VALIDITY_PUSH_MIN_S
        ):
            return
        self._validity_pending = self._validity_lost = False
        self._last_validity_push = now
        self.stats.counters["validity_pushes"] += 1
        if self.intervals_s.get(MSG_ESTIMATOR_STATUS) is not None:
            self._emit(MSG_ESTIMATOR_STATUS, out)
        self._send(self._heartbeat_bytes(), "HEARTBEAT")

    def statustext(
        self, severity: int, text: str, bucket: str = "notice", min_interval_s: float | None = None
    ) -> bool:
        """STATUSTEXT, rate-limited per bucket so a flapping flag cannot flood the link. True if sent."""
        now = time.monotonic()
        interval = STATUSTEXT_MIN_INTERVAL_S if min_interval_s is None else min_interval_s
        if now - self._last_text_wall.get(bucket, -math.inf) < interval:
            if bucket == "notice":
                self.stats.counters["statustext_suppressed"] += 1
            return False
        enc = self.encoder
        if enc is None:
            return False
        self._last_text_wall[bucket] = now
        self.stats.counters["statustext"] += 1
        self._send(enc.statustext(severity, text), "STATUSTEXT")
        return True

    # ------------------------------------------------------------------ built-in test
    def bit_tick(self) -> list[FaultEvent]:
        """The low-rate checks, then route the new events: STATUSTEXT queue and the fault-log batch."""
        est = self.estimator
        self.bit.tick(est.output(), est.covariance, est.counters)
        events = self.bit.drain()
        self.stats.counters["bit_events"] += len(events)
        for e in events:
            if e.event == "set":
                self._bit_texts.append((e.severity, f"AHRS BIT: {e.name} FAULT"))
            elif e.event == "cleared":
                self._bit_texts.append((int(Severity.INFO), f"AHRS BIT: {e.name} ok"))
        self._fault_batch.extend(events)
        self.send_bit_texts()
        return events

    def send_bit_texts(self) -> None:
        """As many queued BIT STATUSTEXTs as the BIT bucket's rate limit allows (its own bucket)."""
        while self._bit_texts:
            severity, text = self._bit_texts[0]
            if not self.statustext(severity, text, "bit", self.bit_text_min_interval_s):
                return
            self._bit_texts.popleft()

    def input_tick(self) -> None:
        """Named input rejections (clock and source checks) to the fault log, at most once per kind per
        REPORT_INTERVAL_S; a second clock also as a STATUSTEXT; the signing state to disk."""
        now = time.monotonic()
        counters = self.ingest.counters
        for name in REPORTED_INGEST:
            value = counters.get(name, 0)
            seen, last = self._reported.get(name, (0, -math.inf))
            if value > seen and now - last >= REPORT_INTERVAL_S:
                self._reported[name] = (value, now)
                self._lockout_event(f"input_{name}", {"count": value - seen, "total": value})
                if name.endswith("_two_clocks"):
                    self._queue_text(3, f"AHRS: 2nd clock on {name.split('_')[0]} stream refused")
                elif name == "source_changes":
                    self._queue_text(4, "AHRS: sensor source changed")
        sig = self.signing
        if sig is not None and now - self._signing_saved >= SIGNING_SAVE_S:
            self._signing_saved = now
            sig.save()

    def take_fault_batch(self) -> list[FaultEvent]:
        batch, self._fault_batch = self._fault_batch, []
        return batch

    def _write_faults(self, batch: list[FaultEvent]) -> None:
        try:
            self.stats.counters["faultlog_rows"] += self.faultlog.write(batch)
        except Exception:
            self.stats.counters["faultlog_errors"] += 1
            log.exception("fault log write failed (%d events lost)", len(batch))

    def flush_faults(self) -> None:
        """Write the pending events now (synchronously)."""
        batch = self.take_fault_batch()
        if batch and self.faultlog is not None:
            self._write_faults(batch)

    def _close_faultlog(self) -> None:
        self.bit_tick()
        self.flush_faults()
        self.faultlog.close()

    async def _bit_task(self) -> None:
        period = 1.0 / self.cfg.faults.flush_hz
        while True:
            await asyncio.sleep(period)
            try:
                self.bit_tick()
                self.power_on_tick()
                self.input_tick()
            except Exception as e:  # counted and logged; the batch below is still written
                self.unexpected("bit", e)
            batch = self.take_fault_batch()
            if batch and self.faultlog is not None:
                # SQLite commits off the loop: a slow disk must not stall the sample path.
                await asyncio.to_thread(self._write_faults, batch)

    async def _heartbeat(self) -> None:
        period = 1.0 / self.cfg.rates.heartbeat_hz
        while True:
            try:
                if self.encoder is not None:
                    self._send(self._heartbeat_bytes(), "HEARTBEAT")
            except Exception as e:  # counted and logged; the next heartbeat comes anyway
                self.unexpected("heartbeat", e)
            await asyncio.sleep(period)

    async def _stream_requests(self) -> None:
        """Ask the autopilot for our input streams, over the input links (mav_ahrs/io/stream_requests.py)."""
        while True:
            await asyncio.sleep(0.1)
            enc = self.encoder
            if enc is not None:
                self.streams.own = (enc.system_id, enc.component_id)
            for msg in self.streams.poll(time.monotonic(), reboot_count(self.ingest.counters)):
                if enc is None:
                    continue
                data = enc._pack(msg)
                for link in self._inputs:
                    link.send(data)
                self.stats.counters["stream_requests"] += 1

    async def _health(self) -> None:
        next_tick = time.monotonic()
        while True:
            await asyncio.sleep(HEALTH_POLL_S)
            try:
                changed = self.stale_check()
                now = time.monotonic()
                interval = self.intervals_s.get(MSG_SYS_STATUS) or 1.0
                if changed or now >= next_tick:
                    next_tick = now + interval
                    self.health_tick()
            except Exception as e:  # counted and logged; the next tick comes anyway
                self.unexpected("health", e)

    def stale_check(self) -> bool:
        """An outage starts or ends: say so at once (HEARTBEAT, STATUSTEXT, fault log). True on a change."""
        stale = self.stale()
        if stale == self._stale_reported:
            return False
        self._stale_reported = stale
        silent_s = time.monotonic() - (self._last_imu_wall or 0.0)
        if stale:
            self.stats.counters["input_stale"] += 1
        self._fault_batch.append(
            FaultEvent(
                "input_stale",
                int(Severity.CRITICAL if stale else Severity.INFO),
                "set" if stale else "cleared",
                self.estimator.output(with_aid_status=False).time_s,
                time.time(),
                1,
                {"silent_s": round(silent_s, 3)},
            )
        )
        if self.encoder is not None:
            self._send(self._heartbeat_bytes(), "HEARTBEAT")
        text = "AHRS: no IMU input: solution stale" if stale else "AHRS: IMU input back"
        self.statustext(2 if stale else 6, text, "stale")
        return True

    def health_tick(self) -> None:
        """SYS_STATUS, ESTIMATOR_STATUS and the MQTT health topic, once."""
        out = self.wall_output()
        for msg_id in WALL_CLOCKED:
            if self.intervals_s.get(msg_id) is not None:
                self._emit(msg_id, out)
        if self._mqtt is not None:
            from mav_ahrs.io.mqtt import health_payload

            counters = {**self.stats.counters, **self.estimator.counters, **self.ingest.counters}
            payload = health_payload(
                out,
                counters,
                self.modes.mode.label,
                self.bit.active_summary() + self.selftest.active_faults(),
                calibration=self.calibration_state.as_dict(),
                selftest=self.selftest.summary(),
            )
            self._mqtt.publish_nowait("health", payload)

    # ------------------------------------------------------------------ power-on: calibration, self-test, GPS
    @property
    def calibration_state(self) -> CalibrationStatus:
        """Computed on use: a calibration replaced at run time shows at once."""
        return calibration_status(self.cfg.calibration_file, self.calibration, self.calibration_error)

    def _queue_text(self, severity: int, text: str) -> None:
        """A STATUSTEXT that must not be lost: queued until a ground station can be addressed."""
        self._bit_texts.append((severity, text))
        self.send_bit_texts()

    def _announce_calibration(self) -> None:
        st = self.calibration_state
        c = self.stats.counters
        self._queue_text(*st.statustext())
        if st.uncalibrated:
            c["uncalibrated"] += 1
        if not st.ok and st.reason != NOT_CONFIGURED:
            c["calibration_refused"] += 1
            self._lockout_event(
                "calibration_refused", {"reason": st.reason, "file": st.file, "error": st.message}
            )
        elif st.uncalibrated:
            self._lockout_event("uncalibrated", {"reason": st.reason, "sensors": list(st.uncalibrated)})
        if st.ok:
            log.info("%s; uncalibrated: %s", st.message, ", ".join(st.uncalibrated) or "none")
        else:
            log.warning("running uncalibrated (%s): %s", st.reason, st.message)

    def power_on_tick(self) -> None:
        """The self-test verdict when due, and the recording's flush (from the bit task, 5 Hz)."""
        try:
            results = self.selftest.poll(self._selftest_calibration(), self._selftest_faultlog())
            if results is not None:
                self._report_selftest(results)
        except Exception:  # the self-test must never take the service down
            self.stats.counters["internal_errors"] += 1
            log.exception("self-test")
        rec = self.recorder
        if rec is not None:
            rec.tick()
            self.stats.counters["record_frames"] = rec.records
            if rec.state == "failed" and not self._record_failure_reported:
                self._record_failed()

    def _selftest_calibration(self) -> tuple[bool | None, str]:
        st = self.calibration_state
        if st.reason == NOT_CONFIGURED:
            return None, "not configured"
        return (True, "loaded") if st.ok else (False, f"refused: {st.reason}")

    def _selftest_faultlog(self) -> tuple[bool | None, str]:
        if self.cfg.faults.db is None:
            return None, "disabled"
        if self.faultlog is None:
            return False, "cannot be opened"
        if self.stats.counters["faultlog_errors"]:
            return False, "write errors"
        return True, "writable"

    def _report_selftest(self, results: list[ItemResult]) -> None:
        t = self.estimator.output(with_aid_status=False).time_s
        now = time.time()
        failed = [r for r in results if r.ok is False]
        for r in failed:
            self.stats.counters["selftest_failed"] += 1
            sev = int(SELFTEST_SEVERITY[r.name])
            detail = {"reason": r.reason, **r.detail}
            self._fault_batch.append(FaultEvent(r.fault_name, sev, "set", t, now, 1, detail))
            self._queue_text(sev, f"AHRS: selftest {r.name} FAIL: {r.reason}"[:50])
            log.warning("self-test %s FAILED: %s %s", r.name, r.reason, r.detail)
        summary = self.selftest.summary()
        sev = int(Severity.WARNING if failed else Severity.INFO)
        self._fault_batch.append(FaultEvent("selftest", sev, "occurrence", t, now, len(failed), summary))
        if failed:
            self._queue_text(sev, f"AHRS: selftest FAIL: {' '.join(r.name for r in failed)}"[:50])
        else:
            self._queue_text(sev, "AHRS: selftest pass")
        log.info("self-test %s: %s", self.selftest.state, {r.name: r.reason for r in results})

    def _site_learned(self, site: Site, fix: Position) -> None:
        """The pipeline took a site from the autopilot's GPS (mav_ahrs/survey.py): counted, logged, texted."""
        self.stats.counters["site_learned"] += 1
        p = self.estimator.params
        decl = p.declination_deg
        if decl is None:  # the same WMM call as set_site's, for the text and the log
            fm = geomagnetic_field(site.latitude_deg, site.longitude_deg, site.altitude_m, site.decimal_year)
            decl = fm.declination_deg
        log.info(
            "site from %s: lat %.5f lon %.5f alt %.0f m, %.3f: declination %+.2f deg",
            fix.source,
            site.latitude_deg,
            site.longitude_deg,
            site.altitude_m,
            site.decimal_year,
            decl,
        )
        self._queue_text(
            6, f"AHRS: site from GPS {site.latitude_deg:.2f} {site.longitude_deg:.2f} decl {decl:+.1f}"
        )

    def _site_refused(self, site: Site, e: ValueError) -> None:
        log.warning("site from %s not used: %s", site.source, e)

    def _recording_for_mode(self) -> None:
        """Factory mode starts the recording (with what power-on held); any other mode refuses or ends it."""
        rec = self.recorder
        if rec is None or not rec.active:
            return
        if self.modes.mode is Mode.FACTORY and rec.state == "pending":
            if rec.start():
                log.info("recording every received frame to %s", rec.path)
                self._queue_text(6, "AHRS: recording tlog (factory mode)")
            return
        if self.modes.mode is Mode.FACTORY:
            return
        if rec.state == "pending":
            rec.refuse(f"{self.modes.mode.label} mode")
            self.stats.counters["record_refused"] += 1
            self._lockout_event("record_refused", {"file": rec.path, "reason": rec.reason})
            self._queue_text(4, f"AHRS: record refused ({self.modes.mode.label} mode)")
            log.warning("recording to %s refused: factory mode only (mode is %s)", rec.path, rec.reason)
        else:
            rec.stop("factory mode left")
            self._queue_text(4, "AHRS: recording stopped: factory mode left")
            log.warning("recording to %s stopped: factory mode left (%d frames)", rec.path, rec.records)

    def _record_failed(self) -> None:
        rec = self.recorder
        assert rec is not None
        self._record_failure_reported = True
        self.stats.counters["record_errors"] += 1
        self._fault_batch.append(
            FaultEvent(
                "record_io_error",
                int(Severity.ERROR),
                "occurrence",
                math.nan,
                time.time(),
                1,
                {"file": rec.path, "reason": rec.reason, "frames": rec.records},
            )
        )
        self._queue_text(3, "AHRS: recording stopped: I/O error")

    def _stop_recording(self) -> None:
        rec = self.recorder
        if rec is None:
            return
        rec.stop("shutdown")
        self.stats.counters["record_frames"] = rec.records
        if rec.state == "failed" and not self._record_failure_reported:
            self._record_failed()
        log.info(
            "recording %s: %s (%d frames, %d bytes)", rec.path, rec.state, rec.records, rec.bytes_written
        )

    # ------------------------------------------------------------------ commands
    def _on_command(self, msg: Any, link: Link | None) -> None:
        c = self.stats.counters
        # A compass calibration broadcast to every component (MAVProxy's `magcal start` sends it so) is
        # ours too, but only in factory mode: in normal use it is the autopilot's, and not ours to deny.
        broadcast_cal = (
            msg.target_component == 0 and msg.command in MAG_CAL_COMMANDS and self.modes.mode is Mode.FACTORY
        )
        if (
            self._system_id is None
            or msg.target_system != self._system_id
            or (msg.target_component != self.cfg.component_id and not broadcast_cal)
        ):
            c["commands_not_for_us"] += 1
            return
        c["commands_for_us"] += 1
        enc = self.encoder
        assert enc is not None
        result = mavlink2.MAV_RESULT_UNSUPPORTED
        param1_ok = math.isfinite(msg.param1) and 0 <= msg.param1 < 1 << 24
        if (
            msg.command in (mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE)
            and not param1_ok
        ):
            result = mavlink2.MAV_RESULT_DENIED  # NaN or absurd message id: refuse, don't raise
        elif msg.command in OUTPUT_COMMANDS and not self._command_authorized(msg):
            result = mavlink2.MAV_RESULT_DENIED
        elif msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(msg.param1), float(msg.param2))
        elif msg.command == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            result = self._request_message(int(msg.param1))
        elif msg.command in CALIBRATION_COMMANDS:
            result = self._calibration_command(msg)
        ack = enc.command_ack(msg.command, result, msg.get_srcSystem(), msg.get_srcComponent())
        self._reply(ack, "COMMAND_ACK", link)

    def _command_authorized(self, msg: Any) -> bool:
        """Output-changing commands: signed when a key is set, else from a configured ground station."""
        if self.signing is not None:
            ok = getattr(msg, "_ahrs_verdict", signing.UNSIGNED) == signing.ACCEPTED
        else:
            ok = msg.get_srcSystem() in self.cfg.ingest.gcs_systems
        if not ok:
            self.stats.counters["command_unauthorized"] += 1
            self._report_once(
                "command_unauthorized",
                {"command": int(msg.command), "src": [msg.get_srcSystem(), msg.get_srcComponent()]},
            )
        return ok

    def _report_once(self, name: str, detail: dict[str, Any]) -> None:
        """A fault-log occurrence, at most once per REPORT_INTERVAL_S per name."""
        now = time.monotonic()
        count, last = self._reported.get(name, (0, -math.inf))
        if now - last >= REPORT_INTERVAL_S:
            self._reported[name] = (count, now)
            self._lockout_event(name, detail)

    def _reply(self, data: bytes, name: str, link: Link | None, cost: int = 1) -> bool:
        """Replies go where every output goes (the configured outputs), never back to whatever address
        sent the request (no reflection), and within a rate budget (no amplification)."""
        del link  # where the request came from does not decide where the answer goes
        now = time.monotonic()
        self._reply_tokens = min(REPLY_BUCKET, self._reply_tokens + (now - self._reply_wall) * REPLY_RATE_HZ)
        self._reply_wall = now
        if self._reply_tokens < cost:
            self.stats.counters["reply_rate_limited"] += 1
            return False
        self._reply_tokens -= cost
        self._send(data, name)
        return True

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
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
        self._clock.restart(msg_id)
        log.info("message %d interval -> %s s", msg_id, self.intervals_s[msg_id])
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    def _request_message(self, msg_id: int) -> int:
        if msg_id == MSG_HEARTBEAT:
            enc = self.encoder
            assert enc is not None
            self._send(self._heartbeat_bytes(), "HEARTBEAT")
            return int(mavlink2.MAV_RESULT_ACCEPTED)
        if msg_id not in self.intervals_s:
            return int(mavlink2.MAV_RESULT_DENIED)
        self._emit(msg_id, self.estimator.output())
        return int(mavlink2.MAV_RESULT_ACCEPTED)

    # ------------------------------------------------------------------ modes and parameters
    def stale(self) -> bool:
        """The IMU stream has been silent for STALE_AFTER_S of wall clock (after its first sample)."""
        last = self._last_imu_wall
        return last is not None and time.monotonic() - last > STALE_AFTER_S

    def wall_output(self, with_aid_status: bool = True) -> EstimatorOutput:
        """The solution for the wall-clocked outputs: nothing is valid while the input is silent."""
        out = self.estimator.output(with_aid_status=with_aid_status)
        if self.stale() and out.flags & _VALID:
            out = dataclasses.replace(out, flags=out.flags & ~_VALID)
        return out

    def _heartbeat_bytes(self) -> bytes:
        enc = self.encoder
        assert enc is not None
        out = self.wall_output(with_aid_status=False)
        return enc.heartbeat(system_status_for(out.flags), int(self.modes.mode))

    def _mode_changed(self, change: ModeChange | None) -> None:
        if change is None:
            return
        log.warning("mode -> %s (%s)", change.mode.label, change.reason)
        if self.recorder is not None:
            self._recording_for_mode()
        if change.refused:
            self.stats.counters["mode_factory_refused"] += 1
            self._lockout_event("factory_refused", {"reason": change.reason})
        self._text(4 if change.refused else 6, f"AHRS: {change.reason}")

    def _text(self, severity: int, text: str) -> None:
        """A mode/lockout STATUSTEXT, rate-limited per text: one refusal cannot hide another."""
        self.statustext(severity, text, bucket=f"mode:{text}")

    def _lockout_event(self, name: str, detail: dict[str, Any]) -> None:
        """An occurrence for the fault log (written with the BIT batch)."""
        self._fault_batch.append(
            FaultEvent(
                name=name,
                severity=int(Severity.WARNING),
                event="occurrence",
                t_s=math.nan,
                wall_s=time.time(),
                count=1,
                detail={"mode": self.modes.mode.label, **detail},
            )
        )

    def _write_rejected(self, msg: Any, what: str) -> str | None:
        """Why a parameter/calibration write is refused (counted, logged, texted), or None if allowed."""
        c = self.stats.counters
        detail = {"what": what, "src": [msg.get_srcSystem(), msg.get_srcComponent()]}
        if self.modes.mode is Mode.FACTORY and self.modes.armed_unverified:
            key, text, reason = "param_set_locked", "AHRS: writes held (armed heartbeat)", "armed"
        elif not self.modes.writes_allowed:
            key, text = ("param_set_locked", "AHRS: params locked (normal mode)")
            if what != "PARAM_SET":
                key, text = ("calibration_denied", "AHRS: calibration locked (normal mode)")
            reason = "locked"
        else:
            signed_frame = bool(msg.get_msgbuf()[2] & mavlink2.MAVLINK_IFLAG_SIGNED) if _is_v2(msg) else False
            verdict = getattr(msg, "_ahrs_verdict", signing.UNSIGNED)
            if verdict == signing.ACCEPTED:
                if self.signing is not None:
                    self.signing.save()  # before the write applies: after a restart it is a replay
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
        c[key] += 1
        self._lockout_event(f"lockout_{reason}", detail)
        self._text(4, text)
        return reason

    def _calibration_command(self, msg: Any) -> int:
        if self._write_rejected(msg, f"COMMAND_LONG {msg.command}") is not None:
            return int(mavlink2.MAV_RESULT_DENIED)
        return self.magcal.command(msg)  # PREFLIGHT_CALIBRATION: UNSUPPORTED there

    def param_value(self, index: int) -> float:
        """The reported value: what will be in effect after the next power-on (pending if written)."""
        spec = mavparams.TABLE[index]
        if isinstance(spec, mavparams.CalParamSpec):
            return mavparams.cal_values(self.pending_calibration or self.calibration)[spec.name]
        if spec.name in self.pending_params:
            return self.pending_params[spec.name]
        return float(getattr(self.active_estimator_params, spec.field))

    def _param_value_bytes(self, index: int) -> bytes:
        enc = self.encoder
        assert enc is not None
        spec = mavparams.TABLE[index]
        m = enc.mav.param_value_encode(
            spec.name.encode(),
            self.param_value(index),
            mavlink2.MAV_PARAM_TYPE_REAL32,
            len(mavparams.TABLE),
            index,
        )
        return enc._pack(m)

    def _on_param(self, msg: Any, link: Link | None) -> None:
        c = self.stats.counters
        mtype = msg.get_type()
        ours = self._system_id is not None and msg.target_system == self._system_id
        component = msg.target_component
        # Reads may be broadcast to every component (0); writes must name us.
        if not ours or not (component == self.cfg.component_id or (component == 0 and mtype != "PARAM_SET")):
            return
        if mtype == "PARAM_REQUEST_LIST":
            now = time.monotonic()
            if now - self._param_list_wall < PARAM_LIST_MIN_INTERVAL_S:
                c["reply_rate_limited"] += 1  # a list takes a while to read: one per second is plenty
                return
            self._param_list_wall = now
            c["param_reads"] += 1
            n = len(mavparams.TABLE)
            if self._reply(self._param_value_bytes(0), "PARAM_VALUE", link, cost=n):  # the list's budget
                for i in range(1, n):
                    self._send(self._param_value_bytes(i), "PARAM_VALUE")
            return
        name = _param_name(msg.param_id)
        if mtype == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            index: int | None = msg.param_index if msg.param_index < len(mavparams.TABLE) else None
        else:
            index = mavparams.INDEX.get(name)
        if index is None:
            c["param_unknown"] += 1  # the protocol's answer to an unknown parameter is silence
            return
        if mtype == "PARAM_SET":
            self._param_set(msg, index)
        else:
            c["param_reads"] += 1
        self._reply(self._param_value_bytes(index), "PARAM_VALUE", link)

    def _param_set(self, msg: Any, index: int) -> None:
        """Apply a PARAM_SET to the pending set if allowed; the caller answers with the PARAM_VALUE."""
        name = mavparams.TABLE[index].name
        if self._write_rejected(msg, "PARAM_SET") is not None:
            return
        if isinstance(mavparams.TABLE[index], mavparams.CalParamSpec):
            self._cal_param_set(name, float(msg.param_value))
            return
        c = self.stats.counters
        pending = {**self.pending_params, name: float(msg.param_value)}
        try:
            mavparams.validate(self.active_estimator_params, pending)
            if self.cfg.params_file is not None:
                mavparams.save(self.cfg.params_file, pending)
        except (ValueError, OSError) as e:
            self._param_refused("param_set_invalid", name, str(e), f"AHRS: {name} not set")
            return
        self.pending_params = pending
        c["param_set_accepted"] += 1
        log.info("PARAM_SET %s = %r (pending: applies at the next power-on)", name, pending[name])
        self._text(6, f"AHRS: {name} set, applies at power-on"[:50])

    def _param_refused(self, key: str, name: str, error: str, text: str) -> None:
        """A PARAM_SET that is allowed but not taken: counted, fault-logged, texted, logged."""
        self.stats.counters[key] += 1
        self._lockout_event(key, {"param": name, "error": error})
        self._text(4, text[:50])
        log.warning("PARAM_SET %s refused: %s", name, error)

    def _cal_param_set(self, name: str, value: float) -> None:
        """A CAL_* write: the changed record saved atomically to the calibration store, loaded at power-on."""
        c = self.stats.counters
        path, err = self.cfg.calibration_file, self.calibration_error
        why = None
        if path is None:
            why = "no calibration file"
        elif err is not None and err.reason != "missing":
            why = f"file refused ({err.reason})"  # never overwrite it (corrupt, another sensor's)
        if path is None or why is not None:
            self._param_refused("param_set_no_store", name, why or "", f"AHRS: {name} not set: {why}")
            return
        sensor_id = self.cfg.sensor_id or mavparams.DEFAULT_SENSOR_ID
        date = time.strftime("%Y-%m-%d", time.gmtime())
        try:
            record = mavparams.cal_set(
                self.pending_calibration or self.calibration, name, value, sensor_id=sensor_id, date=date
            )
            save_calibration(path, record)
        except (ValueError, OSError) as e:
            self._param_refused("param_set_invalid", name, str(e), f"AHRS: {name} not set")
            return
        self.pending_calibration = record
        c["param_set_accepted"] += 1
        log.info("PARAM_SET %s = %r written to %s (applies at the next power-on)", name, value, path)
        self._text(6, f"AHRS: {name} set, applies at power-on"[:50])


SURVEY_MESSAGES = frozenset(("GLOBAL_POSITION_INT", "GPS_RAW_INT", "SYSTEM_TIME"))
MAG_CAL_COMMANDS = frozenset(
    (
        mavlink2.MAV_CMD_DO_START_MAG_CAL,
        mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL,
        mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL,
    )
)
CALIBRATION_COMMANDS = frozenset(
    (
        mavlink2.MAV_CMD_DO_START_MAG_CAL,
        mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL,
        mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL,
        mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION,
    )
)


OUTPUT_COMMANDS = frozenset((mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink2.MAV_CMD_REQUEST_MESSAGE))


def _is_v2(msg: Any) -> bool:
    return bool(msg.get_msgbuf()[:1] == bytes((mavlink2.PROTOCOL_MARKER_V2,)))


def _msg_time_s(msg: Any) -> float:
    """A message's own time stamp in seconds (for the record only; NaN if it has none)."""
    boot_ms = getattr(msg, "time_boot_ms", None)
    if boot_ms is not None:
        return float(boot_ms) * 1e-3
    usec = getattr(msg, "time_usec", None)
    return float(usec) * 1e-6 if usec is not None else math.nan


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


def _reset_parser(parser: Any) -> None:
    """Drop any partial frame (pymavlink's own start-of-stream state)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False


def install_signal_handlers(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)


async def run_service(cfg: ServiceConfig) -> Service:
    service = Service(cfg)
    stop = asyncio.Event()
    install_signal_handlers(stop)
    await service.run(stop)
    return service
