"""The client side of one connection, Sans-I/O: builds the client's messages (checked by
the same parser the server uses, so a mistake is caught before it is sent), encodes them
for the transport in the session's encoding, and turns the server's bytes back into
messages. tools/client/wire.py is the I/O shell around it; no sockets here.

States: ``awaiting_ready`` (start sent or about to be) -> ``streaming`` (``ready``
came; from then on a msgpack session is written in msgpack) -> ``closed`` (``end`` or a
fatal error came).

    client = ClientProtocol("websocket")
    send(client.encode(start(source="speech", sample_rate_hz=16000)))
    for item in received: message = client.receive_websocket(item)
"""

from __future__ import annotations

import enum
from typing import Any

from gesturestream.protocol.codec import decode_json, decode_msgpack, encode_json, encode_msgpack
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.framing import KIND_AUDIO, KIND_JSON, KIND_MSGPACK, FrameDecoder, encode_frame
from gesturestream.protocol.messages import PROTOCOL_VERSION, parse_client_message

TRANSPORTS = ("websocket", "tcp")
MAX_SERVER_MESSAGE_BYTES = 64 << 20


class ClientState(enum.Enum):
    AWAITING_READY = "awaiting_ready"
    STREAMING = "streaming"
    CLOSED = "closed"


# ------------------------------------------------------------------ the client's messages


def _checked(message: dict[str, Any]) -> dict[str, Any]:
    """``message`` if the server's own parser takes it; else ValueError with its reason."""
    try:
        parse_client_message(message)
    except PeerError as error:
        raise ValueError(f"{error.code}: {error.message}") from None
    return message


def start(**fields: Any) -> dict[str, Any]:
    """A ``start`` (docs/PROTOCOL.md lists the fields; None values are left out)."""
    return _checked({"type": "start", "version": PROTOCOL_VERSION, **{k: v for k, v in fields.items() if v is not None}})


def play(clip: str, loop: bool = False, blend_s: float | None = None, at_s: float | None = None) -> dict[str, Any]:
    message: dict[str, Any] = {"type": "play", "clip": clip, "loop": loop}
    if blend_s is not None:
        message["blend_s"] = blend_s
    if at_s is not None:
        message["at_s"] = round(at_s, 6)
    return _checked(message)


def words(timed: list[dict[str, Any]]) -> dict[str, Any]:
    """``timed``: ``{"word", "start_s", "end_s"}`` each."""
    return _checked({"type": "words", "words": list(timed)})


def style(speaker: int | None = None, gain: float | None = None) -> dict[str, Any]:
    message: dict[str, Any] = {"type": "style"}
    if speaker is not None:
        message["speaker"] = speaker
    if gain is not None:
        message["gain"] = gain
    return _checked(message)


def landmarks(
    points: list[list[float]], time_s: float, visibility: list[float] | None = None, root_m: list[float] | None = None
) -> dict[str, Any]:
    """A pose session's frame: MediaPipe's 33 world landmarks (metres), their visibility and
    the body's move since tracking began (metres, the same axes)."""
    message: dict[str, Any] = {"type": "landmarks", "time_s": round(time_s, 6), "points": points}
    if visibility is not None:
        message["visibility"] = visibility
    if root_m is not None:
        message["root_m"] = root_m
    return _checked(message)


def end() -> dict[str, Any]:
    return {"type": "end"}


# ------------------------------------------------------------------ the connection


class ClientProtocol:
    def __init__(self, transport: str) -> None:
        if transport not in TRANSPORTS:
            raise ValueError(f"transport must be one of {TRANSPORTS}")
        self.transport = transport
        self.state = ClientState.AWAITING_READY
        self.encoding = "json"  # what we write in; msgpack once a msgpack session is ready
        self.ready: dict[str, Any] | None = None
        self._decoder = FrameDecoder(MAX_SERVER_MESSAGE_BYTES)

    # ------------------------------------------------------------ out

    def encode(self, message: dict[str, Any]) -> bytes | str:
        """What to write for one client message: a WebSocket text or binary message, or a
        TCP frame."""
        if self.transport == "websocket":
            return encode_msgpack(message) if self.encoding == "msgpack" else encode_json(message)
        if self.encoding == "msgpack":
            return encode_frame(KIND_MSGPACK, encode_msgpack(message))
        return encode_frame(KIND_JSON, encode_json(message).encode())

    def encode_audio(self, data: bytes) -> bytes:
        """Audio bytes in the session's sample format: a binary WebSocket message (inside
        ``{"type": "audio", "data": ...}`` in a msgpack session) or a TCP ``A`` frame."""
        if self.transport == "tcp":
            return encode_frame(KIND_AUDIO, data)
        return encode_msgpack({"type": "audio", "data": data}) if self.encoding == "msgpack" else data

    # ------------------------------------------------------------ in

    def receive_websocket(self, data: bytes | str) -> dict[str, Any]:
        """One WebSocket message from the server: text is JSON, binary msgpack."""
        return self._received(decode_json(data) if isinstance(data, str) else decode_msgpack(data))

    def receive_tcp(self, chunk: bytes) -> list[dict[str, Any]]:
        """TCP bytes as they came: every whole message they complete."""
        return [
            self._received(decode_msgpack(frame.payload) if frame.kind == KIND_MSGPACK else decode_json(frame.payload))
            for frame in self._decoder.receive_data(chunk)
        ]

    def _received(self, message: Any) -> dict[str, Any]:
        if not isinstance(message, dict):
            raise ValueError(f"server sent a non-object message: {message!r}")
        kind = message.get("type")
        if kind == "ready":
            self.ready = message
            self.state = ClientState.STREAMING
            self.encoding = str(message.get("encoding", "json"))
        elif kind == "end" or (kind == "error" and message.get("fatal")):
            self.state = ClientState.CLOSED
        return message
