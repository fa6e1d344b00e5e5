"""Field validation shared by every client message's parser (protocol/messages.py and
each source's own messages in protocol/sources/): a problem is a ``PeerError`` with the
field's name in its message."""

from __future__ import annotations

import math
from typing import Any

from gesturestream.protocol.errors import PeerError

# Session times (duration_s, at_s, word times) are bounded so that frame arithmetic on
# them stays finite: a week of session time is far beyond any real session.
MAX_SESSION_TIME_S = 7 * 24 * 3600.0
# The coordinate conventions a client may name (a session's frames, an uploaded rig's
# numbers): models/motion/conventions.CONVENTIONS has one of each.
COORDINATES = ("authored", "unreal", "unity")


def invalid(message: str) -> PeerError:
    return PeerError("invalid_message", message)


def check_keys(obj: dict[str, Any], allowed: frozenset[str], kind: str) -> None:
    if not all(isinstance(key, str) for key in obj):  # msgpack maps may have bin keys
        raise invalid(f"{kind}: field names must be strings")
    unknown = sorted(set(obj) - allowed - {"type"})
    if unknown:
        raise invalid(f"{kind}: unknown field(s) {unknown}")


def string(obj: dict[str, Any], key: str, default: str | None, kind: str, max_chars: int = 256) -> str:
    value = obj.get(key, default)
    if not isinstance(value, str):
        raise invalid(f"{kind}.{key} must be a string")
    if not value or len(value) > max_chars:
        raise invalid(f"{kind}.{key} must have 1 to {max_chars} characters")
    return value


def choice(obj: dict[str, Any], key: str, default: str, choices: tuple[str, ...], kind: str, code: str) -> str:
    value = obj.get(key, default)
    if not isinstance(value, str):
        raise invalid(f"{kind}.{key} must be a string")
    if value not in choices:
        raise PeerError(code, f"{kind}.{key}={value!r} is not one of {list(choices)}")
    return value


def number(
    obj: dict[str, Any], key: str, default: float | None, kind: str, minimum: float = 0.0, maximum: float = math.inf
) -> float:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise invalid(f"{kind}.{key} must be a number")
    try:
        number = float(value)  # a 400-digit JSON integer does not fit a float
    except OverflowError:
        number = math.inf
    if not math.isfinite(number) or number < minimum or number > maximum:
        bounds = f">= {minimum}" if maximum == math.inf else f"within [{minimum}, {maximum}]"
        raise invalid(f"{kind}.{key} must be finite and {bounds}")
    return number


def as_integer(value: object) -> int | None:
    """JSON has one number type: 16000.0 is the integer 16000, as JSON Schema says too."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return None


def integer(obj: dict[str, Any], key: str, default: int | None, kind: str) -> int:
    value = as_integer(obj.get(key, default))
    if value is None:
        raise invalid(f"{kind}.{key} must be an integer")
    return value


def boolean(obj: dict[str, Any], key: str, default: bool, kind: str) -> bool:
    value = obj.get(key, default)
    if not isinstance(value, bool):
        raise invalid(f"{kind}.{key} must be true or false")
    return value
