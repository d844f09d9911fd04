"""Encode a :class:`SimulationRun` as the MAVLink 2 stream an autopilot would send.

Uses pymavlink's generated ``ardupilotmega`` v2.0 dialect purely as a codec (no mavutil, no
environment-variable dialect selection). Messages and units follow ArduPilot:

* RAW_IMU: time_usec; accel mg, gyro mrad/s, mag mgauss (int16, body FRD); id 0; temperature cdegC.
* SCALED_IMU / SCALED_IMU2: time_boot_ms; same units (one simulated IMU feeds both).
* HIGHRES_IMU: SI (m/s^2, rad/s, gauss), abs_pressure hPa, pressure_alt m, temperature degC;
  ``fields_updated`` sets the mag bits only with a fresh mag sample and the pressure bits only with
  a fresh baro sample (values are stale repeats otherwise).
* SCALED_PRESSURE: time_boot_ms, press_abs hPa, temperature cdegC.
* HEARTBEAT at 1 Hz as an ArduPilot vehicle (quadrotor, fixed wing; generic for a hand-held).
* Only for scenarios with those models: GPS_RAW_INT, GLOBAL_POSITION_INT (GNSS), VFR_HUD and
  SCALED_PRESSURE2 (airspeed; SCALED_PRESSURE then carries the differential pressure, as ArduPilot's
  instance 0 does), SYS_STATUS (battery current).

Like ArduCopter, IMU messages between magnetometer updates repeat the last mag value.
Impairments (all deterministic per seed): timestamp jitter, send-time jitter, drops, duplicates.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from .atmosphere import altitude_from_pressure
from .simulation import SimulationRun

G_MG = 9.80665e-3  # m/s^2 per mg (ArduPilot's GRAVITY_MSS / 1000)

MESSAGE_CHOICES = (
    "raw_imu", "scaled_imu", "scaled_imu2", "highres_imu", "scaled_pressure", "gps_raw_int",
    "global_position_int", "vfr_hud", "scaled_pressure2", "sys_status",
)  # fmt: skip
DEFAULT_MESSAGES = ("raw_imu", "scaled_pressure")
IMU_MESSAGES = ("raw_imu", "scaled_imu", "scaled_imu2", "highres_imu")

HR_ACC = (
    mavlink2.HIGHRES_IMU_UPDATED_XACC | mavlink2.HIGHRES_IMU_UPDATED_YACC | mavlink2.HIGHRES_IMU_UPDATED_ZACC
)
HR_GYRO = (
    mavlink2.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO
)
HR_MAG = (
    mavlink2.HIGHRES_IMU_UPDATED_XMAG | mavlink2.HIGHRES_IMU_UPDATED_YMAG | mavlink2.HIGHRES_IMU_UPDATED_ZMAG
)
HR_BARO = mavlink2.HIGHRES_IMU_UPDATED_ABS_PRESSURE | mavlink2.HIGHRES_IMU_UPDATED_PRESSURE_ALT
HR_TEMP = mavlink2.HIGHRES_IMU_UPDATED_TEMPERATURE


@dataclass(frozen=True)
class Impairments:
    jitter_ms: float = 0.0  # timestamps: +/- jitter/2 uniform; send time: + U(0, jitter) latency
    drop_prob: float = 0.0  # per packet
    dup_prob: float = 0.0  # per delivered packet: sent twice (same bytes, same seq)


@dataclass(frozen=True)
class Packet:
    t_s: float  # simulated send time, seconds from power-on
    msg_id: int
    data: bytes



def heartbeat_type(run: SimulationRun) -> int:
    """MAV_TYPE for the run's HEARTBEAT. A multirotor is a QUADROTOR only when it flies by the
    rotor-drag physics (thrust along body -Z): the older kinematic scenarios move a rigid body
    along a path, which no rotor-drag model describes, so they announce a generic vehicle."""
    if run.vehicle == "fixedwing":
        return int(mavlink2.MAV_TYPE_FIXED_WING)
    if run.vehicle == "multirotor" and "rotor_drag" in run.new_models:
        return int(mavlink2.MAV_TYPE_QUADROTOR)
    return int(mavlink2.MAV_TYPE_GENERIC)

def parse_messages(spec: str | Sequence[str]) -> tuple[str, ...]:
    names = [s.strip().lower() for s in (spec.split(",") if isinstance(spec, str) else spec) if s.strip()]
    bad = [n for n in names if n not in MESSAGE_CHOICES]
    if bad:
        raise ValueError(f"unknown message(s) {bad}; choose from {', '.join(MESSAGE_CHOICES)}")
    return tuple(dict.fromkeys(names))


def default_messages(run: SimulationRun) -> tuple[str, ...]:
    """What an ArduPilot vehicle with this run's sensors streams: the base set plus GNSS, airspeed
    and battery messages when the scenario models them (so older scenarios' streams are unchanged)."""
    out = list(DEFAULT_MESSAGES)
    if run.gnss is not None:
        out += ["gps_raw_int", "global_position_int"]
    if run.airspeed is not None:
        out += ["vfr_hud", "scaled_pressure2"]
    if run.power_t_s is not None:
        out.append("sys_status")
    return tuple(out)


def _deg_e7(rad: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.round(np.degrees(rad) * 1e7).astype(np.int64)


def _cdeg_0_36000(rad: NDArray[np.float64]) -> NDArray[np.int64]:
    c = np.round(np.mod(np.degrees(rad), 360.0) * 100.0).astype(np.int64)
    out: NDArray[np.int64] = np.where(c >= 36000, c - 36000, c)
    return out


def _latest_index(t_src: NDArray[np.float64], t: NDArray[np.float64]) -> NDArray[np.int64]:
    """Index of the newest source sample at or before each t (-1 if none); tolerant to float noise."""
    return np.searchsorted(t_src, t + 1e-9, side="right").astype(np.int64) - 1


def _jittered_stamps(
    t: NDArray[np.float64], jitter_s: float, rng: np.random.Generator, scale: float
) -> NDArray[np.int64]:
    """Integer timestamps (units of 1/scale s) with optional jitter, kept strictly increasing."""
    tj = t + (rng.uniform(-0.5, 0.5, len(t)) * jitter_s if jitter_s > 0 else 0.0)
    stamps = np.round(np.maximum(tj, 0.0) * scale).astype(np.int64)
    if len(stamps) > 1:
        # Monotonic like a real clock: never repeat or go back.
        stamps = np.maximum.accumulate(stamps - np.arange(len(stamps))) + np.arange(len(stamps))
    return stamps


def _i16(x: NDArray[np.float64]) -> NDArray[np.int64]:
    return np.clip(np.round(x), -32768, 32767).astype(np.int64)


def encode_run(
    run: SimulationRun,
    messages: Sequence[str] | None = None,
    sysid: int = 1,
    compid: int = 1,
    impairments: Impairments | None = None,
    heartbeat_hz: float = 1.0,
) -> Iterator[Packet]:
    """Yield packets in send order. Deterministic in (run.scenario, run.seed, settings).
    ``messages=None``: :func:`default_messages` for the run."""
    imp = impairments or Impairments()
    messages = parse_messages(default_messages(run) if messages is None else messages)
    # Own stream (tag "MAVL"), so impairments never disturb the sensor streams.
    ss = np.random.SeedSequence([run.seed, zlib.crc32(run.scenario.encode()), 0x4D41564C])
    r_ts, r_send, r_drop, r_dup = (np.random.default_rng(s) for s in ss.spawn(4))
    jit = imp.jitter_ms * 1e-3
    mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)

    imu, mag, baro = run.imu, run.mag, run.baro
    n = len(imu.t_s)
    # Freshness of mag/baro for each IMU message, and the (stale-repeated) values to send.
    jm = _latest_index(mag.t_s, imu.t_s)
    jb = _latest_index(baro.t_s, imu.t_s)
    mag_fresh = (jm >= 0) & (jm > np.concatenate([[-1], jm[:-1]]))
    baro_fresh = (jb >= 0) & (jb > np.concatenate([[-1], jb[:-1]]))
    mag_val = np.where((jm >= 0)[:, None], mag.field_gauss[np.maximum(jm, 0)], 0.0)
    p_val = np.where(jb >= 0, baro.pressure_pa[np.maximum(jb, 0)], 0.0)
    alt_val = np.where(jb >= 0, altitude_from_pressure(np.where(jb >= 0, p_val, 101325.0)), 0.0)

    t_us = _jittered_stamps(imu.t_s, jit, r_ts, 1e6)
    t_ms = t_us // 1000
    acc_mg = _i16(imu.accel_m_s2 / G_MG)
    gyr_mrad = _i16(imu.gyro_rad_s * 1e3)
    mag_mg = _i16(mag_val * 1e3)
    temp_cdeg = np.clip(np.round(imu.temperature_c * 100.0), -32768, 32767).astype(np.int64)
    temp_cdeg[temp_cdeg == 0] = 1  # 0 means "no temperature" in MAVLink
    fields = np.full(n, HR_ACC | HR_GYRO | HR_TEMP, dtype=np.int64)
    fields[mag_fresh] |= HR_MAG
    fields[baro_fresh] |= HR_BARO

    b_ms = _jittered_stamps(baro.t_s, jit, r_ts, 1e6) // 1000
    b_temp = np.clip(np.round(baro.temperature_c * 100.0), -32768, 32767).astype(np.int64)
    b_temp[b_temp == 0] = 1

    vtype = heartbeat_type(run)
    # Opt-in streams (after the draws above, so older scenarios' jittered stamps are unchanged).
    gnss, glob, air = run.gnss, run.global_position, run.airspeed
    want = {name: name in messages for name in MESSAGE_CHOICES}
    g_us = _jittered_stamps(gnss.t_s, jit, r_ts, 1e6) if gnss is not None else np.zeros(0, np.int64)
    gp_ms = _jittered_stamps(glob.t_s, jit, r_ts, 1e6) // 1000 if glob is not None else np.zeros(0, np.int64)
    a_ms = _jittered_stamps(air.t_s, jit, r_ts, 1e6) // 1000 if air is not None else np.zeros(0, np.int64)
    diff_hpa = np.zeros(len(baro.t_s))
    if air is not None:  # ArduPilot fills SCALED_PRESSURE.press_diff from airspeed instance 0
        ja = _latest_index(air.t_s, baro.t_s)
        diff_hpa = np.where(ja >= 0, air.diff_pressure_pa[np.maximum(ja, 0)], 0.0) / 100.0
    heading_air = np.zeros(0)
    if air is not None:
        from .simulation import _interp_heading  # the truth heading for VFR_HUD (autopilot's EKF)

        heading_air = _interp_heading(run, air.t_s)
    stat = [(a, b) for lab, a, b in run.windows if lab == "stationary" and a == 0.0]
    ground_end = stat[0][1] if stat else 0.0
    t_hb = np.arange(0.0, run.duration_s + 1e-9, 1.0 / heartbeat_hz) if heartbeat_hz > 0 else np.zeros(0)

    # Schedule: (time, kind, index); at equal times heartbeat, then IMU, then baro.
    want_baro = "scaled_pressure" in messages
    imu_msgs = [m for m in messages if m in IMU_MESSAGES]
    extra_sched: list[tuple[int, NDArray[np.float64]]] = []
    if gnss is not None and want["gps_raw_int"]:
        extra_sched.append((3, gnss.t_s))
    if glob is not None and want["global_position_int"]:
        extra_sched.append((4, glob.t_s))
    if air is not None and want["vfr_hud"]:
        extra_sched.append((5, air.t_s))
    if air is not None and want["scaled_pressure2"]:
        extra_sched.append((6, air.t_s))
    if run.power_t_s is not None and want["sys_status"]:
        extra_sched.append((7, run.power_t_s))
    sched_t = [t_hb]
    sched_k = [np.zeros(len(t_hb), dtype=np.int64)]
    sched_i = [np.arange(len(t_hb))]
    if imu_msgs:
        sched_t.append(imu.t_s)
        sched_k.append(np.ones(n, dtype=np.int64))
        sched_i.append(np.arange(n))
    if want_baro:
        sched_t.append(baro.t_s)
        sched_k.append(np.full(len(baro.t_s), 2, dtype=np.int64))
        sched_i.append(np.arange(len(baro.t_s)))
    for kind_no, times in extra_sched:
        sched_t.append(times)
        sched_k.append(np.full(len(times), kind_no, dtype=np.int64))
        sched_i.append(np.arange(len(times)))
    st, sk, si = np.concatenate(sched_t), np.concatenate(sched_k), np.concatenate(sched_i)
    order = np.lexsort((sk, st))
    st, sk, si = st[order], sk[order], si[order]

    last_send = 0.0
    for t, kind, i in zip(st.tolist(), sk.tolist(), si.tolist(), strict=True):
        msgs: list[mavlink2.MAVLink_message] = []
        if kind == 0:
            # Disarmed/standby during the initial stationary window, armed/active afterwards.
            on_ground = t < ground_end
            status = mavlink2.MAV_STATE_STANDBY if on_ground else mavlink2.MAV_STATE_ACTIVE
            mode = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if not on_ground:
                mode |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
            msgs.append(mav.heartbeat_encode(vtype, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, mode, 0, status))
        elif kind == 1:
            a, g, mg = acc_mg[i], gyr_mrad[i], mag_mg[i]
            for name in imu_msgs:
                if name == "raw_imu":
                    msgs.append(
                        mav.raw_imu_encode(
                            int(t_us[i]),
                            int(a[0]),
                            int(a[1]),
                            int(a[2]),
                            int(g[0]),
                            int(g[1]),
                            int(g[2]),
                            int(mg[0]),
                            int(mg[1]),
                            int(mg[2]),
                            0,
                            int(temp_cdeg[i]),
                        )
                    )
                elif name in ("scaled_imu", "scaled_imu2"):
                    enc = mav.scaled_imu_encode if name == "scaled_imu" else mav.scaled_imu2_encode
                    msgs.append(
                        enc(
                            int(t_ms[i]),
                            int(a[0]),
                            int(a[1]),
                            int(a[2]),
                            int(g[0]),
                            int(g[1]),
                            int(g[2]),
                            int(mg[0]),
                            int(mg[1]),
                            int(mg[2]),
                            int(temp_cdeg[i]),
                        )
                    )
                else:
                    acc, gyr, mv = imu.accel_m_s2[i], imu.gyro_rad_s[i], mag_val[i]
                    msgs.append(
                        mav.highres_imu_encode(
                            int(t_us[i]),
                            float(acc[0]),
                            float(acc[1]),
                            float(acc[2]),
                            float(gyr[0]),
                            float(gyr[1]),
                            float(gyr[2]),
                            float(mv[0]),
                            float(mv[1]),
                            float(mv[2]),
                            float(p_val[i]) / 100.0,
                            0.0,
                            float(alt_val[i]),
                            float(imu.temperature_c[i]),
                            int(fields[i]),
                            0,
                        )
                    )
        elif kind == 2:
            msgs.append(
                mav.scaled_pressure_encode(
                    int(b_ms[i]), float(baro.pressure_pa[i]) / 100.0, float(diff_hpa[i]), int(b_temp[i]), 0
                )
            )
        else:
            msgs.append(_extra_message(mav, run, kind, i, g_us, gp_ms, a_ms, heading_air, b_temp))
        for msg in msgs:
            data = bytes(msg.pack(mav))
            # pack() does not advance the sequence (only MAVLink.send does); a real autopilot counts
            # every packet, even one the link later drops, so receivers can measure loss.
            mav.seq = (mav.seq + 1) % 256
            send = t + (float(r_send.uniform(0.0, jit)) if jit > 0 else 0.0)
            last_send = max(last_send, send)  # a link delays but does not reorder
            if imp.drop_prob > 0 and r_drop.random() < imp.drop_prob:
                continue
            pkt = Packet(last_send, msg.get_msgId(), data)
            yield pkt
            if imp.dup_prob > 0 and r_dup.random() < imp.dup_prob:
                yield pkt


def _extra_message(
    mav: mavlink2.MAVLink,
    run: SimulationRun,
    kind: int,
    i: int,
    g_us: NDArray[np.int64],
    gp_ms: NDArray[np.int64],
    a_ms: NDArray[np.int64],
    heading_air: NDArray[np.float64],
    b_temp: NDArray[np.int64],
) -> mavlink2.MAVLink_message:
    """GPS_RAW_INT (3), GLOBAL_POSITION_INT (4), VFR_HUD (5), SCALED_PRESSURE2 (6), SYS_STATUS (7)."""
    if kind == 3:
        g = run.gnss
        assert g is not None
        v = g.vel_ned_m_s[i]
        gs = float(np.hypot(v[0], v[1]))
        alt_mm = int(round(float(g.alt_m[i]) * 1000.0))
        return mav.gps_raw_int_encode(
            int(g_us[i]), int(g.fix_type[i]), int(_deg_e7(g.lat_rad[i : i + 1])[0]),
            int(_deg_e7(g.lon_rad[i : i + 1])[0]), alt_mm, int(round(g.hdop[i] * 100)),
            int(round(g.vdop[i] * 100)), int(round(gs * 100.0)),
            int(_cdeg_0_36000(np.array([math.atan2(v[1], v[0])]))[0]), int(g.satellites[i]),
            alt_mm, int(round(g.h_acc_m[i] * 1000)), int(round(g.v_acc_m[i] * 1000)),
            int(round(g.vel_acc_m_s[i] * 1000)), 0, 0,
        )  # fmt: skip
    if kind == 4:
        p = run.global_position
        assert p is not None
        vel = np.clip(np.round(p.vel_ned_m_s[i] * 100.0), -32768, 32767).astype(int)
        return mav.global_position_int_encode(
            int(gp_ms[i]), int(_deg_e7(p.lat_rad[i : i + 1])[0]), int(_deg_e7(p.lon_rad[i : i + 1])[0]),
            int(round(float(p.alt_m[i]) * 1000.0)), int(round(float(p.relative_alt_m[i]) * 1000.0)),
            int(vel[0]), int(vel[1]), int(vel[2]), int(_cdeg_0_36000(p.heading_rad[i : i + 1])[0]),
        )  # fmt: skip
    a = run.airspeed
    if kind in (5, 6):
        assert a is not None
        t = float(a.t_s[i])
        if kind == 6:
            jb = int(_latest_index(run.baro.t_s, np.array([t]))[0])
            p_abs = float(run.baro.pressure_pa[max(jb, 0)]) / 100.0 if jb >= 0 else 0.0
            tb = int(b_temp[max(jb, 0)]) if jb >= 0 else 1
            return mav.scaled_pressure2_encode(
                int(a_ms[i]), p_abs, float(a.diff_pressure_pa[i]) / 100.0, tb, tb
            )
        k = min(int(np.searchsorted(run.truth.t_s, t - 1e-9)), len(run.truth.t_s) - 1)
        v = run.truth.vel_ned_m_s[k]
        thr = 0
        if run.power_t_s is not None and run.power_throttle is not None:
            thr = int(round(100 * float(np.interp(t, run.power_t_s, run.power_throttle))))
        hdg = int(round(math.degrees(float(heading_air[i])))) % 360
        return mav.vfr_hud_encode(
            float(a.eas_m_s[i]),
            float(np.hypot(v[0], v[1])),
            hdg,
            thr,
            float(run.truth.alt_m[k]),
            float(-v[2]),
        )
    assert run.power_current_a is not None and run.power_voltage_v is not None
    sensors = (
        mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | mavlink2.MAV_SYS_STATUS_SENSOR_BATTERY
        | (mavlink2.MAV_SYS_STATUS_SENSOR_GPS if run.gnss is not None else 0)
    )  # fmt: skip
    return mav.sys_status_encode(
        sensors, sensors, sensors, 300, int(round(float(run.power_voltage_v[i]) * 1000.0)),
        int(np.clip(round(float(run.power_current_a[i]) * 100.0), 0, 32767)), -1, 0, 0, 0, 0, 0, 0,
    )  # fmt: skip


def encode_bytes(run: SimulationRun, **kwargs: object) -> bytes:
    """All packets concatenated (convenience for tests and files)."""
    return b"".join(p.data for p in encode_run(run, **kwargs))  # type: ignore[arg-type]


__all__ = [
    "DEFAULT_MESSAGES", "MESSAGE_CHOICES", "Impairments", "Packet", "default_messages", "encode_bytes",
    "encode_run",
]  # fmt: skip
