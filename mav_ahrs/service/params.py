"""The MAVLink parameter protocol (docs/params.md): PARAM_REQUEST_LIST / _READ answered with
PARAM_VALUE, PARAM_SET into the pending set (estimator parameters, saved to the params file) or the
calibration store (CAL_*), both in effect at the next power-on. Writes pass the mode lockout."""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from collections.abc import Callable
from typing import Any

from mav_ahrs.calibration.store import save_calibration
from mav_ahrs.config import ServiceConfig
from mav_ahrs.core.params import EstimatorParams
from mav_ahrs.service import param_table
from mav_ahrs.service.events import FaultEvents
from mav_ahrs.service.power_on import CalibrationSlot
from mav_ahrs.service.stats import Counters
from mav_ahrs.service.texts import StatusTexts
from mav_ahrs.service.tx import EncoderRef, Reply, Send

log = logging.getLogger("mav_ahrs.service")

PARAM_LIST_MIN_INTERVAL_S = 1.0
PARAM_MESSAGES = frozenset(("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"))
WriteGuard = Callable[[Any, str], "str | None"]
"""``write_rejected(msg, what)``: why a write is refused (counted, texted), or None if allowed."""


def load_pending(cfg: ServiceConfig) -> tuple[ServiceConfig, dict[str, float], str | None]:
    """The params file's pending values, validated, in effect now (this is the power-on): the config
    they make, the values, and why the file was refused (then the configured values run)."""
    if cfg.params_file is None:
        return cfg, {}, None
    try:
        pending = param_table.load(cfg.params_file, cfg.estimator)
        cfg = dataclasses.replace(cfg, estimator=param_table.validate(cfg.estimator, pending))
    except param_table.ParamStoreError as e:
        log.error("params file refused, running on the configured values: %s", e)
        return cfg, {}, str(e)
    return cfg, pending, None


def param_name(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0].strip()


class ParamProtocol:
    def __init__(
        self,
        cfg: ServiceConfig,
        pending: dict[str, float],
        *,
        slot: CalibrationSlot,
        system_id: Callable[[], int | None],
        encoder: EncoderRef,
        send: Send,
        reply: Reply,
        write_rejected: WriteGuard,
        texts: StatusTexts,
        events: FaultEvents,
        counters: Counters,
    ) -> None:
        self.cfg = cfg
        self.pending_params = pending
        self.active_estimator_params: EstimatorParams = cfg.estimator
        self.slot = slot
        self._system_id = system_id
        self._encoder = encoder
        self._send = send
        self._reply = reply
        self._write_rejected = write_rejected
        self._texts = texts
        self._events = events
        self._counters = counters
        self._list_wall = -math.inf

    def value(self, index: int) -> float:
        """The reported value: what will be in effect after the next power-on (pending if written)."""
        spec = param_table.TABLE[index]
        if isinstance(spec, param_table.CalParamSpec):
            return param_table.cal_values(self.slot.newest())[spec.name]
        if spec.name in self.pending_params:
            return self.pending_params[spec.name]
        return float(getattr(self.active_estimator_params, spec.field))

    def value_bytes(self, index: int) -> bytes:
        enc = self._encoder()
        assert enc is not None
        spec = param_table.TABLE[index]
        return enc.param_value(spec.name, self.value(index), len(param_table.TABLE), index)

    def on_message(self, msg: Any) -> None:
        c = self._counters
        mtype = msg.get_type()
        sysid = self._system_id()
        ours = sysid is not None and msg.target_system == sysid
        component = msg.target_component
        # Reads may be broadcast to every component (0); writes must name us.
        if not ours or not (component == self.cfg.component_id or (component == 0 and mtype != "PARAM_SET")):
            return
        if mtype == "PARAM_REQUEST_LIST":
            self._list()
            return
        name = param_name(msg.param_id)
        if mtype == "PARAM_REQUEST_READ" and msg.param_index >= 0:
            index: int | None = msg.param_index if msg.param_index < len(param_table.TABLE) else None
        else:
            index = param_table.INDEX.get(name)
        if index is None:
            c["param_unknown"] += 1  # the protocol's answer to an unknown parameter is silence
            return
        if mtype == "PARAM_SET":
            self._set(msg, index)
        else:
            c["param_reads"] += 1
        self._reply(self.value_bytes(index), "PARAM_VALUE")

    def _list(self) -> None:
        c = self._counters
        now = time.monotonic()
        if now - self._list_wall < PARAM_LIST_MIN_INTERVAL_S:
            c["reply_rate_limited"] += 1  # a list takes a while to read: one per second is plenty
            return
        self._list_wall = now
        c["param_reads"] += 1
        n = len(param_table.TABLE)
        if self._reply(self.value_bytes(0), "PARAM_VALUE", cost=n):  # the list's budget
            for i in range(1, n):
                self._send(self.value_bytes(i), "PARAM_VALUE")

    def _set(self, msg: Any, index: int) -> None:
        """Apply a PARAM_SET to the pending set if allowed; the caller answers with the PARAM_VALUE."""
        name = param_table.TABLE[index].name
        if self._write_rejected(msg, "PARAM_SET") is not None:
            return
        if isinstance(param_table.TABLE[index], param_table.CalParamSpec):
            self._cal_set(name, float(msg.param_value))
            return
        pending = {**self.pending_params, name: float(msg.param_value)}
        try:
            param_table.validate(self.active_estimator_params, pending)
            if self.cfg.params_file is not None:
                param_table.save(self.cfg.params_file, pending)
        except (ValueError, OSError) as e:
            self._refused("param_set_invalid", name, str(e), f"AHRS: {name} not set")
            return
        self.pending_params = pending
        self._counters["param_set_accepted"] += 1
        log.info("PARAM_SET %s = %r (pending: applies at the next power-on)", name, pending[name])
        self._texts.per_text(6, f"AHRS: {name} set, applies at power-on"[:50])

    def _refused(self, key: str, name: str, error: str, text: str) -> None:
        """A PARAM_SET that is allowed but not taken: counted, fault-logged, texted, logged."""
        self._counters[key] += 1
        self._events.occurrence(key, {"param": name, "error": error})
        self._texts.per_text(4, text[:50])
        log.warning("PARAM_SET %s refused: %s", name, error)

    def _cal_set(self, name: str, value: float) -> None:
        """A CAL_* write: the changed record saved atomically to the calibration store, loaded at power-on."""
        path, err = self.cfg.calibration_file, self.slot.error
        why = None
        if path is None:
            why = "no calibration file"
        elif err is not None and err.reason != "missing":
            why = f"file refused ({err.reason})"  # never overwrite it (corrupt, another sensor's)
        if path is None or why is not None:
            self._refused("param_set_no_store", name, why or "", f"AHRS: {name} not set: {why}")
            return
        sensor_id = self.cfg.sensor_id or param_table.DEFAULT_SENSOR_ID
        date = time.strftime("%Y-%m-%d", time.gmtime())
        try:
            record = param_table.cal_set(self.slot.newest(), name, value, sensor_id=sensor_id, date=date)
            save_calibration(path, record)
        except (ValueError, OSError) as e:
            self._refused("param_set_invalid", name, str(e), f"AHRS: {name} not set")
            return
        self.slot.pending = record
        self._counters["param_set_accepted"] += 1
        log.info("PARAM_SET %s = %r written to %s (applies at the next power-on)", name, value, path)
        self._texts.per_text(6, f"AHRS: {name} set, applies at power-on"[:50])
