"""mav-ahrs: an error-state Kalman AHRS for MAVLink companion computers.

The stable public API is re-exported here; see README.md "Public API".

The names are resolved on first use (PEP 562), so ``import mav_ahrs`` (and with it every
``mav-ahrs ...`` command, which starts by importing ``mav_ahrs.cli``) does not load numpy and the
estimator until something needs them: ``mav-ahrs --help`` or ``mav-ahrs faults`` stay quick.
``from mav_ahrs import Estimator`` works as before. ``tests/e2e/test_import_cost.py`` holds this.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from mav_ahrs.core.estimator import Estimator, EstimatorOutput
    from mav_ahrs.core.health import HealthFlags
    from mav_ahrs.core.params import EstimatorParams

__all__ = ["Estimator", "EstimatorOutput", "EstimatorParams", "HealthFlags", "__version__"]
__version__ = "0.1.0"

# public name -> the module that defines it
_LAZY = {
    "Estimator": "mav_ahrs.core.estimator",
    "EstimatorOutput": "mav_ahrs.core.estimator",
    "HealthFlags": "mav_ahrs.core.health",
    "EstimatorParams": "mav_ahrs.core.params",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:  # AttributeError lets ``from mav_ahrs import submodule`` import the submodule
        raise AttributeError(f"module 'mav_ahrs' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # once: later look-ups do not come back here
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
