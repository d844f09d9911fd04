"""What cannot be used at start-up: :class:`StartupError`, and optional dependencies, a missing one
being one line naming the ``pip install "mav-ahrs[extra]"`` to run.

``require("aiomqtt", "mqtt", "--mqtt")`` returns the module, or raises :class:`MissingExtra`, a
:class:`StartupError`, so ``mav-ahrs run`` prints it as its one start-up line (exit 1) and a replay
reports it as the log's error.
"""

from __future__ import annotations

import importlib
from types import ModuleType


class StartupError(Exception):
    """A resource the config names cannot be used at start-up: an endpoint that does not resolve or
    bind, a certificate file that is missing. The message is one line that names the endpoint or file
    and the fix; ``mav-ahrs run`` prints it and exits with status 1, without a traceback."""


_PACKAGES = {"serial_asyncio_fast": "pyserial-asyncio-fast", "serial": "pyserial"}


class MissingExtra(StartupError, ImportError):
    """An optional package is not installed. The message names what needs it and the install command."""


def require(module: str, extra: str, what: str, alternative: str = "") -> ModuleType:
    """``module`` imported, or MissingExtra: "<what> needs <package>: pip install "mav-ahrs[<extra>]"".

    ``alternative``: a way to go on without it, appended ("or run with --no-plots")."""
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        package = _PACKAGES.get(top, top)
        tail = f", {alternative}" if alternative else ""
        hint = f'pip install "mav-ahrs[{extra}]"{tail}'
        raise MissingExtra(f"{what} needs the {package} package, which is not installed: {hint}") from exc
