"""Wire messages as frozen dataclasses, and their validation.

Client messages are parsed from already-decoded objects (``dict``) by
``parse_client_message``; server messages turn into plain objects with ``to_wire``.
Every problem with a client message is a ``PeerError``; nothing else escapes.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeAlias

import msgpack

from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.fields import (
    COORDINATES,
    MAX_SESSION_TIME_S,
    check_keys,
    choice,
    integer,
    invalid,
    number,
    string,
)
from gesturestream.protocol.sources import clip, pose, speech
from gesturestream.protocol.sources.clip import MAX_BLEND_S, ClipOptions, Play
from gesturestream.protocol.sources.pose import LANDMARK_COUNT, MAX_LANDMARK_M, MAX_ROOT_M, Landmarks, PoseOptions
from gesturestream.protocol.sources.speech import (
    AUDIO_FORMATS,
    MAX_GAIN,
    MAX_SPEAKER_ID,
    MAX_WORD_CHARS,
    MAX_WORDS_PER_MESSAGE,
    MAX_WORDS_WAIT_S,
    SAMPLE_RATES_HZ,
    Audio,
    SpeechOptions,
    Style,
    Word,
    Words,
)
from gesturestream.protocol.target_skeleton import TargetSkeletonSpec, parse_target_skeleton

PROTOCOL_VERSION = 1
FRAME_FORMATS = ("livelink", "livelink-euler", "arrays")
ENCODINGS = ("json", "msgpack")
PACINGS = ("realtime", "asap")
ROTATION_ORDERS = ("xyzw", "wxyz")
MAX_SUBJECT_CHARS = 64
# Re-exported for the modules that import them from here: each source's own names.
__all__ = [
    "AUDIO_FORMATS", "LANDMARK_COUNT", "MAX_BLEND_S", "MAX_GAIN", "MAX_LANDMARK_M", "MAX_ROOT_M", "MAX_SESSION_TIME_S",
    "MAX_SPEAKER_ID", "MAX_WORDS_PER_MESSAGE", "MAX_WORDS_WAIT_S", "MAX_WORD_CHARS", "SAMPLE_RATES_HZ", "Audio",
    "ClipOptions", "Landmarks", "Play", "PoseOptions", "SpeechOptions", "Style", "Word", "Words",
]  # fmt: skip


# ------------------------------------------------------------------ client messages


SourceOptions: TypeAlias = ClipOptions | SpeechOptions | PoseOptions


@dataclass(frozen=True)
class Start:
    """The session's common fields, and its source's own options (``options``: the block
    of the source it names; on the wire every field is at the top level)."""

    version: int = PROTOCOL_VERSION
    subject: str | None = None  # None: the server names it (gesturestream-<n>, in ready)
    source: str = "clip"
    format: str = "livelink"
    encoding: str = "json"
    pacing: str = "realtime"
    rotation_order: str = "xyzw"
    coordinates: str = "authored"
    duration_s: float | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a log line
    vmc_port: int | None = None  # this session also as VMC bundles to the client's own host, this port
    livelinkface_port: int | None = None  # this session's face also as Live Link Face packets to the client's host
    face_subject: str | None = None  # a Live Link Face phone subject whose face this session's frames carry
    # The skeleton this session's frames come in (a preset or the client's rig); None: the source's.
    target_skeleton: TargetSkeletonSpec | None = None
    options: SourceOptions = field(default_factory=ClipOptions)

    def __post_init__(self) -> None:
        expected = SOURCE_INPUTS[self.source].options if self.source in SOURCE_INPUTS else None
        if expected is not None and not isinstance(self.options, expected):
            raise TypeError(f"a {self.source} start takes {expected.__name__}, not {type(self.options).__name__}")

    @property
    def speech(self) -> SpeechOptions:
        """A speech session's options (a TypeError for another source's start)."""
        if not isinstance(self.options, SpeechOptions):
            raise TypeError(f"a {self.source} start has no speech options")
        return self.options

    @property
    def pose(self) -> PoseOptions:
        """A pose session's options (a TypeError for another source's start)."""
        if not isinstance(self.options, PoseOptions):
            raise TypeError(f"a {self.source} start has no pose options")
        return self.options


@dataclass(frozen=True)
class End:
    pass


ClientMessage: TypeAlias = Start | Audio | Words | Play | Style | End | Landmarks


@dataclass(frozen=True)
class SourceInputs:
    """What a session of one source takes while streaming, declared so the state machine
    (protocol/session.py) routes and refuses by it: its message types, the type a raw
    binary payload is (None: the source takes none), and its block of start options
    with its parser (protocol/sources/<name>.py)."""

    messages: tuple[type, ...]
    binary: type | None
    options: type = ClipOptions  # a source with no start options of its own takes the empty block
    parse_options: Callable[[dict[str, Any]], Any] = clip.parse_options
    option_keys: frozenset[str] = frozenset()


# The session sources, by the name ``start.source`` gives. A new source is one module
# under protocol/sources/ (its messages and options), one entry here, one module under
# server/sources/ and one line in its default_sources.
SOURCE_INPUTS: dict[str, SourceInputs] = {
    "clip": SourceInputs((Play,), None, ClipOptions, clip.parse_options, clip.OPTION_KEYS),
    "speech": SourceInputs((Audio, Words, Style), Audio, SpeechOptions, speech.parse_options, speech.OPTION_KEYS),
    "pose": SourceInputs((Landmarks,), None, PoseOptions, pose.parse_options, pose.OPTION_KEYS),
}
SOURCES = tuple(SOURCE_INPUTS)


# ------------------------------------------------------------------ server messages


@dataclass(frozen=True)
class Ready:
    session_id: str
    fps: float
    subject: str
    source: str
    format: str
    encoding: str
    pacing: str
    conventions: dict[str, str]
    skeleton: dict[str, Any]  # names, parents, rest_offsets, rotation_orders
    clips: tuple[dict[str, Any], ...]  # {"name", "frames", "duration_s"}
    send_queue_frames: int
    duration_s: float | None
    model: dict[str, Any] | None = None  # speech sessions: the model and latency facts
    curves: tuple[str, ...] = ()  # the source's named curves, in their per-frame order
    version: int = PROTOCOL_VERSION

    def to_wire(self) -> dict[str, Any]:
        return {
            "type": "ready",
            "version": self.version,
            "session_id": self.session_id,
            "fps": self.fps,
            "subject": self.subject,
            "source": self.source,
            "format": self.format,
            "encoding": self.encoding,
            "pacing": self.pacing,
            "conventions": dict(self.conventions),
            "skeleton": self.skeleton,
            "clips": list(self.clips),
            "send_queue_frames": self.send_queue_frames,
            "duration_s": self.duration_s,
            "model": self.model,
            # only sources with curves announce them: every other ready stays as it was
            **({"curves": list(self.curves)} if self.curves else {}),
        }


@dataclass(frozen=True)
class FrameMessage:
    """One animation frame; ``body`` holds the format's fields (``joints`` or arrays),
    or ``body_json`` the same fields as JSON members text (a JSON session's livelink
    frames: ``protocol.formats.LiveLinkJson``), which ``json_text`` writes as is, or
    ``body_msgpack`` the arrays entries (``body_msgpack_entries`` of them: locations,
    rotations and, with curves, curves) as msgpack bytes (a msgpack session's arrays
    frames: ``protocol.formats.ArraysMsgpack``), which ``msgpack_bytes`` writes as is."""

    seq: int
    time_s: float
    body: dict[str, Any] = field(default_factory=dict)
    body_json: str = ""
    body_msgpack: bytes = b""
    body_msgpack_entries: int = 2

    def to_wire(self) -> dict[str, Any]:
        body = self.body
        if self.body_json:
            body = json.loads("{" + self.body_json + "}")
        elif self.body_msgpack:
            body = msgpack.unpackb(bytes([0x80 | self.body_msgpack_entries]) + self.body_msgpack)
        return {"type": "frame", "seq": self.seq, "time_s": self.time_s, **body}

    def msgpack_bytes(self) -> bytes:
        """The msgpack message, byte for byte ``packb(to_wire())``, without a parse."""
        if not self.body_msgpack:
            raise ValueError("msgpack_bytes needs body_msgpack")
        return (
            bytes([0x80 | (3 + self.body_msgpack_entries)])  # a fixmap: type, seq, time_s + the body's
            + b"\xa4type\xa5frame\xa3seq"
            + msgpack.packb(self.seq)
            + b"\xa6time_s"
            + msgpack.packb(float(self.time_s))
            + self.body_msgpack
        )

    def json_text(self) -> str:
        """The JSON message text, ``encode_json(to_wire())``'s numbers without a parse."""
        if not self.body_json:
            raise ValueError("json_text needs body_json")
        return f'{{"type":"frame","seq":{self.seq:d},"time_s":{float(self.time_s)!r},{self.body_json}}}'


@dataclass(frozen=True)
class Dropped:
    """Frames the server dropped for a slow reader since the last notice."""

    count: int
    total: int
    policy: str = "drop-oldest"

    def to_wire(self) -> dict[str, Any]:
        return {"type": "dropped", "count": self.count, "total": self.total, "policy": self.policy}


@dataclass(frozen=True)
class EndMessage:
    frames: int
    dropped: int
    reason: str  # "complete", "client_end", "shutdown"

    def to_wire(self) -> dict[str, Any]:
        return {"type": "end", "frames": self.frames, "dropped": self.dropped, "reason": self.reason}


@dataclass(frozen=True)
class ErrorMessage:
    code: str
    message: str
    fatal: bool

    def to_wire(self) -> dict[str, Any]:
        return {"type": "error", "code": self.code, "message": self.message, "fatal": self.fatal}


ServerMessage = Ready | FrameMessage | Dropped | EndMessage | ErrorMessage


# ------------------------------------------------------------------ validation


_COMMONSTART_FIELDS = frozenset(Start.__dataclass_fields__) - {"options"}
START_FIELDS = _COMMONSTART_FIELDS.union(*(inputs.option_keys for inputs in SOURCE_INPUTS.values()))


def _parse_start(obj: dict[str, Any]) -> Start:
    check_keys(obj, START_FIELDS, "start")
    if "version" not in obj:
        raise invalid("start.version is required")
    version = integer(obj, "version", None, "start")
    if version != PROTOCOL_VERSION:
        raise PeerError(
            "unsupported_version", f"protocol version {version} is not supported; this server speaks {PROTOCOL_VERSION}"
        )
    subject = None
    if obj.get("subject") is not None:
        subject = string(obj, "subject", None, "start", MAX_SUBJECT_CHARS)
        if not subject.isascii() or not subject.isprintable():
            raise invalid("start.subject must be printable ASCII (LiveLink reads names as ASCII)")
    # Every source's fields are checked whatever the source (a start that names a field
    # wrongly is refused, not silently ignored); the session keeps its own source's block.
    blocks = {name: inputs.parse_options(obj) for name, inputs in SOURCE_INPUTS.items()}
    duration_s = obj.get("duration_s")
    if duration_s is not None:
        duration_s = number(obj, "duration_s", None, "start", maximum=MAX_SESSION_TIME_S)
    token = obj.get("token")
    if token is not None and not isinstance(token, str):
        raise invalid("start.token must be a string")
    vmc_port = _port(obj, "vmc_port")
    face_subject = None
    if obj.get("face_subject") is not None:
        face_subject = string(obj, "face_subject", None, "start", MAX_SUBJECT_CHARS)
    livelinkface_port = _port(obj, "livelinkface_port")
    opt = "unsupported_option"
    source = choice(obj, "source", Start.source, tuple(SOURCE_INPUTS), "start", opt)  # registered now
    return Start(
        version=version,
        subject=subject,
        source=source,
        format=choice(obj, "format", Start.format, FRAME_FORMATS, "start", opt),
        encoding=choice(obj, "encoding", Start.encoding, ENCODINGS, "start", opt),
        pacing=choice(obj, "pacing", Start.pacing, PACINGS, "start", opt),
        rotation_order=choice(obj, "rotation_order", Start.rotation_order, ROTATION_ORDERS, "start", opt),
        coordinates=choice(obj, "coordinates", Start.coordinates, COORDINATES, "start", opt),
        duration_s=duration_s,
        token=token,
        vmc_port=vmc_port,
        livelinkface_port=livelinkface_port,
        face_subject=face_subject,
        target_skeleton=parse_target_skeleton(obj.get("target_skeleton")),
        options=blocks[source],
    )


def _port(obj: dict[str, Any], key: str) -> int | None:
    if obj.get(key) is None:
        return None
    port = integer(obj, key, 0, "start")
    if not 1 <= port <= 65535:
        raise invalid(f"start.{key} must be a UDP port, 1 to 65535")
    return port


def _parse_end(obj: dict[str, Any]) -> End:
    check_keys(obj, frozenset(), "end")
    return End()


_PARSERS: dict[str, Callable[[dict[str, Any]], ClientMessage]] = {
    "start": _parse_start,
    "end": _parse_end,
    **clip.PARSERS,
    **speech.PARSERS,
    **pose.PARSERS,
}


def parse_client_message(obj: object) -> ClientMessage:
    if not isinstance(obj, dict):
        raise PeerError("malformed_message", f"a message must be an object, got {type(obj).__name__}")
    if not all(isinstance(key, str) for key in obj):  # msgpack maps may have bin keys
        raise invalid("field names must be strings")
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise invalid("message has no string 'type' field")
    parser = _PARSERS.get(kind)
    if parser is None:
        raise PeerError("unknown_message_type", f"unknown message type {kind!r}; expected one of {sorted(_PARSERS)}")
    return parser(obj)
