"""The Live Link Face app's UDP packet (Epic's iPhone app; Unreal's Apple ARKit face
source reads it), Sans-I/O: bytes in, a packet out, and back.

Layout, all big-endian (network order):

    u8  version (6)
    i32 device id length, then that many bytes of UTF-8
    i32 subject name length, then that many bytes of UTF-8
    i32 frame number, f32 sub-frame       (the frame time)
    i32 fps numerator, i32 fps denominator (the frame rate)
    u8  value count (61), then that many f32

The values are ``models.face.model.ARKIT_CURVES`` in order: the 52 ARKit blendshapes
(0 .. 1), then head yaw/pitch/roll and each eye's yaw/pitch/roll (radians). The first
packet of a connection in the app's own stream may be shorter (no frame data: a
subject announcement); ``decode`` reads it as a packet with no values.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

VERSION = 6
VALUE_COUNT = 61
MAX_NAME_BYTES = 256  # device ids are UUIDs, subjects short names; a longer one is no packet
MAX_PACKET_BYTES = 1 + 4 + MAX_NAME_BYTES + 4 + MAX_NAME_BYTES + 16 + 1 + 4 * VALUE_COUNT


class LiveLinkFaceError(ValueError):
    """Not a Live Link Face packet; ``code`` says why, for a counter."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code


@dataclass(frozen=True)
class LiveLinkFacePacket:
    device_id: str
    subject: str
    frame: int = 0
    sub_frame: float = 0.0
    fps_numerator: int = 60
    fps_denominator: int = 1
    values: tuple[float, ...] = ()  # VALUE_COUNT, or none in a subject announcement


def encode(packet: LiveLinkFacePacket) -> bytes:
    device, subject = packet.device_id.encode("utf-8"), packet.subject.encode("utf-8")
    if len(device) > MAX_NAME_BYTES or len(subject) > MAX_NAME_BYTES:
        raise ValueError(f"device id and subject are at most {MAX_NAME_BYTES} bytes of UTF-8")
    head = struct.pack(f">Bi{len(device)}si{len(subject)}s", VERSION, len(device), device, len(subject), subject)
    if not packet.values:
        return head
    if len(packet.values) != VALUE_COUNT:
        raise ValueError(f"a packet carries {VALUE_COUNT} values, got {len(packet.values)}")
    time = struct.pack(">ifii", packet.frame, packet.sub_frame, packet.fps_numerator, packet.fps_denominator)
    return head + time + struct.pack(f">B{VALUE_COUNT}f", VALUE_COUNT, *packet.values)


def decode(data: bytes) -> LiveLinkFacePacket:
    """One datagram; ``LiveLinkFaceError`` for anything that is not a whole packet."""
    if len(data) > MAX_PACKET_BYTES:
        raise LiveLinkFaceError("too_long", f"{len(data)} bytes is more than a packet holds ({MAX_PACKET_BYTES})")
    if len(data) < 9:
        raise LiveLinkFaceError("truncated", f"{len(data)} bytes is too short for a packet")
    if data[0] != VERSION:
        raise LiveLinkFaceError("bad_version", f"packet version {data[0]}, expected {VERSION}")
    at = 1
    names = []
    for what in ("device id", "subject"):
        if at + 4 > len(data):
            raise LiveLinkFaceError("truncated", f"the packet ends inside the {what} length")
        (length,) = struct.unpack_from(">i", data, at)
        at += 4
        if not 0 <= length <= MAX_NAME_BYTES or at + length > len(data):
            raise LiveLinkFaceError("bad_length", f"{what} length {length} does not fit the packet")
        try:
            names.append(data[at : at + length].decode("utf-8"))
        except UnicodeDecodeError:
            raise LiveLinkFaceError("bad_text", f"the {what} is not UTF-8") from None
        at += length
    if at == len(data):
        return LiveLinkFacePacket(names[0], names[1])
    if at + 17 > len(data):
        raise LiveLinkFaceError("truncated", "the packet ends inside its frame time")
    frame, sub_frame, numerator, denominator, count = struct.unpack_from(">ifiiB", data, at)
    at += 17
    if count != VALUE_COUNT:
        raise LiveLinkFaceError("bad_count", f"{count} values, expected {VALUE_COUNT}")
    if len(data) != at + 4 * count:
        raise LiveLinkFaceError("bad_length", f"{len(data) - at} bytes for {count} values (expected {4 * count})")
    values = struct.unpack_from(f">{count}f", data, at)
    if any(value != value or abs(value) > 1e6 for value in values):  # NaN or absurd: no face sends it
        raise LiveLinkFaceError("bad_value", "a value is NaN or out of range")
    return LiveLinkFacePacket(names[0], names[1], frame, sub_frame, numerator, denominator, values)
