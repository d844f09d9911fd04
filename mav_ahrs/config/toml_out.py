"""Writing: the effective config as TOML that loads back to the same config."""

from __future__ import annotations

import math
from dataclasses import MISSING, fields
from typing import Any

from mav_ahrs.config.factory_key import key_from_elsewhere
from mav_ahrs.config.schema import SECTIONS, ServiceConfig


# ---------------------------------------------------------------------------- writing
def _toml_string(s: str) -> str:
    out = ['"']
    for ch in s:
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)  # shortest repr round-trips exactly
    if isinstance(v, str):
        return _toml_string(v)
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")  # pragma: no cover


def _toml_lines(obj: Any, skip: tuple[str, ...] = ()) -> list[str]:
    lines = []
    for f in fields(obj):
        if f.name in skip:
            continue
        v = getattr(obj, f.name)
        if v is None:
            default = f.default if f.default is not MISSING else None
            if f.default_factory is not MISSING:
                default = f.default_factory()
            # Unset and unset by default: a comment keeps the key visible; otherwise say so.
            lines.append(f"# {f.name} = (unset)" if default is None else f'{f.name} = "none"')
        else:
            lines.append(f"{f.name} = {_toml_value(v)}")
    return lines


def config_to_toml(cfg: ServiceConfig) -> str:
    """The effective config as TOML; ``load_config`` of it gives ``cfg`` back (a key read from
    factory_key_file or the environment is not written: it is read from there again)."""
    source = key_from_elsewhere(cfg)
    skip = (*SECTIONS, "factory_key_hex") if source else tuple(SECTIONS)
    lines = ["# mav-ahrs configuration", *_toml_lines(cfg, skip=skip)]
    if source:
        lines.append(f"# factory_key_hex = (from {source})")
    for section in SECTIONS:
        lines += ["", f"[{section}]", *_toml_lines(getattr(cfg, section))]
    return "\n".join(lines) + "\n"


__all__ = ["config_to_toml"]
