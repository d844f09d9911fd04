"""The service's surface over its parts: what the CLI, the demo and the tests call and read
(``feed_bytes``, ``push_sample``, ``health_tick``, ``estimator``, ``calibration``, ...), each a
delegation to the part that owns it. :class:`mav_ahrs.service.app.Service` inherits it."""

from __future__ import annotations

from typing import Any

from mav_ahrs.calibration.apply import Corrector
from mav_ahrs.calibration.status import CalibrationStatus
from mav_ahrs.calibration.store import CalibrationError, CalibrationRecord
from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.health.bit import FaultEvent
from mav_ahrs.io.mavlink.encode import OutputEncoder
from mav_ahrs.io.samples import Sample
from mav_ahrs.io.transports import Link
from mav_ahrs.pipeline import SamplePipeline
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.faults import FaultRouting
from mav_ahrs.service.health import Health, Liveness
from mav_ahrs.service.inbound import Inbound
from mav_ahrs.service.modes import ModeControl
from mav_ahrs.service.outputs import Outputs
from mav_ahrs.service.params import ParamProtocol
from mav_ahrs.service.power_on import CalibrationSlot
from mav_ahrs.service.recording import Recording
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tlog_recorder import TlogRecorder
from mav_ahrs.service.tx import Transmitter


class ServiceSurface:
    """Delegations only: no state of its own, no behaviour."""

    pipeline: SamplePipeline
    tx: Transmitter
    texts: StatusTexts
    events: FaultEvents
    inbound: Inbound
    outputs: Outputs
    liveness: Liveness
    health: Health
    faults: FaultRouting
    params: ParamProtocol
    mode_control: ModeControl
    calibration_slot: CalibrationSlot
    recording: Recording | None

    def feed_bytes(self, chunk: bytes, link: Link | None = None) -> None:
        """Parse one received chunk and run everything it makes due. Never raises on bad bytes."""
        self.inbound.feed_bytes(chunk, link)

    def push_sample(self, sample: Sample) -> None:
        """One SI sample through the pipeline: the taps, the calibration, the estimator."""
        self.pipeline.push(sample)

    def statustext(
        self, severity: int, text: str, bucket: str = "notice", min_interval_s: float | None = None
    ) -> bool:
        return self.texts.send(severity, text, bucket, min_interval_s)

    def health_tick(self) -> None:
        self.health.health_tick()

    def stale_check(self) -> bool:
        return self.health.stale_check()

    def stale(self) -> bool:
        return self.liveness.stale()

    def wall_output(self, with_aid_status: bool = True) -> EstimatorOutput:
        return self.liveness.wall_output(with_aid_status)

    def bit_tick(self) -> list[FaultEvent]:
        return self.faults.bit_tick()

    def input_tick(self) -> None:
        self.faults.input_tick()

    def send_bit_texts(self) -> None:
        self.texts.flush()

    def take_fault_batch(self) -> list[FaultEvent]:
        return self.events.take()

    def flush_faults(self) -> None:
        self.events.flush()

    def param_value(self, index: int) -> float:
        return self.params.value(index)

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

    @property
    def encoder(self) -> OutputEncoder | None:
        return self.tx.encoder

    @property
    def calibration_state(self) -> CalibrationStatus:
        return self.calibration_slot.status()

    @property
    def calibration(self) -> CalibrationRecord | None:
        return self.calibration_slot.record

    @property
    def calibration_error(self) -> CalibrationError | None:
        return self.calibration_slot.error

    @property
    def pending_calibration(self) -> CalibrationRecord | None:
        return self.calibration_slot.pending

    @property
    def active_estimator_params(self) -> EstimatorParams:
        return self.params.active_estimator_params

    @property
    def pending_params(self) -> dict[str, float]:
        return self.params.pending_params

    @property
    def intervals_s(self) -> dict[int | str, float | None]:
        return self.outputs.intervals_s

    @property
    def vehicle_armed(self) -> bool:
        return self.mode_control.vehicle_armed

    @property
    def recorder(self) -> TlogRecorder | None:
        return self.recording.recorder if self.recording is not None else None

    @property
    def faultlog(self) -> Any:
        return self.events.faultlog

    @faultlog.setter
    def faultlog(self, value: Any) -> None:
        self.events.faultlog = value

    @property
    def bit_text_min_interval_s(self) -> float:
        return self.texts.queue_min_interval_s

    @bit_text_min_interval_s.setter
    def bit_text_min_interval_s(self, value: float) -> None:
        self.texts.queue_min_interval_s = value

    # The links and the MQTT publisher, as tests attach stand-ins for what run() opens.
    @property
    def _outputs(self) -> list[Link]:
        return self.tx.outputs

    @property
    def _inputs(self) -> list[Link]:
        return self.tx.inputs

    @property
    def _mqtt(self) -> Any:
        return self.outputs.mqtt

    @_mqtt.setter
    def _mqtt(self, value: Any) -> None:
        self.outputs.mqtt = value

    def _send(self, data: bytes, name: str) -> None:
        self.tx.send(data, name)

    def _heartbeat_bytes(self) -> bytes:
        return self.liveness.heartbeat_bytes()
