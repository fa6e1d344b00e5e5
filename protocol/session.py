"""One connection's protocol state machine, Sans-I/O.

States: ``awaiting_start -> streaming -> draining -> closed``.

- ``awaiting_start``: only ``start`` is taken. The server answers ``ready`` (through
  ``encode``, which moves us to ``streaming``) or an error (we stay, the client may
  try again unless the error is fatal).
- ``streaming``: the inputs its source declares (``messages.SOURCE_INPUTS``: audio,
  words and style for speech; play for clips), then ``end``.
- ``draining``: after the client's ``end``; the server finishes and sends ``end``.
- ``closed``: after the server's ``end`` or a fatal error.

Transports feed whole messages: TCP through ``receive_frame`` (after
``protocol.framing.FrameDecoder``), WebSocket through ``receive_text`` /
``receive_binary``. Each returns the parsed client message or raises ``PeerError``.
"""

from __future__ import annotations

import enum
from typing import Any

import numpy as np

from gesturestream.protocol.codec import decode_json, decode_msgpack, encode_json, encode_msgpack
from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.framing import KIND_AUDIO, KIND_JSON, KIND_MSGPACK, Frame, encode_frame
from gesturestream.protocol.messages import (
    SOURCE_INPUTS,
    Audio,
    ClientMessage,
    End,
    EndMessage,
    ErrorMessage,
    FrameMessage,
    Ready,
    ServerMessage,
    Start,
    parse_client_message,
)


class State(enum.Enum):
    AWAITING_START = "awaiting_start"
    STREAMING = "streaming"
    DRAINING = "draining"
    CLOSED = "closed"


BYTES_PER_SAMPLE = {"pcm_s16le": 2, "f32le": 4}
# Float audio from resamplers and effects overshoots full scale a little: that much is
# clipped to [-1, 1]; beyond it the payload is refused (likely not float32 at 1.0 scale).
F32_MAX_ABS_SAMPLE = 1.5


class ServerProtocol:
    def __init__(self) -> None:
        self.state = State.AWAITING_START
        self.start: Start | None = None
        # Replies go in the encoding the client last wrote in, until ready fixes it.
        self.encoding = "json"

    # ------------------------------------------------------------ receiving

    def receive_frame(self, frame: Frame) -> ClientMessage:
        if frame.kind == KIND_AUDIO:
            return self._accept(self._binary(frame.payload))
        if frame.kind == KIND_MSGPACK:
            return self._receive_object(decode_msgpack(frame.payload), "msgpack")
        assert frame.kind == KIND_JSON, frame.kind  # FrameDecoder admits no other kind
        return self._receive_object(decode_json(frame.payload), "json")

    def receive_text(self, text: str) -> ClientMessage:
        return self._receive_object(decode_json(text), "json")

    def receive_binary(self, data: bytes) -> ClientMessage:
        """A binary WebSocket message: audio, unless the session speaks msgpack (then
        audio travels as ``{"type": "audio", "data": <bin>}``). Before start, a binary
        message is a msgpack start if it decodes as one, else audio too early."""
        if self.state is State.AWAITING_START:
            try:
                obj = decode_msgpack(data)
            except PeerError:
                obj = None
            if not isinstance(obj, dict):
                raise PeerError("not_started", "binary audio before start; send start first")
            return self._receive_object(obj, "msgpack")
        if self.encoding == "msgpack":
            return self._receive_object(decode_msgpack(data), "msgpack")
        return self._accept(self._binary(data))

    def _binary(self, data: bytes) -> ClientMessage:
        """A raw binary payload (a WebSocket binary message in a JSON session, a TCP 'A'
        frame) as the message type its session's source declares for it."""
        if self.start is None or self.state is not State.STREAMING:
            return Audio(data)  # refused by _accept: before start, or after end
        binary = SOURCE_INPUTS[self.start.source].binary
        if binary is None:
            raise PeerError("unexpected_input", f"a {self.start.source} session takes no binary payloads")
        message: ClientMessage = binary(data)
        return message

    def _receive_object(self, obj: Any, encoding: str) -> ClientMessage:
        if self.state is State.AWAITING_START:
            self.encoding = encoding
        return self._accept(parse_client_message(obj))

    def _accept(self, message: ClientMessage) -> ClientMessage:
        """The transition table."""
        if self.state is State.CLOSED:
            raise PeerError("already_ended", "the session is closed")
        if isinstance(message, Start):
            if self.state is not State.AWAITING_START:
                raise PeerError("already_started", "this connection already has a session")
            return message
        if self.state is State.AWAITING_START:
            raise PeerError("not_started", f"{type(message).__name__.lower()} before start; send start first")
        if self.state is State.DRAINING:
            raise PeerError("already_ended", "input after end")
        assert self.start is not None
        if isinstance(message, End):
            self.state = State.DRAINING
            return message
        if not isinstance(message, SOURCE_INPUTS[self.start.source].messages):
            raise PeerError(
                "unexpected_input", f"a {self.start.source} session takes no {type(message).__name__.lower()} messages"
            )
        if isinstance(message, Audio):
            self._check_audio(message.data)
        return message

    def _check_audio(self, data: bytes) -> None:
        assert self.start is not None
        width = BYTES_PER_SAMPLE[self.start.speech.audio_format]
        if not data:
            raise PeerError("bad_audio", "empty audio payload")
        if len(data) % width:
            raise PeerError(
                "bad_audio",
                f"{len(data)} bytes is not a whole number of {self.start.speech.audio_format} samples ({width} bytes each)",
            )
        if self.start.speech.audio_format == "f32le":
            samples = np.frombuffer(data, dtype="<f4")
            if not np.all(np.isfinite(samples)) or np.max(np.abs(samples)) > F32_MAX_ABS_SAMPLE:
                raise PeerError(
                    "bad_audio",
                    f"f32le audio must be finite samples in [-1, 1] (up to +-{F32_MAX_ABS_SAMPLE:g} is taken as"
                    " overshoot and clipped); is it really float32 at full scale 1.0?",
                )

    # ------------------------------------------------------------ sending

    def accept_start(self, start: Start) -> None:
        """The server took the start (it is about to send ``ready``)."""
        if self.state is not State.AWAITING_START:
            raise RuntimeError(f"accept_start in state {self.state}")
        self.start = start
        self.encoding = start.encoding

    def _transition_for_send(self, message: ServerMessage) -> None:
        if isinstance(message, Ready):
            if self.start is None:
                raise RuntimeError("ready before accept_start")
            self.state = State.STREAMING
        elif isinstance(message, EndMessage) or (isinstance(message, ErrorMessage) and message.fatal):
            self.state = State.CLOSED

    def encode(self, message: ServerMessage) -> bytes | str:
        """For WebSocket: text in JSON sessions, binary in msgpack ones."""
        self._transition_for_send(message)
        if isinstance(message, FrameMessage):
            if self.encoding == "json" and message.body_json:
                return message.json_text()
            if self.encoding == "msgpack" and message.body_msgpack:
                return message.msgpack_bytes()
        wire = message.to_wire()
        return encode_msgpack(wire) if self.encoding == "msgpack" else encode_json(wire)

    def encode_frame(self, message: ServerMessage) -> bytes:
        """For TCP: the same payload inside a length-prefixed frame."""
        payload = self.encode(message)
        if isinstance(payload, str):
            return encode_frame(KIND_JSON, payload.encode("utf-8"))
        return encode_frame(KIND_MSGPACK, payload)


def error_message(error: PeerError) -> ErrorMessage:
    return ErrorMessage(code=error.code, message=error.message, fatal=error.fatal)
