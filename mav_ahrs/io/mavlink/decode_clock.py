"""The time checks of the decoded sensor streams: each stream (imu, mag, baro) keeps its own clock in
integer microseconds, so duplicate detection is exact. See :mod:`mav_ahrs.io.mavlink.decode` for the
rules (duplicate, reordered, reboot; live: jumps, gaps, a second clock). Pure: no I/O, no clock."""

from __future__ import annotations

from dataclasses import dataclass

from mav_ahrs.io.mavlink.decode_config import IngestConfig

MAX_T_US = 1 << 52  # beyond any boot or UNIX time in microseconds (140 years): never a time base


@dataclass(slots=True)
class StreamState:
    """One stream's clock (imu, mag or baro): what its time checks remember."""

    last_t_us: int | None = None
    last_raw: tuple[float, ...] | None = None  # wire values of the last message, for stale repeats
    last_wall: float | None = None  # arrival (monotonic s) of the last accepted sample
    step_us: float = 0.0  # typical accepted step (EWMA), scales the jump threshold
    cand_t_us: int | None = None  # a clock that does not continue ours: its last stamp
    cand_n: int = 0  # its consistent samples so far
    est_hits: int = 0  # our clock's samples accepted since the candidate appeared
    cand_quiet: int = 0  # ...and since the candidate's last sample
    reorder_score: float = 0.0  # decays per accepted sample: many reorders = someone runs ahead
    two_clocks: bool = False  # reported for this episode
    reboot_hint: bool = False  # SYSTEM_TIME said the source rebooted: follow the new clock at once
    rate: float = 1.0  # stream seconds per wall second (a log fed at 6x real time: 6)
    win_t_us: int | None = None  # the start of the window that measures ``rate``
    win_wall: float = 0.0


class ClockCheck:
    """Accepts or refuses each sample's stamp on its stream, counting every refusal by name in
    ``counters`` (the decoder's own dict)."""

    def __init__(self, cfg: IngestConfig, counters: dict[str, int]) -> None:
        self.cfg = cfg
        self.counters = counters
        self._reboot_us = round(cfg.reboot_threshold_s * 1e6)

    def check(self, stream: str, st: StreamState, t_us: int, now: float | None = None) -> bool:
        """Per-stream time check against the stream's own clock; False drops the sample (counted)."""
        c = self.counters
        if not 0 <= t_us < MAX_T_US:
            c[f"{stream}_time_invalid"] += 1
            return False
        last = st.last_t_us
        if last is None:
            return self._accept(st, t_us, now)
        d = t_us - last
        if d == 0:
            c[f"{stream}_duplicates"] += 1
            return False
        jump_us = max(self.cfg.time_jump_s * 1e6, 5.0 * st.step_us)
        if 0 < d <= jump_us:
            if st.cand_t_us is not None:
                st.est_hits += 1
                st.cand_quiet += 1
                if st.cand_quiet > 4 * self.cfg.clock_confirm_n:
                    st.cand_t_us, st.cand_n, st.two_clocks = None, 0, False  # the other clock stopped
            return self._accept(st, t_us, now)
        if d < 0 and -d <= self._reboot_us:
            c[f"{stream}_reordered"] += 1
            st.reorder_score += 1.0
            if st.reorder_score > 10.0 and not st.two_clocks:
                # Interleaved stamps that keep going back: a second sender slightly ahead of ours.
                st.two_clocks = True
                c[f"{stream}_two_clocks"] += 1
            return False
        if now is None:
            # Replay: a log's gap is a gap and time going back far is a reboot (no wall clock to ask).
            if d < 0:
                c[f"{stream}_reboots"] += 1
                st.last_raw = None
            return self._accept(st, t_us, now)
        if d > 0 and st.last_wall is not None and d <= (now - st.last_wall) * 1.5e6 * st.rate + 50_000:
            c[f"{stream}_gaps"] += 1  # as much wall time passed (at the stream's pace): an outage
            return self._accept(st, t_us, now)
        return self._candidate_clock(stream, st, t_us, now, back=d < 0)

    def _candidate_clock(self, stream: str, st: StreamState, t_us: int, now: float, back: bool) -> bool:
        """A stamp that does not continue our clock: a jump, unless a new clock takes over by itself."""
        c = self.counters
        cfg = self.cfg
        cand = st.cand_t_us
        if cand is not None and 0 < t_us - cand <= max(cfg.time_jump_s * 1e6, 5.0 * st.step_us):
            st.cand_n += 1
        else:
            st.cand_n, st.est_hits = 1, 0
        st.cand_t_us, st.cand_quiet = t_us, 0
        if (back and st.reboot_hint) or (st.cand_n >= cfg.clock_confirm_n and st.est_hits == 0):
            # Our clock went silent and the new one is consistent: a reboot (or a restarted feeder).
            c[f"{stream}_reboots" if back else f"{stream}_clock_changes"] += 1
            st.reboot_hint = False
            st.last_raw = None  # a new boot: nothing to be a stale repeat of
            st.cand_t_us, st.cand_n, st.two_clocks, st.step_us = None, 0, False, 0.0
            return self._accept(st, t_us, now)
        c[f"{stream}_time_back" if back else f"{stream}_time_jump"] += 1
        if st.cand_n >= 3 and st.est_hits >= 3 and not st.two_clocks:
            st.two_clocks = True  # both clocks run: keep ours, say so
            c[f"{stream}_two_clocks"] += 1
        return False

    def _accept(self, st: StreamState, t_us: int, now: float | None) -> bool:
        if st.last_t_us is not None and t_us > st.last_t_us:
            step = t_us - st.last_t_us
            st.step_us = float(step) if st.step_us == 0.0 else st.step_us + 0.05 * (step - st.step_us)
        st.reorder_score *= 0.99
        st.last_t_us = t_us
        st.last_wall = now
        if now is not None:
            # The stream's pace over >= 2 s windows of accepted samples (a stream fed faster than real
            # time has longer honest steps after a loss); clamped, so that no pace excuses an hour.
            if st.win_t_us is None or t_us < st.win_t_us:
                st.win_t_us, st.win_wall = t_us, now
            elif now - st.win_wall >= 2.0:
                pace = (t_us - st.win_t_us) * 1e-6 / (now - st.win_wall)
                st.rate = min(max(pace, 1.0), 50.0)
                st.win_t_us, st.win_wall = t_us, now
        return True


__all__ = ["MAX_T_US", "ClockCheck", "StreamState"]
