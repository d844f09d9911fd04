"""Service configuration: one TOML file, every key overridable on the command line, validated into
frozen dataclasses. The core gets typed params, never dicts or paths.

TOML layout: the ServiceConfig scalars at the top level, then ``[rates]``, ``[mqtt]``, ``[faults]``,
``[selftest]``, ``[ingest]`` and ``[estimator]`` (every EstimatorParams field; tuples are arrays). An
optional key is unset by leaving it out or by the string ``"none"``. Overrides are
``section.key=value`` (``key=value`` at the top level); the value is read as a TOML value, and as a
bare string if it is not one, so ``rates.attitude_hz=25``, ``input=udpin:0.0.0.0:14551`` and
``outputs=["udpout:127.0.0.1:14550"]`` all work. Every error is a :class:`ConfigError` whose message
starts with the offending key.

In parts: ``bounds`` (ConfigError, the numeric ranges), ``schema`` (the dataclasses, the state
paths), ``loading`` (TOML and ``--set``), ``factory_key``, ``toml_out``. Everything is importable from
here, as before the split.
"""

from __future__ import annotations

from mav_ahrs.config.bounds import BOUNDS, ConfigError, check_bounds
from mav_ahrs.config.factory_key import FACTORY_KEY_ENV
from mav_ahrs.config.loading import load_config
from mav_ahrs.config.schema import (
    SECTIONS,
    FaultsConfig,
    MqttConfig,
    RatesConfig,
    SelftestConfig,
    ServiceConfig,
    default_faults_db,
    default_params_file,
    state_dir,
)
from mav_ahrs.config.toml_out import config_to_toml
from mav_ahrs.io.connection import ConnectionSpec, parse_connection
from mav_ahrs.io.mavlink.decode_config import IngestConfig
from mav_ahrs.io.mqtt_url import MqttUrl, parse_mqtt_url
from mav_ahrs.io.startup import StartupError
from mav_ahrs.io.stream_requests import StreamsConfig

__all__ = [
    "BOUNDS",
    "FACTORY_KEY_ENV",
    "SECTIONS",
    "ConfigError",
    "ConnectionSpec",
    "FaultsConfig",
    "IngestConfig",
    "MqttConfig",
    "MqttUrl",
    "RatesConfig",
    "SelftestConfig",
    "ServiceConfig",
    "StartupError",
    "StreamsConfig",
    "check_bounds",
    "config_to_toml",
    "default_faults_db",
    "default_params_file",
    "load_config",
    "parse_connection",
    "parse_mqtt_url",
    "state_dir",
]
