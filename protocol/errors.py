"""Error codes, classified once.

``PeerError`` is the client's fault: it becomes an ``error`` message with a stable
code. Anything else raised while handling a message is our bug: the server logs the
traceback and answers ``internal_error``. ``FATAL`` says whether the connection is
closed after the reply (the stream cannot be trusted any more, or the peer may not
stay); every other error leaves the session as it was.
"""

from __future__ import annotations

ERROR_CODES: dict[str, str] = {
    # code: what it means (docs/PROTOCOL.md lists the same table)
    "malformed_frame": "TCP frame header invalid or stream ended inside a frame",
    "payload_too_large": "message larger than the server's limit",
    "malformed_message": "payload is not valid JSON / msgpack, or not an object",
    "invalid_message": "a field is missing, of the wrong type or out of range",
    "unknown_message_type": "the 'type' field names no client message",
    "unsupported_version": "protocol version not spoken by this server",
    "unsupported_option": "start asks for a format, encoding, pacing or convention we lack",
    "unsupported_sample_rate": "sample_rate_hz not accepted",
    "unsupported_audio_format": "audio_format not accepted",
    "source_unavailable": "the requested motion source is not loaded on this server",
    "not_started": "a message other than start arrived before start",
    "already_started": "a second start on the same connection",
    "already_ended": "input after end",
    "bad_audio": "audio payload does not fit the session's sample format",
    "unexpected_input": "input the session's source does not take",
    "unknown_clip": "play names a clip the library does not have",
    "words_late": "notice: words arrived after their frames were made and counted for nothing there",
    "audio_backlog": "audio arrives much faster than real time; the chunk was refused, send slower",
    "rate_limited": "more input of one kind than a session can use (e.g. words denser than speech); it was refused",
    "unauthorized": "missing or wrong access token",
    "server_full": "the server holds its maximum number of sessions",
    "server_busy": "the inference has no room for another speech session now (its measured load); try later or elsewhere",
    "subject_in_use": "start names a LiveLink subject that another live session (or another skeleton) has",
    "unmappable_skeleton": "start.target_skeleton cannot carry the served motion (the message names the missing humanoid bones)",
    "start_timeout": "no start within the handshake time",
    "idle_timeout": "a speech session sent nothing for too long; its slot is freed",
    "shutting_down": "the server is stopping",
    "draining": "the server is draining (being stopped or replaced): start the session on another replica",
    "inference_restarted": "the inference worker died and a new one starts: this session ended, start a new one",
    "internal_error": "a bug on our side; the server log has the details",
}

FATAL: frozenset[str] = frozenset(
    {
        "malformed_frame",
        "payload_too_large",
        "unauthorized",
        "server_full",
        "server_busy",
        "start_timeout",
        "idle_timeout",
        "shutting_down",
        "draining",
        "inference_restarted",
        "internal_error",
    }
)


class PeerError(Exception):
    """The peer sent something we refuse; ``code`` is one of ``ERROR_CODES``."""

    def __init__(self, code: str, message: str) -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message

    @property
    def fatal(self) -> bool:
        return self.code in FATAL
