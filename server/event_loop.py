"""Which event loop runs a command: uvloop where it is installed (Linux and macOS; the
default install brings it there), else the standard library's.

Why: at 100 real-time speech sessions the server's loop process spent ~60 % of a core
on socket reads, writes and callbacks under asyncio's loop and ~50 % under uvloop, and
the frames' pacing lateness tail shrank with it (docs/BENCHMARKS.md, session 6). Both
loops run the same code; the tests run on the standard one, the serve subprocess tests
on the default.
"""

from __future__ import annotations

import asyncio
from collections.abc import Coroutine
from typing import Any, TypeVar

T = TypeVar("T")
EVENT_LOOPS = ("auto", "asyncio", "uvloop")


def uvloop_available() -> bool:
    try:
        import uvloop  # noqa: F401
    except ImportError:
        return False
    return True


def resolve(kind: str) -> str:
    """``auto`` -> ``uvloop`` if installed, else ``asyncio``; an explicit choice as is."""
    if kind not in EVENT_LOOPS:
        raise ValueError(f"event loop must be one of {', '.join(EVENT_LOOPS)}")
    if kind == "auto":
        return "uvloop" if uvloop_available() else "asyncio"
    if kind == "uvloop" and not uvloop_available():
        raise ValueError("event loop 'uvloop' asked for, but uvloop is not installed (pip install uvloop)")
    return kind


def run(coroutine: Coroutine[Any, Any, T], kind: str = "auto") -> T:
    if resolve(kind) == "uvloop":
        import uvloop

        return uvloop.run(coroutine)
    return asyncio.run(coroutine)
