"""Ingest's clock validation and source selection (issue #9), message by message with arrival times:
named rejections, never a new time base, except a genuine reboot."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mav_ahrs.io.mavlink.decode import Ingest, IngestConfig
from mav_ahrs.io.samples import ImuSample


class Sender:
    def __init__(self, sysid: int = 1, compid: int = 1) -> None:
        self.mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.rx = mavlink2.MAVLink(None)

    def wire(self, msg: Any) -> Any:
        (parsed,) = self.rx.parse_buffer(msg.pack(self.mav))
        return parsed

    def heartbeat(self) -> Any:
        return self.wire(self.mav.heartbeat_encode(2, mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3))

    def imu(self, t_us: int, k: int = 0) -> Any:
        return self.wire(
            self.mav.raw_imu_encode(t_us, k % 3, 0, -1000, 0, 0, 0, 200 + k % 7, 0, 450, 0, 2500)
        )

    def system_time(self, boot_ms: int) -> Any:
        return self.wire(self.mav.system_time_encode(0, boot_ms))


def imu_times(out: list[Any]) -> list[float]:
    return [s.t_s for s in out if isinstance(s, ImuSample)]


def stream(ingest: Ingest, ap: Sender, t0_us: int, n: int, wall0: float, dt: float = 0.005) -> list[float]:
    out: list[Any] = []
    for k in range(n):
        out += ingest.feed(ap.imu(t0_us + int(k * dt * 1e6), k), wall0 + k * dt)
    return imu_times(out)


def test_far_future_and_invalid_stamps_are_named_rejections_not_a_time_base() -> None:
    ingest, ap = Ingest(IngestConfig()), Sender()
    ingest.feed(ap.heartbeat(), 0.0)
    assert len(stream(ingest, ap, 1_000_000, 50, 0.0)) == 50
    # WHEN one stamp is 2**64-1, one an hour ahead
    assert not ingest.feed(ap.imu(2**64 - 1), 0.26)
    assert not ingest.feed(ap.imu(3_600_000_000), 0.26)
    # THEN the stream goes on on its own clock
    assert stream(ingest, ap, 1_250_000, 10, 0.26)[0] == 1.25
    c = ingest.counters
    assert (c["imu_time_invalid"], c["imu_time_jump"], c["imu_reboots"], c["imu_clock_changes"]) == (
        1,
        1,
        0,
        0,
    )


def test_a_gap_as_long_as_the_wall_clock_silence_is_an_outage_accepted_at_once() -> None:
    ingest, ap = Ingest(IngestConfig()), Sender()
    stream(ingest, ap, 1_000_000, 20, 0.0)
    # 10 s of silence on the wall clock, then the stream 10 s on
    assert stream(ingest, ap, 11_100_000, 5, 10.1) == pytest.approx([11.1, 11.105, 11.11, 11.115, 11.12])
    assert ingest.counters["imu_gaps"] == 1 and ingest.counters["imu_time_jump"] == 0


def test_a_clock_half_a_second_ahead_beside_ours_is_two_clocks_and_refused() -> None:
    ingest, ap = Ingest(IngestConfig()), Sender()
    ingest.feed(ap.heartbeat(), 0.0)
    stream(ingest, ap, 1_000_000, 50, 0.0)
    accepted = []
    for k in range(200):  # interleaved: ours, then the spoofer's 0.5 s ahead
        t, wall = 1_250_000 + k * 5000, 0.25 + k * 0.005
        accepted += imu_times(ingest.feed(ap.imu(t, k), wall))
        accepted += imu_times(ingest.feed(ap.imu(t + 500_000, k + 1), wall + 0.001))
    assert len(accepted) == 200 and max(accepted) < 2.3  # every one of ours, none of its
    assert ingest.counters["imu_two_clocks"] == 1 and "imu" in ingest.two_clocks  # mag rides in RAW_IMU
    assert ingest.counters["imu_clock_changes"] == 0


def test_a_reboot_is_followed_after_consistent_samples_while_the_old_clock_is_silent() -> None:
    cfg = IngestConfig(clock_confirm_n=10)
    ingest, ap = Ingest(cfg), Sender()
    stream(ingest, ap, 60_000_000, 20, 0.0)
    times = stream(ingest, ap, 5_000, 15, 0.2)  # the clock restarts near zero
    assert times == pytest.approx([0.005 * (k + 1) for k in range(9, 15)])  # from the 10th sample on
    assert ingest.counters["imu_reboots"] == 1 and ingest.counters["imu_time_back"] == 9


def test_system_time_boot_change_follows_the_new_clock_at_once() -> None:
    ingest, ap = Ingest(IngestConfig()), Sender()
    ingest.feed(ap.system_time(60_000), 0.0)
    stream(ingest, ap, 60_000_000, 20, 0.0)
    ingest.feed(ap.system_time(10), 0.2)
    assert stream(ingest, ap, 20_000, 3, 0.2) == pytest.approx([0.02, 0.025, 0.03])
    assert ingest.counters["boot_changes"] == 1 and ingest.counters["imu_reboots"] == 1


def test_the_source_is_system_and_component() -> None:
    ingest, ap, spoof = Ingest(IngestConfig()), Sender(1, 1), Sender(1, 2)
    ingest.feed(ap.heartbeat(), 0.0)
    assert ingest.source == (1, 1)
    assert not ingest.feed(spoof.imu(1000), 0.0)
    assert ingest.feed(ap.imu(1000), 0.0)
    assert ingest.counters["wrong_component"] == 1


def test_a_fake_first_autopilot_yields_only_once_it_is_silent() -> None:
    ingest, fake, real = Ingest(IngestConfig(source_silent_s=2.0)), Sender(7), Sender(1)
    ingest.feed(fake.heartbeat(), 0.0)
    ingest.feed(fake.imu(1000), 0.1)
    # while the fake still speaks, the real one's heartbeats do not take over
    ingest.feed(real.heartbeat(), 0.5)
    ingest.feed(fake.imu(6000), 0.6)
    ingest.feed(real.heartbeat(), 1.5)
    assert ingest.source == (7, 1)
    # once it has been silent for 2 s, two heartbeats of the real one do
    ingest.feed(real.heartbeat(), 3.0)
    ingest.feed(real.heartbeat(), 4.0)
    assert ingest.source == (1, 1) and ingest.counters["source_changes"] == 1
    assert ingest.feed(real.imu(1000), 4.1) and not ingest.feed(fake.imu(11000), 4.2)


def test_configured_source_never_moves() -> None:
    ingest = Ingest(IngestConfig(source_system=1, source_component=1))
    other = Sender(1, 3)
    for t in range(5):
        ingest.feed(other.heartbeat(), float(t) * 10)
    assert ingest.source == (1, 1) and ingest.counters["source_changes"] == 0
