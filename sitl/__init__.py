"""Built-in software-in-the-loop simulator for mav-ahrs: truth trajectories on a rotating WGS-84
earth, low-cost MEMS sensor models, and MAVLink output (UDP or .tlog).

Written independently of the estimator (``mav_ahrs``) so that it cross-checks it.
"""

from .scenario import scenario_names
from .simulation import SimulationRun, simulate

__all__ = ["SimulationRun", "scenario_names", "simulate"]
