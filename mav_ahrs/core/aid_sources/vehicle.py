"""The vehicle the model aids are for (rotor drag, airspeed): its type, configured or from the
autopilot's HEARTBEAT, and whether it is armed. One object, shared by the aids that depend on it."""

from __future__ import annotations

# MAV_TYPE values (common.xml) of vehicles lifted by rotors whose thrust is along body z.
MULTIROTOR_MAV_TYPES = frozenset({2, 3, 4, 13, 14, 15, 29, 35})
FIXED_WING_MAV_TYPES = frozenset({1})


def vehicle_model_from_mav_type(mav_type: int | None) -> str:
    """'multirotor', 'fixed_wing' or 'other' for a HEARTBEAT's MAV_TYPE."""
    if mav_type in MULTIROTOR_MAV_TYPES:
        return "multirotor"
    if mav_type in FIXED_WING_MAV_TYPES:
        return "fixed_wing"
    return "other"


class Vehicle:
    """``configured``: EstimatorParams.vehicle_model ('auto' follows ``detected``)."""

    def __init__(self, configured: str, detected: str = "other", armed: bool | None = None) -> None:
        self.configured = configured
        self.detected = detected
        self.armed = armed  # None: never said (only a configured vehicle type is then trusted)

    @property
    def model(self) -> str:
        return self.detected if self.configured == "auto" else self.configured

    @property
    def disarmed(self) -> bool:
        """Said disarmed, or never said for a detected type (a log before its first ARM record)."""
        return self.armed is False or (self.armed is None and self.configured == "auto")
