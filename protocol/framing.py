"""Length-prefixed framing for TCP, Sans-I/O.

Each message on the stream is a 9-byte header, ``!QB``: the payload length as a
big-endian unsigned 64-bit integer (NVIDIA's Omniverse Live Link framing) and one
kind byte, then the payload. The length is checked against the limit as soon as the
header is complete, before any of the payload is buffered.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from gesturestream.protocol.errors import PeerError

HEADER = struct.Struct("!QB")
KIND_JSON = ord("J")
KIND_MSGPACK = ord("M")
KIND_AUDIO = ord("A")
KINDS = frozenset({KIND_JSON, KIND_MSGPACK, KIND_AUDIO})


@dataclass(frozen=True)
class Frame:
    kind: int
    payload: bytes


def encode_frame(kind: int, payload: bytes) -> bytes:
    return HEADER.pack(len(payload), kind) + payload


class FrameDecoder:
    """Feed bytes with ``receive_data``; whole frames come out; ``receive_eof`` at the end."""

    def __init__(self, max_payload_bytes: int) -> None:
        self.max_payload_bytes = max_payload_bytes  # may be raised between calls (after a start)
        self._buffer = bytearray()
        self._pending: tuple[int, int] | None = None  # (length, kind) of the frame being read

    @property
    def buffered_bytes(self) -> int:
        return len(self._buffer)

    def receive_data(self, data: bytes) -> list[Frame]:
        """Whole frames in ``data``; a bad header raises, after the frames before it."""
        self._buffer += data
        return self.buffered_frames()

    def buffered_frames(self) -> list[Frame]:
        """Whole frames in the bytes already received, judged by the limit as it is now.
        A bad header raises; behind whole frames it is left in the buffer and raises on the
        next call instead (those frames are handled first), so a limit raised meanwhile
        -- a start taken in the same read as a large message -- judges it anew."""
        frames: list[Frame] = []
        try:
            self._split(frames)
        except PeerError:
            if not frames:
                raise
        return frames

    def _split(self, frames: list[Frame]) -> None:
        while True:
            if self._pending is None:
                if len(self._buffer) < HEADER.size:
                    return
                length, kind = HEADER.unpack_from(self._buffer)
                if kind not in KINDS:
                    raise PeerError("malformed_frame", f"unknown frame kind byte {kind:#04x}")
                if length > self.max_payload_bytes:
                    raise PeerError("payload_too_large", f"frame of {length} bytes exceeds the limit of {self.max_payload_bytes}")
                del self._buffer[: HEADER.size]  # only a good header is taken
                self._pending = (length, kind)
            length, kind = self._pending
            if len(self._buffer) < length:
                return
            frames.append(Frame(kind, bytes(self._buffer[:length])))
            del self._buffer[:length]
            self._pending = None

    def receive_eof(self) -> None:
        if self._pending is None and len(self._buffer) >= HEADER.size:
            self._split([])  # a bad header left behind whole frames raises its own error
        if self._pending is not None or self._buffer:
            raise PeerError("malformed_frame", f"stream ended inside a frame ({len(self._buffer)} bytes pending)")
