"""Which asyncio event loop runs the service: uvloop where it is installed, the standard one otherwise.

At a 1 kHz IMU every datagram wakes the loop. Measured on this project's machine (docs/performance.md,
"The event loop and the datagram path"): a bare UDP receiver costs 114-165 us of CPU per datagram on
the standard loop and 43-78 us on uvloop; the whole service at 1 kHz, 29-33 % of a core on the standard
loop and 28-31 % on uvloop (the rest of the service dominates). uvloop is in the ``live`` extra on Linux
and macOS (it has no Windows build); ``event_loop = "asyncio"`` keeps the standard loop.
"""

from __future__ import annotations

import asyncio
import importlib.util
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from mav_ahrs.config import StartupError
from mav_ahrs.config.schema import EVENT_LOOPS as CHOICES

T = TypeVar("T")


def uvloop_installed() -> bool:
    return importlib.util.find_spec("uvloop") is not None


def resolve(choice: str) -> str:
    """The loop ``choice`` ("auto", "uvloop", "asyncio") names on this machine."""
    if choice == "asyncio" or (choice == "auto" and not uvloop_installed()):
        return "asyncio"
    if not uvloop_installed():
        raise StartupError(
            'event_loop = "uvloop", but uvloop is not installed: pip install "mav-ahrs[live]" '
            '(Linux and macOS), or set event_loop = "auto"'
        )
    return "uvloop"


def loop_factory(choice: str) -> Callable[[], asyncio.AbstractEventLoop] | None:
    if resolve(choice) == "asyncio":
        return None
    import uvloop

    factory: Callable[[], asyncio.AbstractEventLoop] = uvloop.new_event_loop
    return factory


def run(main: Coroutine[Any, Any, T], choice: str = "auto") -> T:
    """``asyncio.run(main)`` on the chosen loop."""
    try:
        factory = loop_factory(choice)
    except StartupError:
        main.close()  # never awaited: no "coroutine was never awaited" warning on the way out
        raise
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(main)


def running_loop_name() -> str:
    """ "uvloop" or "asyncio": the loop this coroutine runs on (for the start-up log line)."""
    return "uvloop" if type(asyncio.get_running_loop()).__module__.startswith("uvloop") else "asyncio"


__all__ = ["CHOICES", "loop_factory", "resolve", "run", "running_loop_name", "uvloop_installed"]
