"""The factory key: from factory_key_hex, factory_key_file or $MAV_AHRS_FACTORY_KEY, with a warning for
a key others can read. Messages never echo the key."""

from __future__ import annotations

import dataclasses
import logging
import os
import re

from mav_ahrs.config.bounds import ConfigError
from mav_ahrs.config.schema import ServiceConfig

# ---------------------------------------------------------------------------- the factory key
FACTORY_KEY_ENV = "MAV_AHRS_FACTORY_KEY"
_KEY_RE = re.compile(r"[0-9a-fA-F]{64}")
log = logging.getLogger("mav_ahrs.config")


def _readable_by_others(path: str) -> int:
    """The group/world permission bits of ``path`` (0 if they cannot be read)."""
    try:
        return os.stat(path).st_mode & 0o077
    except OSError:
        return 0


def resolve_factory_key(cfg: ServiceConfig, toml_path: str | None, toml_has_key: bool) -> ServiceConfig:
    """factory_key_hex from factory_key_file or the environment; one warning line per exposed key.

    Order: factory_key_hex (TOML or --set), else factory_key_file, else $MAV_AHRS_FACTORY_KEY.
    Messages never echo the key.
    """
    if toml_has_key and toml_path is not None and _readable_by_others(toml_path) & 0o044:
        log.warning(
            "config %s holds factory_key_hex and is readable by group/others (mode %03o): "
            "chmod 600 it, or move the key to factory_key_file (0600) or $%s",
            toml_path, os.stat(toml_path).st_mode & 0o777, FACTORY_KEY_ENV,
        )  # fmt: skip
    if cfg.factory_key_file is not None:
        if cfg.factory_key_hex is not None:
            raise ConfigError(
                "factory_key_file: give the key one way, factory_key_hex or factory_key_file, not both",
                "factory_key_file",
            )
        path = cfg.factory_key_file
        try:
            with open(path, encoding="ascii", errors="replace") as fh:
                text = fh.read(4096).strip()
        except OSError as e:
            why = e.strerror or e
            raise ConfigError(f"factory_key_file: {path}: cannot read ({why})", "factory_key_file") from None
        if not _KEY_RE.fullmatch(text):
            raise ConfigError(
                f"factory_key_file: {path}: expected 64 hex digits (a 32-byte key)", "factory_key_file"
            )
        others = _readable_by_others(path)
        if others:
            log.warning(
                "factory_key_file %s is accessible by group/others (mode %03o): chmod 600 %s",
                path, os.stat(path).st_mode & 0o777, path,
            )  # fmt: skip
        return dataclasses.replace(cfg, factory_key_hex=text)
    env = os.environ.get(FACTORY_KEY_ENV)
    if cfg.factory_key_hex is None and env is not None and env.strip():
        if not _KEY_RE.fullmatch(env.strip()):
            raise ConfigError(f"{FACTORY_KEY_ENV}: expected 64 hex digits (a 32-byte key)", FACTORY_KEY_ENV)
        return dataclasses.replace(cfg, factory_key_hex=env.strip())
    return cfg


def key_from_elsewhere(cfg: ServiceConfig) -> str | None:
    """Where a resolved key came from, if not from factory_key_hex itself (the TOML writer omits it)."""
    if cfg.factory_key_hex is None:
        return None
    if cfg.factory_key_file is not None:
        return "factory_key_file"
    env = os.environ.get(FACTORY_KEY_ENV, "").strip()
    if env and env.lower() == cfg.factory_key_hex.lower():
        return FACTORY_KEY_ENV
    return None


__all__ = ["FACTORY_KEY_ENV", "key_from_elsewhere", "resolve_factory_key"]
