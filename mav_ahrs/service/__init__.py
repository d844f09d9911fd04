"""The asyncio MAVLink service, in parts (docs/architecture.md): :mod:`.app` composes them."""

from mav_ahrs.service.app import Service, install_signal_handlers, run_service
from mav_ahrs.service.stats import ServiceStats

__all__ = ["Service", "ServiceStats", "install_signal_handlers", "run_service"]
