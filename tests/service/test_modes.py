"""Power-on / normal / factory modes, the lockout, and the MAVLink parameter protocol (in-process)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import CaptureLink
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.config import load_config
from mav_ahrs.io.samples import ImuSample
from mav_ahrs.service import Service, param_table
from mav_ahrs.service.mode_machine import Mode, ModeManager

KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))
SIGNING_EPOCH_S = 1420070400  # MAVLink 2 signing timestamps: 10 us units since 2015-01-01


def _gcs(key: bytes | None = None) -> Any:
    gcs = mavlink2.MAVLink(None, srcSystem=255, srcComponent=190)
    if key is not None:
        gcs.signing.secret_key = key
        gcs.signing.sign_outgoing = True
        gcs.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
    return gcs


def _send(service: Service, gcs: Any, msg: Any) -> None:
    service.feed_bytes(msg.pack(gcs))
    gcs.seq = (gcs.seq + 1) % 256


def _service(tmp_path: Path, *extra: str) -> tuple[Service, CaptureLink]:
    overrides = ["system_id=1", f"params_file={json.dumps(str(tmp_path / 'params.json'))}", *extra]
    service = Service(load_config(None, overrides))
    capture = CaptureLink()
    service._outputs.append(capture)  # type: ignore[arg-type]
    return service, capture


def _armed_heartbeat(service: Service, armed: bool, key: bytes | None = None) -> None:
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    if key is not None:
        ap.signing.secret_key = key
        ap.signing.sign_outgoing = True
        ap.signing.timestamp = int((time.time() - SIGNING_EPOCH_S) * 1e5)
    base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    msg = ap.heartbeat_encode(
        mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 0, mavlink2.MAV_STATE_STANDBY
    )
    service.feed_bytes(msg.pack(ap))


def _power_on(service: Service) -> None:
    """At rest until the estimator aligns: the end of power-on."""
    for i in range(1000):
        service.push_sample(ImuSample(i * 0.01, (0.0, 0.0, 0.0), (0.0, 0.0, -9.80665)))
        if service.modes.mode is not Mode.POWER_ON:
            return
    raise AssertionError("power-on never completed")


def _mode(service: Service) -> Mode:
    return service.modes.mode  # a call: mypy must not carry an earlier narrowing of the attribute


def _heartbeat_mode(service: Service, capture: CaptureLink) -> int:
    capture.messages.clear()
    service._send(service._heartbeat_bytes(), "HEARTBEAT")
    (hb,) = capture.of_type("HEARTBEAT")
    return int(hb.custom_mode)


def _factory(tmp_path: Path) -> tuple[Service, CaptureLink]:
    service, capture = _service(tmp_path, "factory=true", f"factory_key_hex={KEY.hex()}")
    _power_on(service)
    assert service.modes.mode is Mode.FACTORY
    return service, capture


def _param_set(service: Service, gcs: Any, name: str, value: float) -> None:
    msg = gcs.param_set_encode(1, 200, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32)
    _send(service, gcs, msg)


# ---------------------------------------------------------------------------- the mode decision
def test_mode_manager_needs_request_key_and_disarmed() -> None:
    assert ModeManager(False, KEY).power_on_complete(False).mode is Mode.NORMAL  # type: ignore[union-attr]
    refused = ModeManager(True, None).power_on_complete(False)
    assert refused is not None and refused.mode is Mode.NORMAL and refused.refused
    armed = ModeManager(True, KEY).power_on_complete(True)
    assert armed is not None and armed.mode is Mode.NORMAL and "armed" in armed.reason
    m = ModeManager(True, KEY)
    assert m.power_on_complete(False).mode is Mode.FACTORY  # type: ignore[union-attr]
    assert m.power_on_complete(False) is None  # only at power-on
    assert m.vehicle_armed(True) is not None and m.mode is Mode.NORMAL  # arming leaves it for good
    with pytest.raises(ValueError):
        ModeManager(True, b"short")


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        ((), Mode.NORMAL),
        (("factory=true",), Mode.NORMAL),  # no key
        ((f"factory_key_hex={KEY.hex()}",), Mode.NORMAL),  # no request
        (("factory=true", f"factory_key_hex={KEY.hex()}"), Mode.FACTORY),
    ],
)
def test_factory_needs_both_flag_and_key(tmp_path: Path, extra: tuple[str, ...], expected: Mode) -> None:
    service, capture = _service(tmp_path, *extra)
    assert _mode(service) is Mode.POWER_ON
    assert _heartbeat_mode(service, capture) == int(Mode.POWER_ON) == 2
    _power_on(service)
    assert _mode(service) is expected
    assert _heartbeat_mode(service, capture) == int(expected)
    refused = "factory=true" in extra and expected is Mode.NORMAL
    assert service.stats.counters["mode_factory_refused"] == int(refused)


def test_factory_refused_while_armed(tmp_path: Path) -> None:
    service, capture = _service(tmp_path, "factory=true", f"factory_key_hex={KEY.hex()}")
    _armed_heartbeat(service, True)
    assert service.vehicle_armed
    _power_on(service)
    assert service.modes.mode is Mode.NORMAL
    assert service.stats.counters["mode_factory_refused"] == 1
    assert any("armed" in t.text for t in capture.of_type("STATUSTEXT"))
    assert any(e.name == "factory_refused" for e in service.take_fault_batch())
    assert _heartbeat_mode(service, capture) == 0


def test_arming_in_factory_mode_leaves_it(tmp_path: Path) -> None:
    # An unsigned armed HEARTBEAT (anyone can send one) only holds writes; a signed one ends the session.
    service, _capture = _factory(tmp_path)
    _armed_heartbeat(service, False)
    assert _mode(service) is Mode.FACTORY
    _armed_heartbeat(service, True)
    assert _mode(service) is Mode.FACTORY and not service.modes.writes_allowed
    _armed_heartbeat(service, False)
    assert service.modes.writes_allowed
    _armed_heartbeat(service, True, key=KEY)
    assert _mode(service) is Mode.NORMAL


def test_bad_factory_key_is_a_config_error() -> None:
    from mav_ahrs.config import ConfigError

    with pytest.raises(ConfigError, match=r"^factory_key_hex"):
        load_config(None, ["factory_key_hex=abcd"])


# ---------------------------------------------------------------------------- normal-mode lockout
def test_normal_mode_param_set_is_answered_unchanged_and_counted(tmp_path: Path) -> None:
    service, capture = _service(tmp_path)
    _power_on(service)
    capture.messages.clear()
    _param_set(service, _gcs(), "AHRS_MAG_GATE", 9.0)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_id == "AHRS_MAG_GATE" and pv.param_value == pytest.approx(3.0)
    assert [t.text for t in capture.of_type("STATUSTEXT")] == ["AHRS: params locked (normal mode)"]
    assert service.stats.counters["param_set_locked"] == 1
    assert not (tmp_path / "params.json").exists()
    assert any(e.name == "lockout_locked" for e in service.take_fault_batch())


@pytest.mark.parametrize(
    "command",
    [
        mavlink2.MAV_CMD_DO_START_MAG_CAL,
        mavlink2.MAV_CMD_DO_ACCEPT_MAG_CAL,
        mavlink2.MAV_CMD_DO_CANCEL_MAG_CAL,
        mavlink2.MAV_CMD_PREFLIGHT_CALIBRATION,
    ],
)
def test_normal_mode_calibration_commands_denied(tmp_path: Path, command: int) -> None:
    service, capture = _service(tmp_path)
    _power_on(service)
    gcs = _gcs()
    _send(service, gcs, gcs.command_long_encode(1, 200, command, 0, 0, 0, 0, 0, 0, 0, 0))
    acks = capture.of_type("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [(command, mavlink2.MAV_RESULT_DENIED)]
    assert service.stats.counters["calibration_denied"] == 1
    assert any(t.text == "AHRS: calibration locked (normal mode)" for t in capture.of_type("STATUSTEXT"))


# ---------------------------------------------------------------------------- reading
def test_param_request_list_returns_every_documented_param(tmp_path: Path) -> None:
    service, capture = _service(tmp_path)
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_list_encode(1, 200))
    values = capture.of_type("PARAM_VALUE")
    n = len(param_table.TABLE)  # the estimator tunables first, then the calibration values (test_cal_params)
    assert [(v.param_id, v.param_index, v.param_count) for v in values] == [
        (p.name, i, n) for i, p in enumerate(param_table.TABLE)
    ]
    for v, p in zip(values[: len(param_table.PARAMS)], param_table.PARAMS, strict=True):
        assert v.param_type == mavlink2.MAV_PARAM_TYPE_REAL32
        assert v.param_value == pytest.approx(getattr(service.cfg.estimator, p.field), rel=1e-6)
    doc = (Path(__file__).parents[2] / "docs" / "params.md").read_text()
    for p in param_table.TABLE:
        assert len(p.name) <= 16
        assert f"`{p.name}`" in doc and f"`{p.field}`" in doc


def test_param_request_read_by_name_and_index(tmp_path: Path) -> None:
    service, capture = _service(tmp_path)
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"AHRS_BARO_GATE", -1))
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"", 0))
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"NO_SUCH_PARAM", -1))
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"", 999))
    _send(service, gcs, gcs.param_request_read_encode(1, 42, b"AHRS_BARO_GATE", -1))  # another component
    values = capture.of_type("PARAM_VALUE")
    assert [(v.param_id, v.param_index) for v in values] == [
        ("AHRS_BARO_GATE", param_table.BY_NAME["AHRS_BARO_GATE"]),
        (param_table.PARAMS[0].name, 0),
    ]
    assert service.stats.counters["param_unknown"] == 2


# ---------------------------------------------------------------------------- factory writes
def test_factory_signed_param_set_is_accepted_persisted_and_applied_at_power_on(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path)
    capture.messages.clear()
    _param_set(service, _gcs(KEY), "AHRS_MAG_GATE", 4.5)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_id == "AHRS_MAG_GATE" and pv.param_value == pytest.approx(4.5)
    assert service.stats.counters["param_set_accepted"] == 1
    stored = json.loads((tmp_path / "params.json").read_text())
    assert stored["params"] == {"AHRS_MAG_GATE": 4.5}
    # The next power-on applies it.
    again, _ = _service(tmp_path)
    assert again.active_estimator_params.mag_gate_sigma == 4.5
    assert again.modes.mode is Mode.POWER_ON


def test_factory_unsigned_and_wrong_key_writes_rejected_and_counted(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path)
    capture.messages.clear()
    zero_ts = _gcs(KEY)
    zero_ts.signing.timestamp = 0  # a fresh stream at 0: pymavlink would take it, we do not
    _param_set(service, zero_ts, "AHRS_MAG_GATE", 6.5)
    _param_set(service, _gcs(), "AHRS_MAG_GATE", 4.5)
    _param_set(service, _gcs(WRONG_KEY), "AHRS_MAG_GATE", 5.5)
    values = capture.of_type("PARAM_VALUE")
    assert [v.param_value for v in values] == [pytest.approx(3.0)] * 3
    c = service.stats.counters
    assert (c["param_set_unsigned"], c["param_set_bad_signature"], c["param_set_accepted"]) == (1, 2, 0)
    assert not (tmp_path / "params.json").exists()
    names = [e.name for e in service.take_fault_batch()]
    assert names.count("lockout_unsigned") == 1 and names.count("lockout_bad_sig") == 2
    # Telemetry-type messages still flow unsigned in factory mode.
    gcs = _gcs()
    _send(service, gcs, gcs.param_request_read_encode(1, 200, b"AHRS_MAG_GATE", -1))
    assert len(capture.of_type("PARAM_VALUE")) == 4


def test_factory_replayed_signed_frame_is_rejected(tmp_path: Path) -> None:
    service, _capture = _factory(tmp_path)
    gcs = _gcs(KEY)
    frame = gcs.param_set_encode(1, 200, b"AHRS_MAG_GATE", 4.5, mavlink2.MAV_PARAM_TYPE_REAL32).pack(gcs)
    service.feed_bytes(frame)
    service.feed_bytes(frame)  # same timestamp again: a replay
    c = service.stats.counters
    assert (c["param_set_accepted"], c["param_set_bad_signature"]) == (1, 1)


def test_factory_calibration_commands_need_a_signature(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path)
    for gcs in (_gcs(), _gcs(KEY)):
        cmd = gcs.command_long_encode(1, 200, mavlink2.MAV_CMD_DO_START_MAG_CAL, 0, 0, 0, 0, 0, 0, 0, 0)
        _send(service, gcs, cmd)
    results = [a.result for a in capture.of_type("COMMAND_ACK")]
    assert results == [mavlink2.MAV_RESULT_DENIED, mavlink2.MAV_RESULT_ACCEPTED]  # test_magcal_mavlink.py


def test_factory_invalid_value_is_refused(tmp_path: Path) -> None:
    service, capture = _factory(tmp_path)
    capture.messages.clear()
    _param_set(service, _gcs(KEY), "AHRS_BARO_NOISE", -1.0)
    (pv,) = capture.of_type("PARAM_VALUE")
    assert pv.param_value == pytest.approx(0.4)
    assert service.stats.counters["param_set_invalid"] == 1


def test_corrupt_params_file_is_refused_at_power_on(tmp_path: Path) -> None:
    (tmp_path / "params.json").write_text("{not json")
    service, _ = _service(tmp_path)
    assert service.stats.counters["params_file_errors"] == 1
    assert service.active_estimator_params == load_config(None, []).estimator


def test_mqtt_health_carries_the_mode(tmp_path: Path) -> None:
    service, _ = _service(tmp_path)
    sent: list[tuple[str, dict[str, Any]]] = []

    class FakeMqtt:
        def publish_nowait(self, topic: str, payload: dict[str, Any]) -> None:
            sent.append((topic, payload))

    service._mqtt = FakeMqtt()
    service.health_tick()
    _power_on(service)
    service.health_tick()
    modes = [p["mode"] for t, p in sent if t == "health"]
    assert modes == ["power_on", "normal"]
