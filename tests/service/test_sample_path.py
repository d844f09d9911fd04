"""The one way a sample takes (issue #10): a RAW_IMU packet reaches the ATTITUDE_QUATERNION it produces
through the pipeline, without re-entering the service's composition root.

GIVEN a service fed a SITL stream in-process until its attitude is being sent
WHEN one more RAW_IMU packet arrives and the Python calls it causes are traced (sys.setprofile)
THEN the calls run link parser -> io/mavlink decode -> pipeline -> core estimator -> service outputs
     -> io/mavlink encode -> the link, an ATTITUDE_QUATERNION goes out, and no function of
     service/app.py runs on the way.
"""

from __future__ import annotations

import sys
from pathlib import Path
from types import FrameType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from test_robustness import Capture, overrides, scenario

import mav_ahrs
from mav_ahrs.config import load_config
from mav_ahrs.service import Service

PACKAGE = Path(mav_ahrs.__file__).resolve().parent
RAW_IMU_ID = mavlink2.MAVLINK_MSG_ID_RAW_IMU


def _room(frame: FrameType) -> str | None:
    """'service/app.py', 'core/...', ... for a frame in mav_ahrs, else None."""
    try:
        rel = Path(frame.f_code.co_filename).resolve().relative_to(PACKAGE)
    except ValueError:
        return None
    return rel.as_posix()


def test_a_raw_imu_packet_reaches_attitude_quaternion_through_the_pipeline_not_the_app() -> None:
    run, packets = scenario()
    service = Service(load_config(None, overrides(run)))
    capture = Capture()
    service._outputs.append(capture)
    imu = [p for p in packets if p.msg_id == RAW_IMU_ID]
    assert len(imu) > 600
    feed_until = imu[500].t_s
    rest = iter(p for p in packets if p.t_s > feed_until)
    for p in packets:
        if p.t_s > feed_until:
            break
        service.feed_bytes(p.data)
    assert capture.frames, "no outputs before the traced packet"

    entered: list[str] = []  # the mav_ahrs files called into, in order (repeats collapsed)

    def profile(frame: FrameType, event: str, _arg: Any) -> None:
        if event == "call":
            room = _room(frame)
            if room is not None and (not entered or entered[-1] != room):
                entered.append(room)

    # The next RAW_IMU whose processing sends an ATTITUDE_QUATERNION (at 50 Hz: one in four at 200 Hz).
    for p in rest:
        if p.msg_id != RAW_IMU_ID:
            service.feed_bytes(p.data)
            continue
        entered.clear()
        before = len(capture.frames)
        sys.setprofile(profile)
        try:
            service.feed_bytes(p.data)
        finally:
            sys.setprofile(None)
        parser = mavlink2.MAVLink(None)
        sent = [m for f in capture.frames[before:] for m in parser.parse_buffer(f) or []]
        if any(m.get_type() == "ATTITUDE_QUATERNION" for m in sent):
            break
    else:
        raise AssertionError("no RAW_IMU produced an ATTITUDE_QUATERNION")

    assert "service/app.py" not in entered, entered
    path = [r for r in entered if r.split("/")[0] in ("io", "pipeline", "core", "service")]

    def first(prefix: str) -> int:
        idx = [i for i, r in enumerate(path) if r.startswith(prefix)]
        assert idx, f"{prefix} never entered: {path}"
        return idx[0]

    order = [
        first("service/inbound.py"),
        first("io/mavlink/decode"),
        first("pipeline/path.py"),
        first("core/"),
        first("service/outputs.py"),
        first("io/mavlink/encode.py"),
    ]
    assert order == sorted(order), path

