"""Fault log: SQLite in WAL mode, bounded by rotation, queried by ``mav-ahrs faults``, and durable
across a ``kill -9`` of the service.

The end-to-end case runs the real thing over loopback: the SITL feeder flies ``magdisturb`` (a 20 s
external magnetic disturbance from t = 50 s) at 4x into ``mav-ahrs run`` with a fault-log database,
an MQTT broker and a ground-station socket. The disturbance must appear on all four outputs
(STATUSTEXT, SYS_STATUS mag health bit, ESTIMATOR_STATUS mag_ratio >= 1, the MQTT health ``faults``
list); then the service is SIGKILLed and its database still holds the ``set`` event, which
``mav-ahrs faults --json`` prints.
"""

from __future__ import annotations

import csv
import json
import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
from conftest import (
    HOST,
    MAV_AHRS,
    Gcs,
    MqttCollector,
    ServiceProcess,
    free_udp_port,
    site_overrides,
    stop_process,
)

from mav_ahrs.health.bit import FaultEvent
from mav_ahrs.health.faultlog import FaultLog, parse_since, rows_to_csv, rows_to_json
from mav_ahrs.io.mavlink.health_bits import SCOPE_SYS_STATUS
from sitl.scenario import load_scenario


def event(name: str, k: int, wall_s: float = 1.0e9, kind: str = "set") -> FaultEvent:
    return FaultEvent(name, 4, kind, 0.1 * k, wall_s + k, k, {"value": float(k), "bad": float("nan")})


def test_wal_mode_write_query_and_export(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FaultLog(db) as flog:
        assert flog.write([event("gyro_stuck", k) for k in range(5)]) == 5
        flog.write([event("baro_glitch", 5, kind="cleared")])
    with sqlite3.connect(db) as raw:
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    with FaultLog(db, readonly=True) as flog:
        rows = flog.query()
        assert [r["name"] for r in rows] == ["gyro_stuck"] * 5 + ["baro_glitch"]
        assert rows[0]["detail"] == {"value": 0.0, "bad": None}  # NaN stored as null (strict JSON)
        assert rows[-1]["event"] == "cleared" and rows[-1]["wall_iso"].startswith("2001-09-09T01:46:45")
        assert [r["count"] for r in flog.query(since_wall_s=1.0e9 + 3)] == [3, 4, 5]
        assert len(flog.query(name="baro_glitch")) == 1
        assert [r["count"] for r in flog.query(limit=2)] == [4, 5]
    parsed = list(csv.DictReader(rows_to_csv(rows).splitlines()))
    assert parsed[2]["name"] == "gyro_stuck" and json.loads(parsed[2]["detail"]) == {
        "value": 2.0,
        "bad": None,
    }
    assert json.loads(rows_to_json(rows))[5]["event"] == "cleared"


def test_rotation_bounds_the_row_count(tmp_path: Path) -> None:
    with FaultLog(tmp_path / "f.sqlite", max_rows=100) as flog:
        for batch in range(30):
            flog.write([event("imu_jitter", 10 * batch + i) for i in range(10)])
        assert flog.count() == 100
        counts = [r["count"] for r in flog.query()]
        assert counts == list(range(200, 300))  # the newest survive


def test_since_accepts_seconds_or_iso() -> None:
    assert parse_since("60", now=1000.0) == 940.0
    assert parse_since("2026-01-01T00:00:00") == parse_since("2026-01-01T00:00:00+00:00")
    with pytest.raises(ValueError, match="--since"):
        parse_since("yesterday")


def test_cli_prints_json_table_and_exports_csv(tmp_path: Path) -> None:
    db = tmp_path / "f.sqlite"
    with FaultLog(db) as flog:
        flog.write([event("mag_stuck", 1), event("mag_stuck", 2, kind="cleared")])
    out = subprocess.run([MAV_AHRS, "faults", "--db", str(db), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert [(r["name"], r["event"]) for r in json.loads(out.stdout)] == [
        ("mag_stuck", "set"),
        ("mag_stuck", "cleared"),
    ]
    export = tmp_path / "f.csv"
    out = subprocess.run(
        [MAV_AHRS, "faults", "--db", str(db), "--since", "2001-09-09T01:46:42", "--export", str(export)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0 and "mag_stuck" in out.stdout and "cleared" in out.stdout
    assert len(list(csv.DictReader(export.open()))) == 1  # since 01:46:42 = after the 'set' event
    missing = subprocess.run([MAV_AHRS, "faults", "--db", str(tmp_path / "nope.sqlite")], capture_output=True)
    assert missing.returncode == 2 and b"no fault log" in missing.stderr


# --------------------------------------------------------------------------------------------------
# End to end: SITL magdisturb -> mav-ahrs run (UDP, MQTT, fault log) -> SIGKILL -> the log survives


def test_fault_log_survives_kill_9_and_the_fault_shows_on_all_outputs(
    tmp_path: Path, start_service: Any, broker: Any
) -> None:
    pytest.importorskip("aiomqtt")
    db = tmp_path / "faults.sqlite"
    in_port, gcs_port = free_udp_port(), free_udp_port()
    gcs = Gcs(gcs_port)
    mqtt = MqttCollector(broker.port, "bit")
    mqtt.start()
    assert mqtt.ready.wait(30.0)
    site = site_overrides(SimpleNamespace(site=load_scenario("magdisturb").site))
    svc: ServiceProcess = start_service(
        "--input",
        f"udpin:{HOST}:{in_port}",
        "--out",
        f"udpout:{HOST}:{gcs_port}",
        "--mqtt",
        broker.url("bit"),
        "--set",
        f"faults.db={json.dumps(str(db))}",
        "--set",
        "rates.health_hz=5",
        *site,
    )
    svc.wait_up()  # its port is bound (no fixed sleep: a loaded machine may take longer)
    # 4x, not 10x: on a loaded 2-core machine a 10x feeder (2000 IMU samples/s) outran the service,
    # whose input queue then shed samples (IMU time jumps) and the fault came too late. Every wait
    # below is on a condition with a generous deadline; none depends on the feeder keeping real time.
    feeder = subprocess.Popen(
        [
            sys.executable, "-m", "sitl", "--scenario", "magdisturb", "--duration", "75", "--speed", "4",
            "--udp", f"{HOST}:{in_port}", "--quiet",
        ]
    )
    try:
        # WHEN the external disturbance starts (t = 50 s of flight, 12.5 s of wall clock at 4x)
        def fault_text(m: Any) -> bool:
            return bool(m.get_type() == "STATUSTEXT" and m.text == "AHRS BIT: est_mag_disturbed FAULT")

        assert gcs.pump(180.0, until=fault_text), [m.text for m in gcs.of("STATUSTEXT")]
        after = len(gcs.received)  # what the service sent after the fault text, in its order
        # THEN the next SYS_STATUS shows the mag unhealthy and ESTIMATOR_STATUS its ratio at the limit
        assert gcs.pump(60.0, until=lambda m: m.get_type() == "SYS_STATUS"), "no SYS_STATUS after the fault"
        sys_status = [m for m in gcs.received[after:] if m.get_type() == "SYS_STATUS"]
        assert sys_status[0].onboard_control_sensors_health & SCOPE_SYS_STATUS["mag"] == 0
        assert gcs.pump(
            60.0, until=lambda m: m.get_type() == "ESTIMATOR_STATUS" and m.mag_ratio >= 1.0
        ), [m.mag_ratio for m in gcs.received[after:] if m.get_type() == "ESTIMATOR_STATUS"]

        # AND the MQTT health payload lists the fault
        def mqtt_lists_fault() -> bool:
            health = [p for t, p in list(mqtt.messages) if t == "bit/health"]
            return any("est_mag_disturbed" in {f["name"] for f in p.get("faults", [])} for p in health)

        deadline = time.monotonic() + 60.0
        while not mqtt_lists_fault() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert mqtt_lists_fault()
        # WHEN the service is killed with SIGKILL
        svc.proc.kill()
        svc.proc.wait(30.0)
    finally:
        stop_process(feeder)
        mqtt.stop.set()
        gcs.close()
    # THEN the fault log still holds the event, and the CLI prints it
    with FaultLog(db, readonly=True) as flog:
        rows = flog.query(name="est_mag_disturbed")
    assert rows and rows[0]["event"] == "set" and 45.0 < rows[0]["t_s"] < 60.0, rows
    out = subprocess.run([MAV_AHRS, "faults", "--db", str(db), "--json"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert ("est_mag_disturbed", "set") in {(r["name"], r["event"]) for r in json.loads(out.stdout)}
