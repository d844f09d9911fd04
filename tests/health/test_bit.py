"""Built-in test: every check is fired by an injected fault and shows up on all four outputs.

In-process (fast, deterministic): SITL ``maneuver`` samples go through ``Service.push_sample`` with
faults injected at labelled times (NaN, out-of-range, saturation, stuck values, temperature, a
dropout, a time jump, jitter, a mag anomaly, baro glitches); the service's BIT tick and health tick
run every 0.2 s of sample time. After each tick the test decodes the SYS_STATUS and ESTIMATOR_STATUS
the service sent, the MQTT health payload it published and the STATUSTEXTs, and the fault log in a
temporary SQLite file. A check counts as shown when, while it is active, SYS_STATUS has its scope's
health bit cleared, ESTIMATOR_STATUS carries its scope's flag (or mag_ratio >= 1 for the mag),
the MQTT health payload lists it, a STATUSTEXT names it, and the fault log has its ``set`` row.
The intermediate and output checks are fired by corrupting the estimator state (saved and restored).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import site_overrides
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped]

from mav_ahrs.config import load_config, parse_connection
from mav_ahrs.health.bit import CHECK_BY_NAME, CHECKS, MAG, BitMonitor
from mav_ahrs.health.faultlog import FaultLog
from mav_ahrs.io.mavlink.decode import Ingest
from mav_ahrs.io.mavlink.health_bits import (
    SCOPE_ESTIMATOR_CLEAR,
    SCOPE_ESTIMATOR_SET,
    SCOPE_SYS_STATUS,
    fault_bits,
)
from mav_ahrs.io.samples import BaroSample, ImuSample, MagSample, Sample
from mav_ahrs.io.transports import Link
from mav_ahrs.service import Service
from sitl import simulate
from sitl.mavlink_out import encode_run

DURATION_S = 44.0
TICK_S = 0.2


@functools.cache
def clean_samples() -> tuple[Any, tuple[Sample, ...]]:
    run = simulate("maneuver", seed=5, duration_s=DURATION_S)
    cfg = load_config(None, overrides(run))
    ingest = Ingest(cfg.ingest)
    parser = mavlink2.MAVLink(None)
    out: list[Sample] = []
    for p in encode_run(run):
        for msg in parser.parse_buffer(p.data) or []:
            out.extend(ingest.feed(msg))
    return run, tuple(out)


def overrides(run: Any) -> list[str]:
    return ["system_id=1", *(o for o in site_overrides(run) if o != "--set")]


class Capture(Link):
    def __init__(self) -> None:
        super().__init__(parse_connection("udpout:127.0.0.1:9"), 1)
        self.parser = mavlink2.MAVLink(None)
        self.msgs: list[Any] = []

    def send(self, data: bytes) -> None:
        self.msgs.extend(self.parser.parse_buffer(bytes(data)) or [])


class FakeMqtt:
    def __init__(self) -> None:
        self.published: list[tuple[str, dict[str, Any]]] = []

    def publish_nowait(self, topic: str, payload: dict[str, Any]) -> None:
        self.published.append((topic, payload))


@dataclasses.dataclass
class Tick:
    t_s: float
    active: set[str]
    sys_health: int
    est_flags: int
    mag_ratio: float
    mqtt_faults: set[str]


@dataclasses.dataclass
class Harness:
    service: Service
    capture: Capture
    mqtt: FakeMqtt
    db: Path
    ticks: list[Tick] = dataclasses.field(default_factory=list)

    def tick(self) -> None:
        svc = self.service
        svc.bit_tick()
        svc.health_tick()
        svc.flush_faults()
        sys_status = [m for m in self.capture.msgs if m.get_type() == "SYS_STATUS"][-1]
        est = [m for m in self.capture.msgs if m.get_type() == "ESTIMATOR_STATUS"][-1]
        topic, payload = self.mqtt.published[-1]
        assert topic == "health"
        self.ticks.append(
            Tick(
                svc.estimator.output().time_s,
                {f.spec.name for f in svc.bit.active()},
                int(sys_status.onboard_control_sensors_health),
                int(est.flags),
                float(est.mag_ratio),
                {f["name"] for f in payload["faults"]},
            )
        )

    def statustexts(self) -> list[str]:
        return [m.text for m in self.capture.msgs if m.get_type() == "STATUSTEXT"]

    def feed(self, samples: Iterator[Sample] | tuple[Sample, ...], until_s: float | None = None) -> None:
        next_tick = None
        for s in samples:
            if until_s is not None and s.t_s > until_s:
                break
            self.service.push_sample(s)
            if next_tick is None:
                next_tick = s.t_s + TICK_S
            if isinstance(s, ImuSample) and s.t_s >= next_tick:
                next_tick += TICK_S
                self.tick()


def make_harness(tmp_path: Path) -> Harness:
    run, _ = clean_samples()
    svc = Service(load_config(None, overrides(run)))
    cap, mqtt = Capture(), FakeMqtt()
    svc._outputs.append(cap)  # what run() does with the --out links
    svc._mqtt = mqtt
    svc.bit_text_min_interval_s = 0.0  # the rate limit is on the wall clock; this test runs faster
    db = tmp_path / "faults.sqlite"
    svc.faultlog = FaultLog(db)
    return Harness(svc, cap, mqtt, db)


def shown(k: Tick, name: str) -> bool:
    """The four outputs of one tick carry the fault ``name``."""
    scope = CHECK_BY_NAME[name].scope
    ok = k.sys_health & SCOPE_SYS_STATUS[scope] == 0 and name in k.mqtt_faults
    ok = ok and k.est_flags & SCOPE_ESTIMATOR_SET.get(scope, 0) == SCOPE_ESTIMATOR_SET.get(scope, 0)
    ok = ok and k.est_flags & SCOPE_ESTIMATOR_CLEAR.get(scope, 0) == 0
    return ok and (scope != MAG or k.mag_ratio >= 1.0)


def assert_shown_everywhere(h: Harness, names: list[str]) -> None:
    with FaultLog(h.db, readonly=True) as flog:
        logged = {(r["name"], r["event"]) for r in flog.query()}
    texts = h.statustexts()
    for name in names:
        during = [k for k in h.ticks if name in k.active]
        assert during, f"{name} never set"
        assert (name, "set") in logged, name
        assert f"AHRS BIT: {name} FAULT" in texts, name

        assert any(shown(k, name) for k in during), (name, during[:3])


# --------------------------------------------------------------------------------------------------
# Injections on the sample stream: (check names it must fire, time window, transform)

Transform = Callable[[Sample, int], Sample | None]


def imu(f: Callable[[ImuSample, int], ImuSample | None]) -> Transform:
    return lambda s, k: f(s, k) if isinstance(s, ImuSample) else s


def mag(f: Callable[[MagSample, int], MagSample | None]) -> Transform:
    return lambda s, k: f(s, k) if isinstance(s, MagSample) else s


def baro(f: Callable[[BaroSample, int], BaroSample | None]) -> Transform:
    return lambda s, k: f(s, k) if isinstance(s, BaroSample) else s


_frozen: dict[str, Any] = {}


def freeze(kind: str, s: Any, value: Any) -> Any:
    return _frozen.setdefault(kind, value)


NAN3 = (math.nan, math.nan, math.nan)
GYRO_FS = math.radians(2000.0)
ACCEL_FS = 16.0 * 9.80665
_rng = np.random.default_rng(3)

INJECTIONS: list[tuple[list[str], float, Transform]] = [
    (
        ["gyro_magnitude", "est_imu_rejected"],
        0.03,
        imu(lambda s, k: dataclasses.replace(s, gyro_rad_s=NAN3)),
    ),
    (
        ["accel_magnitude"],
        0.03,
        imu(lambda s, k: dataclasses.replace(s, accel_m_s2=(0.0, 0.0, -120.0))),
    ),
    (
        ["gyro_saturation", "accel_saturation", "est_imu_clipping"],
        0.01,
        imu(
            lambda s, k: dataclasses.replace(s, gyro_rad_s=(GYRO_FS, 0.0, 0.0), accel_m_s2=(0, 0, -ACCEL_FS))
        ),
    ),
    (
        ["gyro_stuck", "accel_stuck"],
        0.3,
        imu(
            lambda s, k: dataclasses.replace(
                s,
                gyro_rad_s=freeze("gyro", s, s.gyro_rad_s),
                accel_m_s2=freeze("accel", s, s.accel_m_s2),
            )
        ),
    ),
    (["imu_temperature"], 0.2, imu(lambda s, k: dataclasses.replace(s, temperature_c=120.0))),
    (["imu_dropout"], 0.03, imu(lambda s, k: None)),
    (["imu_time_jump", "est_time_jump"], 0.3, imu(lambda s, k: None)),
    (
        ["imu_jitter"],
        2.0,
        imu(lambda s, k: dataclasses.replace(s, t_s=s.t_s + float(_rng.uniform(-2.4e-3, 2.4e-3)))),
    ),
    (
        ["mag_magnitude"],
        0.2,
        mag(lambda s, k: dataclasses.replace(s, field_gauss=_rotate_z(s.field_gauss, 0.0, 4.0))),
    ),
    (
        ["mag_stuck"],
        0.7,
        mag(lambda s, k: dataclasses.replace(s, field_gauss=freeze("mag", s, s.field_gauss))),
    ),
    (
        ["mag_magnitude", "est_mag_rejected"],
        0.1,
        mag(lambda s, k: dataclasses.replace(s, field_gauss=NAN3)),
    ),
    (["mag_dropout"], 0.2, mag(lambda s, k: None)),
    (
        ["baro_pressure", "est_baro_rejected"],
        0.2,
        baro(lambda s, k: dataclasses.replace(s, pressure_pa=200000.0)),
    ),
    (["baro_temperature"], 0.3, baro(lambda s, k: dataclasses.replace(s, temperature_c=150.0))),
    (
        ["baro_stuck"],
        1.0,
        baro(lambda s, k: dataclasses.replace(s, pressure_pa=freeze("baro", s, s.pressure_pa))),
    ),
    (["baro_dropout"], 0.3, baro(lambda s, k: None)),
    (
        ["baro_glitch", "ratio_baro_height"],
        3.0,
        baro(lambda s, k: dataclasses.replace(s, pressure_pa=s.pressure_pa - 400.0)),
    ),
    (
        ["est_mag_disturbed", "ratio_mag_heading"],
        5.5,
        mag(lambda s, k: dataclasses.replace(s, field_gauss=_rotate_z(s.field_gauss, 60.0, 1.0))),
    ),
]


def _rotate_z(v: tuple[float, float, float], deg: float, scale: float) -> tuple[float, float, float]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (scale * (c * v[0] - s * v[1]), scale * (s * v[0] + c * v[1]), scale * v[2])


T0_S = 8.0  # injections start here, after alignment (each in a fresh service)
AFTER_S = 2.5  # clean samples fed after each injection (every input check clears within 1.5 s)


def injected(transform: Transform, duration_s: float) -> Iterator[Sample]:
    _, samples = clean_samples()
    _frozen.clear()
    for k, s in enumerate(samples):
        out: Sample | None = s
        if T0_S <= s.t_s < T0_S + duration_s:
            out = transform(s, k)
        if out is not None:
            yield out


@functools.cache
def injected_run(index: int) -> Harness:
    _names, duration_s, transform = INJECTIONS[index]
    h = make_harness(Path(tempfile.mkdtemp(prefix=f"bit{index}_")))
    h.feed(injected(transform, duration_s), until_s=T0_S + duration_s + AFTER_S)
    return h


@pytest.mark.parametrize("index", range(len(INJECTIONS)), ids=["+".join(n) for n, *_ in INJECTIONS])
def test_injected_fault_shows_on_all_four_outputs_and_in_the_log(index: int) -> None:
    names, duration_s, _ = INJECTIONS[index]
    # GIVEN a clean flight, WHEN the fault is injected at T0_S for duration_s
    h = injected_run(index)
    # THEN each named check is set (within the window), shown everywhere, logged with its name
    assert_shown_everywhere(h, names)
    with FaultLog(h.db, readonly=True) as flog:
        rows = flog.query()
    for name in names:
        sets = [r["t_s"] for r in rows if r["name"] == name and r["event"] == "set"]
        assert any(T0_S - 0.01 <= t <= T0_S + duration_s + 2.1 for t in sets), (name, sets)
        if not name.startswith(("est_", "ratio_")):
            # AND an input fault clears once the samples are clean again
            assert (name, "cleared") in {(r["name"], r["event"]) for r in rows}, name
            assert name not in h.ticks[-1].active


INPUT_AND_ESTIMATOR_CHECKS = sorted({n for names, *_ in INJECTIONS for n in names})


def test_a_clean_run_raises_no_fault(tmp_path: Path) -> None:
    h = make_harness(tmp_path)
    _, samples = clean_samples()
    h.feed(samples)
    assert all(f.times_set == 0 for f in h.service.bit.faults.values()), [
        (f.spec.name, f.count) for f in h.service.bit.faults.values() if f.times_set
    ]
    assert not [t for t in h.statustexts() if t.startswith("AHRS BIT")]


# --------------------------------------------------------------------------------------------------
# Intermediate and output checks: corrupt the estimator state, tick, restore


def _set_cov(h: Harness, fn: Callable[[np.ndarray[Any, Any]], None]) -> None:
    fn(h.service.estimator._s.filt.covariance)


def _set_nominal(**kw: Any) -> Callable[[Harness], None]:
    def apply(h: Harness) -> None:
        x = h.service.estimator._s.nominal
        for k, v in kw.items():
            setattr(x, k, v)

    return apply


def _set_ratio(aid: str) -> Callable[[Harness], None]:
    def apply(h: Harness) -> None:
        st = h.service.estimator._s.status
        st[aid] = dataclasses.replace(st[aid], test_ratio=9.0)

    return apply


def _asym(p: np.ndarray[Any, Any]) -> None:
    p[0, 1] += 1e-3 * math.sqrt(p[0, 0] * p[1, 1])


def _not_pd(p: np.ndarray[Any, Any]) -> None:
    p[0, 1] = p[1, 0] = 10.0 * math.sqrt(p[0, 0] * p[1, 1])


def _huge(p: np.ndarray[Any, Any]) -> None:
    p[-1, -1] = 1e12


CORRUPTIONS: list[tuple[str, Callable[[Harness], None]]] = [
    ("covariance_asymmetric", lambda h: _set_cov(h, _asym)),
    ("covariance_not_pd", lambda h: _set_cov(h, _not_pd)),
    ("covariance_bounds", lambda h: _set_cov(h, _huge)),
    ("gyro_bias_limit", _set_nominal(gyro_bias_rad_s=(0.5, 0.0, 0.0))),
    ("accel_bias_limit", _set_nominal(accel_bias_m_s2=(0.0, 2.5, 0.0))),
    ("mag_bias_limit", _set_nominal(mag_bias_gauss=(3.0, 0.0, 0.0))),
    ("output_nonfinite", _set_nominal(velocity_ned_m_s=(0.0, 0.0, math.nan))),
    ("quaternion_norm", _set_nominal(quat_wxyz=(1.1, 0.0, 0.0, 0.0))),
    ("altitude_range", _set_nominal(height_m=20000.0)),
    ("climb_rate_range", _set_nominal(velocity_ned_m_s=(0.0, 0.0, -100.0))),
    ("ratio_gravity", _set_ratio("gravity")),
    ("ratio_mag_heading", _set_ratio("mag_heading")),
    ("ratio_baro_height", _set_ratio("baro_height")),
]


@pytest.fixture(scope="module")
def corrupted_run(tmp_path_factory: pytest.TempPathFactory) -> Harness:
    h = make_harness(tmp_path_factory.mktemp("bit_state"))
    _, samples = clean_samples()
    h.feed(samples, until_s=10.0)
    rest = iter(s for s in samples if s.t_s > 10.0)
    for name, corrupt in CORRUPTIONS:
        saved = h.service.estimator.get_state()
        corrupt(h)
        for _ in range(CHECK_BY_NAME[name].set_after + 1):
            h.tick()
        h.service.estimator.set_state(saved)
        for _ in range(CHECK_BY_NAME[name].clear_after + 1):
            h.tick()
    # The estimator's own covariance rebuild: a negative variance, then real samples.
    h.service.estimator._s.filt.covariance[2, 2] = math.nan
    h.feed(rest, until_s=12.0)
    return h


@pytest.mark.parametrize("name", [n for n, _ in CORRUPTIONS] + ["est_covariance_reset"])
def test_intermediate_and_output_faults_show_on_all_four_outputs(corrupted_run: Harness, name: str) -> None:
    assert_shown_everywhere(corrupted_run, [name])
    with FaultLog(corrupted_run.db, readonly=True) as flog:
        events = [r["event"] for r in flog.query(name=name)]
    assert events[:2] == ["set", "cleared"], events


def test_imu_silence_on_the_wall_clock_is_a_fault(tmp_path: Path) -> None:
    h = make_harness(tmp_path)
    _, samples = clean_samples()
    now = [1.0e6]
    h.service.bit.clock = lambda: now[0]
    h.feed(samples, until_s=10.0)
    # WHEN no IMU sample arrives for 1.5 s of wall clock (sample time stands still)
    for _ in range(8):
        now[0] += 0.2
        h.tick()
    # THEN imu_timeout is set and shown, AND it clears with the next sample
    assert_shown_everywhere(h, ["imu_timeout"])
    h.feed(s for s in samples if 10.0 < s.t_s <= 10.5)
    assert "imu_timeout" not in h.ticks[-1].active


def test_every_check_is_fired_by_some_test() -> None:
    fired = (
        set(INPUT_AND_ESTIMATOR_CHECKS)
        | {n for n, _ in CORRUPTIONS}
        | {"est_covariance_reset", "imu_timeout"}
    )
    assert fired == {c.name for c in CHECKS}


# --------------------------------------------------------------------------------------------------
# Debounce


def test_debounce_sets_after_n_failing_and_clears_after_m_passing() -> None:
    now = [1000.0]
    bit = BitMonitor(clock=lambda: now[0])
    spec = CHECK_BY_NAME["mag_magnitude"]
    good, bad = (0.2, 0.0, 0.4), (3.0, 0.0, 0.0)
    t = 0.0
    # GIVEN a healthy stream with one failing sample fewer than set_after, twice
    for _ in range(2):
        for _ in range(spec.set_after - 1):
            t += 0.02
            bit.mag(MagSample(t, bad))
        t += 0.02
        bit.mag(MagSample(t, good))
    # THEN nothing is set, but the failures are counted
    f = bit.faults["mag_magnitude"]
    assert not f.active and f.count == 2 * (spec.set_after - 1) and not bit.drain()
    # WHEN set_after failing samples come in a row
    for _ in range(spec.set_after):
        t += 0.02
        now[0] += 0.02
        bit.mag(MagSample(t, bad))
    events = bit.drain()
    assert [(e.name, e.event) for e in events] == [("mag_magnitude", "set")]
    assert f.active and f.times_set == 1 and f.first_seen_t_s == pytest.approx(0.02)
    assert f.last_seen_t_s == pytest.approx(t) and f.last_seen_wall_s == pytest.approx(now[0])
    bits = fault_bits(bit.active_scopes)
    assert bits.sys_status_clear & SCOPE_SYS_STATUS[MAG] and bits.mag_ratio_floor == 1.0
    # clear_after - 1 passing samples keep it set; one more clears it
    for _ in range(spec.clear_after - 1):
        t += 0.02
        bit.mag(MagSample(t, (0.2 + 1e-6 * t, 0.0, 0.4)))
    assert f.active and not bit.drain()
    t += 0.02
    bit.mag(MagSample(t, (0.2, 0.1, 0.4)))
    assert [(e.name, e.event) for e in bit.drain()] == [("mag_magnitude", "cleared")]
    bits = fault_bits(bit.active_scopes)
    assert not f.active and bits.sys_status_clear == 0 and bits.mag_ratio_floor == 0.0


def test_an_active_fault_logs_occurrences_at_most_every_interval() -> None:
    now = [0.0]
    bit = BitMonitor(clock=lambda: now[0])
    for k in range(600):
        now[0] = k * 0.1
        bit.evaluate("output_nonfinite", True, k * 0.1)
    kinds = [e.event for e in bit.drain()]
    assert kinds[0] == "set" and kinds.count("occurrence") == 5  # 60 s at 10 s intervals
