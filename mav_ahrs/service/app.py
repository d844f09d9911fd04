"""The asyncio service: autopilot MAVLink in, fused attitude and altitude out to ground stations and MQTT.

This is the composition root. It builds the parts (each handed its ports, none of them importing
this module), owns the links, the TaskGroup of named, supervised tasks, and the shutdown. A sample
goes its one way without coming back here: link -> :class:`Inbound` (parse, verdict, ingest) ->
:class:`SamplePipeline` (taps, calibration, estimator, output clock) -> :class:`Outputs` -> links.
Heartbeat and health run on the wall clock (:class:`Health`) so that silence is visible too.
Nothing queues without bound: links shed their oldest chunk when the loop falls behind.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import logging
import signal
import time
from collections.abc import Callable
from typing import Any

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.store import CalibrationRecord
from mav_ahrs.config import ServiceConfig
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.health.bit import BitLimits, BitMonitor
from mav_ahrs.health.selftest import SelfTest
from mav_ahrs.io.mavlink import signing
from mav_ahrs.io.mavlink.decode import Ingest
from mav_ahrs.io.stream_requests import StreamRequester
from mav_ahrs.io.transports import open_link
from mav_ahrs.pipeline import SamplePipeline, SiteHooks
from mav_ahrs.pipeline.site import SiteLearner
from mav_ahrs.service.commands import Commands
from mav_ahrs.service.event_loop import running_loop_name
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.faults import FaultRouting
from mav_ahrs.service.health import Health, HealthSources, Liveness, SysStatusFields
from mav_ahrs.service.inbound import Handlers, Inbound
from mav_ahrs.service.magcal import COUNTERS as MAGCAL_COUNTERS
from mav_ahrs.service.magcal import MagCalLink, MagCalPorts
from mav_ahrs.service.mode_machine import ModeManager, parse_key_hex
from mav_ahrs.service.modes import ModeControl
from mav_ahrs.service.outputs import Outputs
from mav_ahrs.service.params import ParamProtocol, load_pending
from mav_ahrs.service.power_on import CalibrationSlot, PowerOn
from mav_ahrs.service.recording import Recording
from mav_ahrs.service.stats import SERVICE_COUNTERS, ServiceStats
from mav_ahrs.service.surface import ServiceSurface
from mav_ahrs.service.taps import service_taps
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tlog_recorder import TlogRecorder
from mav_ahrs.service.tx import Transmitter

log = logging.getLogger("mav_ahrs.service")


class Service(ServiceSurface):
    """Composition root. ``await Service(cfg).run(stop_event)``."""

    def __init__(
        self, cfg: ServiceConfig, on_output: Callable[[EstimatorOutput], None] | None = None
    ) -> None:
        # Modes and the pending parameter set (docs/params.md): pending values apply at power-on.
        self.modes = ModeManager(cfg.factory, parse_key_hex(cfg.factory_key_hex))
        cfg, pending, params_error = load_pending(cfg)
        self.cfg = cfg
        # The calibration store: refused files leave us uncalibrated (flagged), never on garbage.
        self.calibration_slot = CalibrationSlot.load(cfg)
        self.stats = ServiceStats(dict.fromkeys((*SERVICE_COUNTERS, *MAGCAL_COUNTERS), 0))
        self.tx = Transmitter(cfg.system_id, cfg.component_id, cfg.output_to_input, self.stats)
        self.texts = StatusTexts(self.tx.get_encoder, self.tx.send, self.stats.counters)
        self.events = FaultEvents(self.stats.counters, lambda: self.modes.mode.label)
        self._build_sensing()
        self._build_writes(pending)
        self._build_outputs(on_output)
        self._build_power_on(params_error)
        self._wire_pipeline()
        self._build_inbound()

    def _build_sensing(self) -> None:
        """The BIT, the self-test, ingest and its stream requests, signing, and the sample pipeline."""
        cfg, est = self.cfg, self.cfg.estimator
        # Built-in test: input checks per sample, the rest at faults.flush_hz; events -> STATUSTEXT + log.
        self.bit = BitMonitor(
            BitLimits(
                gyro_full_scale_rad_s=est.gyro_range_rad_s,
                accel_full_scale_m_s2=est.accel_range_m_s2,
                time_jump_s=est.imu_max_dt_s,
            )
        )
        self.selftest = SelfTest(cfg.selftest, self.bit.limits)
        self.ingest = Ingest(cfg.ingest)
        self.streams = StreamRequester(cfg.streams, cfg.ingest, time.monotonic())  # asks the autopilot
        # One signature verifier for every link (a frame replayed on another link is a replay), its
        # state next to the params file so that frames of an earlier session stay refused.
        self.signing: signing.SigningState | None = None
        if self.modes.key is not None:
            self.signing = signing.SigningState(self.modes.key, signing.state_file_for(cfg.params_file))
            self.ingest.require_signed = cfg.ingest.require_signed
        record = self.calibration_slot.record
        corrector = Corrector() if record is None else Corrector.from_record(record)
        # Its taps, site learning and output clock: _wire_pipeline, once the parts exist.
        self.pipeline = SamplePipeline(Estimator(cfg.estimator), corrector, wall_clock=time.time)

    def _build_writes(self, pending: dict[str, float]) -> None:
        """The modes and their write lockout, the parameter protocol, the compass calibration."""
        tx, counters = self.tx, self.stats.counters
        self.mode_control = ModeControl(
            self.modes,
            estimator=self.pipeline.estimator,
            signing_state=self.signing,
            texts=self.texts,
            events=self.events,
            counters=counters,
        )
        self.params = ParamProtocol(
            self.cfg,
            pending,
            slot=self.calibration_slot,
            system_id=tx.get_system_id,
            encoder=tx.get_encoder,
            send=tx.send,
            reply=tx.reply,
            write_rejected=self.mode_control.write_rejected,
            texts=self.texts,
            events=self.events,
            counters=counters,
        )
        self.magcal = MagCalLink(self._magcal_ports())  # the MAVLink compass calibration

    def _build_outputs(self, on_output: Callable[[EstimatorOutput], None] | None) -> None:
        """Sample-clocked outputs, the wall-clocked health, and the commands that change them."""
        cfg, tx, counters, slot = self.cfg, self.tx, self.stats.counters, self.calibration_slot
        estimator = self.pipeline.estimator
        self.liveness = Liveness(estimator, tx.get_encoder, self.modes)
        self.outputs = Outputs(
            cfg.rates,
            cfg.mqtt.url is not None,
            estimator=estimator,
            encoder=tx.get_encoder,
            send=tx.send,
            texts=self.texts,
            counters=counters,
            bit=self.bit,
            sys_status=SysStatusFields(counters, tx.input_dropped, self.bit, slot.status),
            heartbeat=self.liveness.heartbeat_bytes,
            on_output=on_output,
        )
        sources = HealthSources(
            counters=lambda: {**counters, **estimator.counters, **self.ingest.counters},
            modes=self.modes,
            bit=self.bit,
            selftest=self.selftest,
            calibration=slot.status,
        )
        self.health = Health(
            self.liveness,
            self.outputs,
            heartbeat_hz=cfg.rates.heartbeat_hz,
            encoder=tx.get_encoder,
            send=tx.send,
            texts=self.texts,
            events=self.events,
            counters=counters,
            sources=sources,
        )
        self.commands = Commands(
            component_id=cfg.component_id,
            system_id=tx.get_system_id,
            encoder=tx.get_encoder,
            reply=tx.reply,
            modes=self.modes,
            signed_only=self.signing is not None,
            gcs_systems=cfg.ingest.gcs_systems,
            set_interval=self.outputs.set_interval,
            request_message=self.outputs.request_message,
            calibrate=self.magcal.command,
            write_rejected=self.mode_control.write_rejected,
            events=self.events,
            counters=counters,
        )

    def _build_power_on(self, params_error: str | None) -> None:
        """Power-on and the fault routing; a refused params file and the calibration state announced;
        the recording, which waits for the mode decision."""
        cfg, counters, texts, events = self.cfg, self.stats.counters, self.texts, self.events
        estimator = self.pipeline.estimator
        self.power_on = PowerOn(
            self.calibration_slot,
            self.selftest,
            estimator=estimator,
            texts=texts,
            events=events,
            counters=counters,
            faultlog_configured=cfg.faults.db is not None,
        )
        self.faults = FaultRouting(
            self.bit,
            estimator=estimator,
            ingest_counters=self.ingest.counters,
            signing_state=self.signing,
            texts=texts,
            events=events,
            counters=counters,
            flush_hz=cfg.faults.flush_hz,
            power_on_tick=self.power_on_tick,
        )
        if params_error is not None:
            counters["params_file_errors"] += 1
            events.occurrence("params_file_refused", {"error": params_error})
        # Power-on (docs/calibration.md "At power-on"): the calibration state is announced and stays
        # visible; the self-test starts with run(); the site may come from the autopilot's GPS.
        self.power_on.announce_calibration()
        self.recording: Recording | None = None
        if cfg.record_tlog is not None:
            recorder = TlogRecorder(cfg.record_tlog, int(cfg.record_max_mb * 1e6))
            self.recording = Recording(
                recorder, modes=self.modes, texts=texts, events=events, counters=counters
            )
            self.mode_control.on_mode = self.recording.for_mode

    def _build_inbound(self) -> None:
        """The input path: every received chunk to its parts."""
        self.inbound = Inbound(
            ingest=self.ingest,
            pipeline=self.pipeline,
            streams=self.streams,
            tx=self.tx,
            signing_state=self.signing,
            follow_source=self.cfg.system_id is None,
            handlers=Handlers(
                command=self.commands.on_command,
                param=self.params.on_message,
                source_heartbeat=self.mode_control.source_heartbeat,
                frame=self.recording.frame if self.recording is not None else None,
            ),
            events=self.events,
            stats=self.stats,
        )

    def _wire_pipeline(self) -> None:
        """The one sample path (mav_ahrs/pipeline): the taps, the calibration, the estimator, the site
        from the autopilot's GPS (the receiver's clock for its date if the autopilot sends none), and
        the output clock over the outputs' intervals."""
        p = self.pipeline
        p.taps = service_taps(self.liveness, self.bit, self.selftest, self.magcal, self.mode_control)
        p.clock = self.outputs.clock
        p.on_output = self.outputs.due
        p.site = SiteLearner(self.cfg.estimator)
        p.site_hooks = SiteHooks(learned=self.power_on.site_learned, refused=self.power_on.site_refused)

    def _magcal_ports(self) -> MagCalPorts:
        return MagCalPorts(
            calibration_file=self.cfg.calibration_file,
            sensor_id=self.cfg.sensor_id,
            slot=self.calibration_slot,
            params=lambda: self.params.active_estimator_params,
            apply=self._apply_calibration,
            writes_allowed=lambda: self.modes.writes_allowed,
            encoder=self.tx.get_encoder,
            send=self.tx.send,
            text=lambda severity, text, bucket: self.texts.send(severity, text, bucket),
            occurrence=self.events.occurrence,
            counters=self.stats.counters,
        )

    def _apply_calibration(self, record: CalibrationRecord) -> None:
        """A calibration record in use at once (an accepted compass calibration)."""
        self.pipeline.corrector = Corrector.from_record(record)
        self.pipeline.estimator.reset_mag_bias()  # its hard-iron states learned the old, uncorrected input

    # ------------------------------------------------------------------ lifecycle
    async def run(self, stop: asyncio.Event | None = None) -> None:
        stop = stop or asyncio.Event()
        cfg = self.cfg
        if cfg.mqtt.url is not None:  # a missing extra is the one start-up line, before any link opens
            from mav_ahrs.io.startup import require

            require("aiomqtt", "mqtt", "--mqtt (mqtt.url)")
        self.selftest.start()
        async with contextlib.AsyncExitStack() as stack:
            await self._open(stack)
            log.info(
                "service up: input=%s outputs=%s mqtt=%s loop=%s",
                cfg.input,
                list(cfg.outputs),
                cfg.mqtt.url,
                running_loop_name(),
            )
            async with asyncio.TaskGroup() as tg:
                bodies = self._bodies()
                tasks = [tg.create_task(self._supervised(name, body), name=name) for name, body in bodies]
                await stop.wait()
                for task in tasks:
                    task.cancel()
        if self.signing is not None:
            self.signing.save()
        links = {link.name: link.counters for link in (*self.tx.inputs, *self.tx.outputs)}
        log.info(
            "service down: counters=%s estimator=%s ingest=%s links=%s",
            self.stats.counters,
            self.estimator.counters,
            self.ingest.counters,
            links,
        )

    async def _open(self, stack: contextlib.AsyncExitStack) -> None:
        """The fault log, the recording's stop, the links and MQTT, each closed by ``stack``."""
        cfg = self.cfg
        if cfg.faults.db is not None:
            from mav_ahrs.health.faultlog import FaultLog

            try:
                self.events.faultlog = FaultLog(cfg.faults.db, cfg.faults.max_rows)
            except Exception:  # an unwritable log must not stop the AHRS: run, loudly, without it
                self.stats.counters["faultlog_errors"] += 1
                log.exception("fault log %s cannot be opened: running without it", cfg.faults.db)
            else:
                stack.callback(self.faults.close)
        if self.recording is not None:
            stack.callback(self.recording.stop)  # before the fault log closes: its events get written
        self.tx.inputs.append(await stack.enter_async_context(open_link(cfg.input, cfg.input_queue)))
        for text in cfg.outputs:
            self.tx.outputs.append(await stack.enter_async_context(open_link(text, 64)))
        if cfg.mqtt.url is not None:
            from mav_ahrs.io.mqtt import MqttPublisher

            m = cfg.mqtt
            self.outputs.mqtt = await stack.enter_async_context(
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

    def _bodies(self) -> list[tuple[str, Callable[[], Any]]]:
        """The named task bodies: a receiver per link, the wall-clocked senders, the bit task."""
        bodies: list[tuple[str, Callable[[], Any]]] = [
            (f"receive {link.name}", functools.partial(self.inbound.receive, link))
            for link in (*self.tx.inputs, *self.tx.outputs)
        ]
        bodies += [
            ("heartbeat", self.health.heartbeat_task),
            ("health", self.health.health_task),
            ("bit", self.faults.task),
            ("magcal", self.magcal.run),
            ("streams", self.inbound.stream_requests_task),
        ]
        return bodies

    async def _supervised(self, name: str, body: Callable[[], Any]) -> None:
        """Run a task body for good: what escapes it is counted, logged and fault-logged (once per
        kind), and the body starts again. No input can end the service."""
        while True:
            try:
                await body()
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:  # noqa: BLE001 - the supervisor counts and logs it
                self.unexpected(name, e)
                await asyncio.sleep(0.05)  # no hot loop if it fails at once again

    def unexpected(self, where: str, exc: BaseException) -> None:
        """An exception nobody expected: counted, logged, fault-logged once per kind (events)."""
        self.events.unexpected(where, exc)

    def power_on_tick(self) -> None:
        """The self-test verdict when due, and the recording's flush (from the bit task)."""
        self.power_on.tick()
        if self.recording is not None:
            self.recording.tick()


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
