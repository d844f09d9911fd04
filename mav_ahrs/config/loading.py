"""Loading: defaults <- TOML file <- ``section.key=value`` overrides, each value coerced to its
field's type, then validated by the dataclasses (errors name the key)."""

from __future__ import annotations

import difflib
import tomllib
import types
import typing
from collections.abc import Sequence
from typing import Any, Literal

from mav_ahrs.config.bounds import ConfigError, check_bounds
from mav_ahrs.config.factory_key import resolve_factory_key
from mav_ahrs.config.schema import SECTIONS, ServiceConfig

_EMPTY_OK = {"mqtt.password"}  # an empty MQTT password is legal


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


_TOP_HINTS = {k: v for k, v in _hints(ServiceConfig).items() if k not in SECTIONS}
_SECTION_HINTS = {name: _hints(cls) for name, cls in SECTIONS.items()}


def _all_keys() -> list[str]:
    keys = list(_TOP_HINTS)
    for name, hints in _SECTION_HINTS.items():
        keys += [f"{name}.{k}" for k in hints]
    return keys


def _unknown(key: str) -> ConfigError:
    close = difflib.get_close_matches(key, _all_keys(), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return ConfigError(f"unknown key '{key}'{hint}", key)


# ---------------------------------------------------------------------------- value coercion
def _is_none_word(v: object) -> bool:
    return isinstance(v, str) and v.strip().lower() in ("none", "null")


def _optional_inner(tp: Any) -> tuple[Any, bool]:
    """(type without None, whether None is allowed)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) != len(typing.get_args(tp))
    return tp, False


def _coerce(key: str, value: Any, tp: Any) -> Any:
    inner, nullable = _optional_inner(tp)
    if nullable and _is_none_word(value):
        return None
    origin = typing.get_origin(inner)
    if origin is Literal:
        choices = typing.get_args(inner)
        if value not in choices:
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, choices))}", key)
        return value
    if origin is tuple:
        args = typing.get_args(inner)
        if isinstance(value, str) and len(args) == 2 and args[1] is Ellipsis:
            value = [value]  # one endpoint given as a bare string
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected an array, got {value!r}", key)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{key}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}", key)
        return tuple(_coerce(f"{key}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args, strict=True)))
    if inner is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}", key)
        return value
    if inner is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected an integer, got {value!r}", key)
        return value
    if inner is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ConfigError(f"{key}: expected a number, got {value!r}", key)
        return float(value)
    if inner is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}", key)
        if not value.strip() and key not in _EMPTY_OK:
            unset = ' (to unset it, leave it out or write "none")' if nullable else ""
            raise ConfigError(f"{key}: must not be empty{unset}", key)
        return value
    raise ConfigError(f"{key}: unsupported type {inner!r}", key)  # pragma: no cover


def _parse_override_value(text: str, tp: Any) -> Any:
    try:
        value = tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text.strip()
    inner, _ = _optional_inner(tp)
    if inner is str and not isinstance(value, str):
        return text.strip()  # e.g. mqtt.password=1234: a string field takes the text as written
    return value


# ---------------------------------------------------------------------------- loading
def load_config(path: str | None = None, overrides: Sequence[str] = ()) -> ServiceConfig:
    """Defaults <- TOML file (if given) <- overrides (``section.key=value``), validated; then the
    factory key from factory_key_file or $MAV_AHRS_FACTORY_KEY if factory_key_hex is not given."""
    data: dict[str, Any] = {}
    if path is not None:
        try:
            with open(path, "rb") as fh:
                data = tomllib.load(fh)
        except OSError as e:
            raise ConfigError(f"{path}: cannot read ({e.strerror or e})") from None
        except UnicodeDecodeError as e:
            raise ConfigError(
                f"{path}: not UTF-8 text (byte 0x{e.object[e.start]:02x} at offset {e.start}); "
                "save the TOML file as UTF-8"
            ) from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: {e}") from None
    file_keys = set(data)
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(f"override {item!r}: expected key=value, e.g. rates.attitude_hz=25")
        section, dot, name = key.partition(".")
        if not dot:
            if key in SECTIONS:
                raise ConfigError(f"{key}: set its keys one by one, e.g. {key}.KEY=VALUE", key)
            if key not in _TOP_HINTS:
                raise _unknown(key)
            data[key] = _parse_override_value(text, _TOP_HINTS[key])
            continue
        hints = _SECTION_HINTS.get(section)
        if hints is None or name not in hints:
            raise _unknown(key)
        table = data.setdefault(section, {})
        if not isinstance(table, dict):
            raise ConfigError(f"{section}: expected a table", section)
        table[name] = _parse_override_value(text, hints[name])
    toml_has_key = path is not None and "factory_key_hex" in file_keys
    return resolve_factory_key(_build(data), path, toml_has_key)


def _build(data: dict[str, Any]) -> ServiceConfig:
    top: dict[str, Any] = {}
    for key, value in data.items():
        if key in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{key}: expected a table [{key}]", key)
            continue
        if key not in _TOP_HINTS:
            raise _unknown(key)
        top[key] = _coerce(key, value, _TOP_HINTS[key])
    for section, cls in SECTIONS.items():
        table = data.get(section, {})
        hints = _SECTION_HINTS[section]
        kwargs: dict[str, Any] = {}
        for name, value in table.items():
            key = f"{section}.{name}"
            if isinstance(value, dict):
                raise _unknown(f"{key}.{next(iter(value), '')}".rstrip("."))
            if name not in hints:
                raise _unknown(key)
            kwargs[name] = _coerce(key, value, hints[name])
        try:
            top[section] = cls(**kwargs)
            if section in ("estimator", "ingest", "streams"):  # not ours: their bounds are checked here
                check_bounds(section, top[section])
        except ValueError as e:
            # The dataclasses' own messages start with the field name.
            raise ConfigError(f"{section}.{e}", f"{section}.{str(e).partition(':')[0]}") from None
    try:
        return ServiceConfig(**top)
    except ValueError as e:
        raise ConfigError(str(e), str(e).partition(":")[0]) from None


__all__ = ["load_config"]
