"""Asking the autopilot for the streams the estimator needs, and saying plainly when it will not send them.

An autopilot sends a companion computer only what its stream settings say, which is often nothing
useful (ArduPilot's SRn_* default to a few Hz, PX4's "onboard" mode sends no HIGHRES_IMU). So, once the
source autopilot's HEARTBEAT is heard, and again after it reboots, each input message is asked for
with MAV_CMD_SET_MESSAGE_INTERVAL, one command at a time, each waiting for its COMMAND_ACK (sent twice
before it counts as unanswered). What is refused or unanswered is asked for with REQUEST_DATA_STREAM,
the older group request ArduPilot understands (RAW_SENSORS, EXTENDED_STATUS, EXTRA1, EXTRA3). Then the
rates received over ``check_after_s`` are judged and logged in one line: the rates, and when the IMU or
baro fall short, what to set on the autopilot (ArduPilot SERIALn_PROTOCOL / SRn_*, PX4 ``mavlink
stream``).

Pure apart from logging: the caller feeds it the source's messages (``observe``) and the wall clock,
and sends what ``poll`` returns (pymavlink message objects, to be packed by the caller's encoder).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # type: ignore[import-untyped, unused-ignore]

from mav_ahrs.io.mavlink.decode import IMU_MESSAGES, IngestConfig


@dataclass(frozen=True)
class StreamsConfig:
    """What the service asks the autopilot to send (mav_ahrs/io/stream_requests.py, docs/autopilot.md).

    At start-up and after an autopilot reboot, each input message is asked for with
    MAV_CMD_SET_MESSAGE_INTERVAL; what is refused or not acknowledged is asked for again with
    REQUEST_DATA_STREAM (ArduPilot's SRn_* groups). ``check_after_s`` later the rates received are
    logged in one line, with what to set on the autopilot when they fall short. The messages are the
    configured ``ingest.imu_message`` / ``mag_message`` / ``baro_message``, plus GPS_RAW_INT (the site
    and the GNSS aid), ATTITUDE (the autopilot's own estimate, for comparison), VFR_HUD (a fixed-wing's
    airspeed) and SYSTEM_TIME (1 Hz)."""

    request: bool = True
    """Ask the autopilot for the streams (false: take what it sends, e.g. when a router's GCS sets them)."""
    imu_hz: float = 200.0
    """Rate asked for the IMU message (and the magnetometer's, if it comes in another message)."""
    baro_hz: float = 25.0
    """Rate asked for the barometer message (not asked separately when it is HIGHRES_IMU)."""
    gps_hz: float = 5.0
    """Rate asked for GPS_RAW_INT (0: not asked for)."""
    attitude_hz: float = 10.0
    """Rate asked for the autopilot's ATTITUDE (0: not asked for)."""
    airspeed_hz: float = 10.0
    """Rate asked for VFR_HUD, whose airspeed the fixed-wing airspeed aid fuses (0: not asked for).
    Asked for, not judged: a multirotor's VFR_HUD is not an input."""
    check_after_s: float = 5.0
    """Seconds of received messages judged, once the requests are answered, before the one-line verdict."""
    ack_timeout_s: float = 1.0
    """Wait this long for each COMMAND_ACK (the command is sent twice before it counts as unanswered)."""


log = logging.getLogger("mav_ahrs.streams")

RATE_OK_FRACTION = 0.8
"""A stream counts as delivered at >= this fraction of the rate asked (jitter, a lost datagram)."""
SETTLE_S = 0.5
"""After the last request, the autopilot gets this long to start sending before the rates are counted."""
REBOOT_SILENCE_S = 3.0
"""A source HEARTBEAT after this much silence is an autopilot that rebooted (or was re-plugged): its
message intervals are gone, so everything is asked for again."""
REBOOT_DEBOUNCE_S = 10.0
"""A reboot seen in the data (IMU time going back, SYSTEM_TIME's boot time changing) within this long of
the last request round is the reboot that round answers, not another one."""
NO_AUTOPILOT_AFTER_S = 10.0
REASK_MIN_S = 30.0
"""Streams that stop after an ok verdict are asked for again, at most this often."""
"""With no autopilot HEARTBEAT after this long, say so once (a wrong port or protocol is the usual cause)."""
SYSTEM_TIME_HZ = 1.0
MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12

# ArduPilot's REQUEST_DATA_STREAM groups (the SRn_* parameter that sets each one).
_GROUP = {
    **dict.fromkeys(
        (*IMU_MESSAGES, "SCALED_PRESSURE", "SCALED_PRESSURE2", "SCALED_PRESSURE3"),
        (mavlink2.MAV_DATA_STREAM_RAW_SENSORS, "RAW_SENS"),
    ),
    "GPS_RAW_INT": (mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS, "EXT_STAT"),
    "ATTITUDE": (mavlink2.MAV_DATA_STREAM_EXTRA1, "EXTRA1"),
    "VFR_HUD": (mavlink2.MAV_DATA_STREAM_EXTRA2, "EXTRA2"),
    "SYSTEM_TIME": (mavlink2.MAV_DATA_STREAM_EXTRA3, "EXTRA3"),
}
_RESULT_NAMES = {
    int(v): k.removeprefix("MAV_RESULT_")
    for k, v in vars(mavlink2).items()
    if k.startswith("MAV_RESULT_") and isinstance(v, int) and k != "MAV_RESULT_ENUM_END"
}


@dataclass(frozen=True)
class Wanted:
    """One message asked for: its name and id, the rate, and whether the estimator needs it."""

    name: str
    msg_id: int
    hz: float
    required: bool
    judged: bool = True  # its rate is checked and reported (SYSTEM_TIME: asked for, not judged)


def wanted_streams(streams: StreamsConfig, ingest: IngestConfig) -> list[Wanted]:
    """The messages to ask for, in the order asked: the estimator's inputs first."""
    out: list[Wanted] = []

    def add(name: str, hz: float, required: bool, judged: bool = True) -> None:
        if hz > 0 and all(w.name != name for w in out):
            out.append(Wanted(name, int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}")), hz, required, judged))

    add(ingest.imu_message, streams.imu_hz, True)
    add(ingest.effective_mag_message, streams.imu_hz, True)
    add(ingest.baro_message, streams.baro_hz, True)
    add("GPS_RAW_INT", streams.gps_hz, False)
    add("ATTITUDE", streams.attitude_hz, False)
    add("VFR_HUD", streams.airspeed_hz, False, judged=False)
    add("SYSTEM_TIME", SYSTEM_TIME_HZ, False, judged=False)
    return out


class StreamRequester:
    """``observe(msg, now)`` for every message of the source; ``poll(now, reboots)`` returns what to send.

    States: ``waiting`` (no autopilot heard yet), ``asking`` (SET_MESSAGE_INTERVAL, one at a time),
    ``checking`` (counting the rates), then the verdict is logged (``result`` holds it) and the state is
    ``watching`` (all delivered: the rates keep being counted, and asked for again if they stop) or
    ``done`` (short: the line said what to set on the autopilot). A reboot
    (``reboots`` changes, or a HEARTBEAT after REBOOT_SILENCE_S of silence) or a new source starts over.
    """

    def __init__(self, streams: StreamsConfig, ingest: IngestConfig, started_s: float) -> None:
        self.cfg = streams
        self.wanted = wanted_streams(streams, ingest)
        self.state = "waiting"
        self.target: tuple[int, int] | None = None
        self.autopilot: int | None = None
        self.own: tuple[int, int] | None = None  # our (system, component): the ACKs we take
        self.rounds = 0  # request rounds started (1 at start-up, +1 per reboot)
        self.outcome: dict[str, str] = {}  # message -> ACCEPTED / DENIED / ... / NO_ACK
        self.fallback_groups: list[str] = []  # SRn_* groups asked for with REQUEST_DATA_STREAM
        self.rates_hz: dict[str, float] = {}
        self.result: str | None = None  # the last verdict line
        self.counts: dict[str, int] = {}
        self._started = started_s
        self._last_hb: float | None = None
        self._round_at = -math.inf  # when the current request round started
        self._reboots: int | None = None
        self._index = 0
        self._attempt = 0
        self._sent_at: float | None = None
        self._ack: int | None = None
        self._acks_seen = 0
        self._check_from: float | None = None  # the rates are counted from here (after SETTLE_S)
        self._check_counts: dict[str, int] | None = None  # the counts at _check_from
        self._no_autopilot_said = False

    # ------------------------------------------------------------------ input
    def observe(self, msg: Any, now: float) -> None:
        """A message from the sensor source (the caller has checked who sent it)."""
        mtype = msg.get_type()
        self.counts[mtype] = self.counts.get(mtype, 0) + 1
        if mtype == "HEARTBEAT":
            self._heartbeat(msg, now)
        elif mtype == "COMMAND_ACK" and msg.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            if self._ack_is_ours(msg) and self.state == "asking" and self._sent_at is not None:
                if int(msg.result) != mavlink2.MAV_RESULT_IN_PROGRESS:
                    self._ack = int(msg.result)

    def _ack_is_ours(self, msg: Any) -> bool:
        # target_* are MAVLink 2 extensions: 0 from a sender that leaves them out.
        ts, tc = int(getattr(msg, "target_system", 0)), int(getattr(msg, "target_component", 0))
        return self.own is None or ts == 0 or (ts, tc) == self.own or (ts == self.own[0] and tc == 0)

    def _heartbeat(self, msg: Any, now: float) -> None:
        if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        last, self._last_hb = self._last_hb, now
        if self.target != src:
            if self.target is not None:
                log.info("autopilot is now %d/%d: asking for its streams", *src)
            self.target, self.autopilot = src, int(msg.autopilot)
            self._restart(now)
        elif last is not None and now - last >= REBOOT_SILENCE_S:
            log.info(
                "autopilot %d/%d back after %.1f s of silence: asking for its streams again", *src, now - last
            )
            self._restart(now)

    def _restart(self, now: float) -> None:
        self._round_at = now
        self.state = "asking" if self.target is not None else "waiting"
        self._index = self._attempt = 0
        self._sent_at = self._ack = None
        self._acks_seen = 0
        self.outcome = {}
        self.fallback_groups = []
        self._check_from = None
        self._check_counts = None
        if self.target is not None:
            self.rounds += 1

    # ------------------------------------------------------------------ output
    def poll(self, now: float, reboots: int = 0) -> list[Any]:
        """Messages to send to the autopilot now (empty most of the time)."""
        if not self.cfg.request:
            return []
        recent = now - self._round_at < REBOOT_DEBOUNCE_S
        if self._reboots is not None and reboots != self._reboots and self.target is not None and not recent:
            log.info("autopilot reboot seen in its data: asking for its streams again")
            self._restart(now)
        self._reboots = reboots
        if self.state == "waiting":
            if not self._no_autopilot_said and now - self._started >= NO_AUTOPILOT_AFTER_S:
                self._no_autopilot_said = True
                log.warning(
                    "no autopilot HEARTBEAT on the input after %.0f s: nothing to ask for streams; check the "
                    "wiring, the port and the autopilot's protocol (ArduPilot SERIALn_PROTOCOL=2, PX4 "
                    "MAV_n_CONFIG); docs/autopilot.md",
                    now - self._started,
                )
            return []
        if self.state == "asking":
            return self._ask(now)
        if self.state == "checking":
            self._check(now)
        elif self.state == "watching":
            self._watch(now)
        return []

    def _ask(self, now: float) -> list[Any]:
        w = self.wanted[self._index]
        if self._sent_at is not None:
            if self._ack is not None:
                self._acks_seen += 1
                self.outcome[w.name] = _RESULT_NAMES.get(self._ack, str(self._ack))
                return self._next(now)
            if now - self._sent_at < self.cfg.ack_timeout_s:
                return []
            self._attempt += 1
            if self._attempt >= 2:
                self.outcome[w.name] = "NO_ACK"
                if self._acks_seen == 0 and self._index == 0:
                    # Not one answer to a command: this autopilot (or the link) does not do them. The
                    # rest would only wait out their time-outs too.
                    for rest in self.wanted[1:]:
                        self.outcome[rest.name] = "NO_ACK"
                    self._index = len(self.wanted) - 1
                return self._next(now)
        self._sent_at, self._ack = now, None
        assert self.target is not None
        interval_us = 1e6 / w.hz
        return [
            mavlink2.MAVLink_command_long_message(
                self.target[0],
                self.target[1],
                mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL,
                self._attempt,  # confirmation: 0, then 1 on the repeat
                float(w.msg_id),
                float(interval_us),
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            )
        ]

    def _next(self, now: float) -> list[Any]:
        self._index += 1
        self._attempt = 0
        self._sent_at = self._ack = None
        if self._index < len(self.wanted):
            return self._ask(now)
        return self._fallback(now)

    def _fallback(self, now: float) -> list[Any]:
        """REQUEST_DATA_STREAM for the groups of what SET_MESSAGE_INTERVAL did not get."""
        assert self.target is not None
        rates: dict[int, tuple[str, float]] = {}
        for w in self.wanted:
            if self.outcome.get(w.name) == "ACCEPTED":
                continue
            group, name = _GROUP[w.name]
            rates[group] = (name, max(w.hz, rates.get(group, (name, 0.0))[1]))
        out = []
        for group, (name, hz) in rates.items():
            self.fallback_groups.append(name)
            rate = min(max(round(hz), 1), 0xFFFF)
            out.append(
                mavlink2.MAVLink_request_data_stream_message(self.target[0], self.target[1], group, rate, 1)
            )
        self.state = "checking"
        self._check_from = now + SETTLE_S
        self._check_counts = None
        return out

    def _window(self, now: float) -> dict[str, float] | None:
        """The rates over the current window of ``check_after_s``, once it is complete (then a new one
        starts); None before."""
        assert self._check_from is not None
        if now < self._check_from:
            return None
        if self._check_counts is None:
            self._check_from = now
            self._check_counts = {w.name: self.counts.get(w.name, 0) for w in self.wanted}
            return None
        elapsed = now - self._check_from
        if elapsed < self.cfg.check_after_s:
            return None
        base = self._check_counts
        self._check_from, self._check_counts = now, {w.name: self.counts.get(w.name, 0) for w in self.wanted}
        return {
            w.name: (self.counts.get(w.name, 0) - base[w.name]) / elapsed for w in self.wanted if w.judged
        }

    def _check(self, now: float) -> None:
        rates = self._window(now)
        if rates is None:
            return
        self.rates_hz = rates
        self.result, short = self._verdict()
        (log.warning if short else log.info)("%s", self.result)
        self.state = "done" if short else "watching"

    def _watch(self, now: float) -> None:
        """Streams once delivered that stop (a router or ground station resetting the rates, a quick
        reboot unseen): asked for again, at most every REASK_MIN_S."""
        rates = self._window(now)
        if rates is None:
            return
        short = [w for w in self.wanted if w.required and rates[w.name] < RATE_OK_FRACTION * w.hz]
        if not short or now - self._round_at < REASK_MIN_S:
            return
        self.rates_hz = rates
        log.warning(
            "autopilot streams dropped after they were set (%s): asking again; something on the link "
            "resets them (MAVProxy without --streamrate=-1, a ground station's stream requests); "
            "docs/autopilot.md",
            ", ".join(f"{w.name} {rates[w.name]:.0f}/{w.hz:g} Hz" for w in short),
        )
        self._restart(now)

    # ------------------------------------------------------------------ the verdict
    def _verdict(self) -> tuple[str, bool]:
        parts, missing = [], []
        for w in self.wanted:
            if not w.judged:
                continue
            got = self.rates_hz[w.name]
            ok = got >= RATE_OK_FRACTION * w.hz
            parts.append(f"{w.name} {got:.0f} Hz" if ok else f"{w.name} {got:.0f}/{w.hz:g} Hz")
            if not ok and w.required:
                missing.append(w)
        how = self._how()
        if not missing:
            return f"autopilot streams ok ({how}): {', '.join(parts)}", False
        return (
            (f"autopilot streams short of what the estimator needs ({how}): {', '.join(parts)}; "
            f"{self.advice(missing)}; docs/autopilot.md"),
            True,
        )

    def _how(self) -> str:
        accepted = sum(v == "ACCEPTED" for v in self.outcome.values())
        refused = sorted({v for v in self.outcome.values() if v not in ("ACCEPTED", "NO_ACK")})
        bits = [f"SET_MESSAGE_INTERVAL accepted {accepted}/{len(self.outcome)}"]
        if refused:
            bits.append(f"refused: {'/'.join(refused)}")
        if "NO_ACK" in self.outcome.values():
            bits.append("unanswered: " + str(sum(v == "NO_ACK" for v in self.outcome.values())))
        if self.fallback_groups:
            bits.append(f"REQUEST_DATA_STREAM {'+'.join(self.fallback_groups)} sent")
        return ", ".join(bits)

    def advice(self, missing: list[Wanted]) -> str:
        """What to set on this autopilot so that it sends ``missing`` by itself."""
        names = [w.name for w in missing]
        hz = max(w.hz for w in missing)
        ardupilot = (
            "on ArduPilot set SERIALn_PROTOCOL=2 (MAVLink 2) on the port wired to this computer and "
            f"SRn_RAW_SENS={min(round(hz), 50)} for {'+'.join(names)} "
            "(n = that port; SR0 = USB), and let no ground station or router lower the rates"
        )
        px4 = "on PX4 (MAV_n_CONFIG on that port) add to /fs/microsd/etc/extras.txt: " + "; ".join(
            f"mavlink stream -d /dev/ttySx -s {w.name} -r {w.hz:g}" for w in missing
        )
        if any(w.name.startswith(("RAW_IMU", "SCALED_IMU")) for w in missing):
            px4 += ' (PX4\'s usual IMU message is HIGHRES_IMU: ingest.imu_message = "HIGHRES_IMU")'

        if self.autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA:
            return ardupilot
        if self.autopilot == MAV_AUTOPILOT_PX4:
            return px4
        return f"{ardupilot}; {px4}"


def reboot_count(ingest_counters: dict[str, int]) -> int:
    """The ingest's evidence of an autopilot reboot or a new source, as one number that only grows."""
    return sum(ingest_counters.get(k, 0) for k in ("imu_reboots", "boot_changes", "source_changes"))


__all__ = ["StreamRequester", "Wanted", "reboot_count", "wanted_streams"]
