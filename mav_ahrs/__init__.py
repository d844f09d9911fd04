"""mav-ahrs: an error-state Kalman AHRS for MAVLink companion computers.

The stable public API is re-exported here; see README.md "Public API".
"""

from mav_ahrs.core.estimator import Estimator, EstimatorOutput
from mav_ahrs.core.health import HealthFlags
from mav_ahrs.core.params import EstimatorParams

__all__ = ["Estimator", "EstimatorOutput", "EstimatorParams", "HealthFlags", "__version__"]
__version__ = "0.1.0"
