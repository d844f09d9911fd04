"""The one STATUSTEXT path: rate-limited per bucket, and a queue for texts that must not be lost.

``send`` is the immediate, rate-limited STATUSTEXT (flag notices share the "notice" bucket; a
mode/lockout text has a bucket of its own per text, so one refusal cannot hide another). ``queue``
holds texts until they can go (no ground station addressable yet, or their bucket's limit): the
built-in test's, the self-test's, the calibration's; the oldest is shed beyond BIT_TEXT_QUEUE.
"""

from __future__ import annotations

import collections
import math
import time

from mav_ahrs.service.stats import Counters
from mav_ahrs.service.tx import EncoderRef, Send

STATUSTEXT_MIN_INTERVAL_S = 0.5
BIT_TEXT_QUEUE = 32  # queued STATUSTEXTs waiting for the rate limit; the oldest is shed beyond


class StatusTexts:
    def __init__(self, encoder: EncoderRef, send: Send, counters: Counters) -> None:
        self._encoder = encoder
        self._send = send
        self._counters = counters
        self._queue: collections.deque[tuple[int, str]] = collections.deque(maxlen=BIT_TEXT_QUEUE)
        self.queue_min_interval_s = STATUSTEXT_MIN_INTERVAL_S  # the queue's own bucket ("bit")
        self._last_wall: dict[str, float] = {}

    def send(
        self, severity: int, text: str, bucket: str = "notice", min_interval_s: float | None = None
    ) -> bool:
        """STATUSTEXT, rate-limited per bucket so a flapping flag cannot flood the link. True if sent."""
        now = time.monotonic()
        interval = STATUSTEXT_MIN_INTERVAL_S if min_interval_s is None else min_interval_s
        if now - self._last_wall.get(bucket, -math.inf) < interval:
            if bucket == "notice":
                self._counters["statustext_suppressed"] += 1
            return False
        enc = self._encoder()
        if enc is None:
            return False
        self._last_wall[bucket] = now
        self._counters["statustext"] += 1
        self._send(enc.statustext(severity, text), "STATUSTEXT")
        return True

    def per_text(self, severity: int, text: str, prefix: str = "mode") -> bool:
        """Rate-limited per text (its own bucket): one refusal cannot hide another."""
        return self.send(severity, text, bucket=f"{prefix}:{text}")

    def put(self, severity: int, text: str) -> None:
        """Queue a text without trying to send it yet (see :meth:`flush`)."""
        self._queue.append((severity, text))

    def queue(self, severity: int, text: str) -> None:
        """A STATUSTEXT that must not be lost: queued until it can be sent, and tried now."""
        self._queue.append((severity, text))
        self.flush()

    def flush(self) -> None:
        """As many queued texts as the queue's bucket allows."""
        while self._queue:
            severity, text = self._queue[0]
            if not self.send(severity, text, "bit", self.queue_min_interval_s):
                return
            self._queue.popleft()
