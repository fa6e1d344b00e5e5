"""The session-recording format (docs/PROTOCOL.md, "Session recordings").

JSON Lines. The first line is a header object::

    {"format": "gesturestream-recording", "version": 1, "created_unix": ..., "url": ...}

then one event per line, in the order they happened at the client::

    {"t_s": 0.0123, "dir": "in",  "message": {...}}      client -> server message
    {"t_s": 0.0456, "dir": "in",  "audio_b64": "..."}    client -> server audio payload
    {"t_s": 0.0789, "dir": "out", "message": {...}}      server -> client message

``t_s`` is seconds on the client's monotonic clock since the connection opened.
"""

from __future__ import annotations

import base64
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

RECORDING_FORMAT = "gesturestream-recording"
RECORDING_VERSION = 1


@dataclass(frozen=True)
class Event:
    t_s: float
    direction: str  # "in" (client to server) or "out"
    message: dict[str, Any] | None = None
    audio: bytes | None = None


class Recorder:
    def __init__(self, path: Path, url: str) -> None:
        self._file: IO[str] = open(path, "w", encoding="utf-8")  # noqa: SIM115 (closed in close())
        self._origin = time.monotonic()
        self._write({"format": RECORDING_FORMAT, "version": RECORDING_VERSION, "created_unix": time.time(), "url": url})

    def _write(self, obj: dict[str, Any]) -> None:
        self._file.write(json.dumps(obj, separators=(",", ":")) + "\n")

    def _now(self) -> float:
        return round(time.monotonic() - self._origin, 6)

    def message_in(self, message: dict[str, Any]) -> None:
        self._write({"t_s": self._now(), "dir": "in", "message": message})

    def audio_in(self, data: bytes) -> None:
        self._write({"t_s": self._now(), "dir": "in", "audio_b64": base64.b64encode(data).decode("ascii")})

    def message_out(self, message: dict[str, Any]) -> None:
        self._write({"t_s": self._now(), "dir": "out", "message": message})

    def close(self) -> None:
        self._file.close()


def read_recording(path: Path) -> tuple[dict[str, Any], list[Event]]:
    lines = Path(path).read_text(encoding="utf-8").splitlines()
    if not lines:
        raise ValueError(f"{path}: empty recording")
    header = json.loads(lines[0])
    if header.get("format") != RECORDING_FORMAT or header.get("version") != RECORDING_VERSION:
        raise ValueError(f"{path}: not a {RECORDING_FORMAT} v{RECORDING_VERSION} file")
    return header, list(_events(lines[1:], path))


def _events(lines: list[str], path: Path) -> Iterator[Event]:
    for number, line in enumerate(lines, start=2):
        obj = json.loads(line)
        direction = obj.get("dir")
        if direction not in ("in", "out") or not isinstance(obj.get("t_s"), (int, float)):
            raise ValueError(f"{path}:{number}: event needs 't_s' and 'dir' in/out")
        if "audio_b64" in obj:
            yield Event(float(obj["t_s"]), direction, audio=base64.b64decode(obj["audio_b64"]))
        else:
            yield Event(float(obj["t_s"]), direction, message=obj["message"])
