"""Service modes: power-on -> normal | factory, and the factory lockout (pure: no I/O, no clock).

Power-on lasts from start until the estimator's first aligned IMU sample. At that moment, and only
then, :meth:`ModeManager.power_on_complete` decides: FACTORY if it was asked for (``--factory`` /
config ``factory = true``) *and* a MAVLink 2 signing key is configured *and* the autopilot's HEARTBEAT
does not say armed; otherwise NORMAL. Factory mode is never entered later, and it is left for good
(to NORMAL) if the vehicle arms while in it. The mode's number is the HEARTBEAT custom_mode.

Only a *signed* armed HEARTBEAT from the sensor source ends the session: an unsigned one (anyone can
send it) suspends writes while it stands, and a disarmed HEARTBEAT lifts the suspension.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Mode(enum.IntEnum):
    """Service mode; the value is what HEARTBEAT.custom_mode carries."""

    NORMAL = 0
    FACTORY = 1
    POWER_ON = 2

    @property
    def label(self) -> str:
        """The MQTT/live-view name: "normal", "factory", "power_on"."""
        return self.name.lower()


@dataclass(frozen=True)
class ModeChange:
    """A transition and why. ``refused`` is True when factory was asked for and not granted."""

    mode: Mode
    reason: str
    refused: bool = False


KEY_BYTES = 32


def parse_key_hex(text: str | None) -> bytes | None:
    """The 32-byte signing key from 64 hex digits; None (no key) for None or an empty string."""
    if not text:
        return None
    key = bytes.fromhex(text)
    if len(key) != KEY_BYTES:
        raise ValueError(f"factory key: expected {KEY_BYTES} bytes, got {len(key)}")
    return key


class ModeManager:
    """Decides the mode. ``writes_allowed`` gates parameter writes and calibration commands."""

    def __init__(self, factory_requested: bool, key: bytes | None) -> None:
        if key is not None and len(key) != KEY_BYTES:
            raise ValueError(f"factory key: expected {KEY_BYTES} bytes, got {len(key)}")
        self.factory_requested = factory_requested
        self.key = key
        self.mode = Mode.POWER_ON
        self.refusals = 0
        self.armed_unverified = False  # an unsigned armed HEARTBEAT stands: writes suspended

    @property
    def writes_allowed(self) -> bool:
        return self.mode is Mode.FACTORY and not self.armed_unverified

    def power_on_complete(self, armed: bool) -> ModeChange | None:
        """End of power-on (first aligned sample). None if power-on already ended."""
        if self.mode is not Mode.POWER_ON:
            return None
        if not self.factory_requested:
            self.mode = Mode.NORMAL
            return ModeChange(Mode.NORMAL, "normal mode")
        if self.key is None:
            return self._refuse("no signing key configured")
        if armed:
            return self._refuse("vehicle armed")
        self.mode = Mode.FACTORY
        return ModeChange(Mode.FACTORY, "factory mode")

    def vehicle_armed(self, armed: bool, signed: bool = True) -> ModeChange | None:
        """The source's HEARTBEAT: armed and signed in factory mode leaves it (for good); armed and
        unsigned only suspends writes. None if the mode does not change."""
        if self.mode is not Mode.FACTORY:
            return None
        if not armed:
            self.armed_unverified = False
            return None
        if not signed:
            self.armed_unverified = True
            return None
        self.mode = Mode.NORMAL
        self.armed_unverified = False
        self.refusals += 1
        return ModeChange(Mode.NORMAL, "factory mode left: vehicle armed", refused=True)

    def _refuse(self, why: str) -> ModeChange:
        self.mode = Mode.NORMAL
        self.refusals += 1
        return ModeChange(Mode.NORMAL, f"factory refused: {why}", refused=True)
