"""Clip sessions: real motion capture played by name (``play``), no start options of their own."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from gesturestream.protocol.fields import MAX_SESSION_TIME_S, boolean, check_keys, number, string

MAX_BLEND_S = 10.0


@dataclass(frozen=True)
class Play:
    clip: str
    loop: bool = False
    blend_s: float = 0.3
    at_s: float | None = None  # session time to start at; None: now


@dataclass(frozen=True)
class ClipOptions:
    """A clip session's start options: none yet (its output options are common)."""


OPTION_KEYS: frozenset[str] = frozenset()


def parse_options(obj: dict[str, Any]) -> ClipOptions:
    return ClipOptions()


def parse_play(obj: dict[str, Any]) -> Play:
    check_keys(obj, frozenset({"clip", "loop", "blend_s", "at_s"}), "play")
    blend_s = number(obj, "blend_s", Play.blend_s, "play", maximum=MAX_BLEND_S)
    at_s = None if obj.get("at_s") is None else number(obj, "at_s", None, "play", maximum=MAX_SESSION_TIME_S)
    return Play(clip=string(obj, "clip", None, "play"), loop=boolean(obj, "loop", False, "play"), blend_s=blend_s, at_s=at_s)


PARSERS = {"play": parse_play}
BINARY = None
