"""Wire messages as frozen dataclasses, and their validation.

Client messages are parsed from already-decoded objects (``dict``) by
``parse_client_message``; server messages turn into plain objects with ``to_wire``.
Every problem with a client message is a ``PeerError``; nothing else escapes.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import msgpack

from gesturestream.protocol.errors import PeerError

PROTOCOL_VERSION = 1
AUDIO_FORMATS = ("pcm_s16le", "f32le")
SAMPLE_RATES_HZ = (8000, 16000, 22050, 24000, 32000, 44100, 48000)
FRAME_FORMATS = ("livelink", "livelink-euler", "arrays")
ENCODINGS = ("json", "msgpack")
PACINGS = ("realtime", "asap")
ROTATION_ORDERS = ("xyzw", "wxyz")
COORDINATES = ("authored", "unreal", "unity")
MAX_SUBJECT_CHARS = 64
MAX_WORD_CHARS = 64
MAX_GAIN = 3.0
MAX_WORDS_WAIT_S = 5.0
MAX_BLEND_S = 10.0
MAX_SPEAKER_ID = 1_000_000
# Session times (duration_s, at_s, word times) are bounded so that frame arithmetic on
# them stays finite: a week of session time is far beyond any real session.
MAX_SESSION_TIME_S = 7 * 24 * 3600.0


# ------------------------------------------------------------------ client messages


@dataclass(frozen=True)
class Start:
    version: int = PROTOCOL_VERSION
    subject: str | None = None  # None: the server names it (gesturestream-<n>, in ready)
    source: str = "clip"
    speaker: int | None = None
    sample_rate_hz: int = 16000
    audio_format: str = "pcm_s16le"
    format: str = "livelink"
    encoding: str = "json"
    pacing: str = "realtime"
    rotation_order: str = "xyzw"
    coordinates: str = "authored"
    duration_s: float | None = None
    token: str | None = field(default=None, repr=False)  # a secret: never in a log line
    seed: int = 0  # speech: the style sample; the same seed gives the same motion
    gain: float = 1.0  # speech: motion amount, 0 .. MAX_GAIN
    words_wait_s: float | None = None  # speech: how late words may arrive and still count
    vmc_port: int | None = None  # this session also as VMC bundles to the client's own host, this port
    livelinkface_port: int | None = None  # this session's face also as Live Link Face packets to the client's host
    face_subject: str | None = None  # a Live Link Face phone subject whose face this session's frames carry
    face: bool = True  # speech: the face's ARKit curves on every frame (when the server has a face model)
    filter_min_cutoff_hz: float = 1.0  # pose: the 1-euro filter's cutoff at rest (lower: smoother, more lag)
    filter_beta: float = 0.7  # pose: how fast its cutoff rises with speed (higher: less lag in fast motion)


@dataclass(frozen=True)
class Style:
    """Speech sessions: change speaker and/or gain mid-session (they glide, never pop)."""

    speaker: int | None = None
    gain: float | None = None


@dataclass(frozen=True)
class Audio:
    data: bytes


@dataclass(frozen=True)
class Word:
    word: str
    start_s: float
    end_s: float


@dataclass(frozen=True)
class Words:
    words: tuple[Word, ...]


@dataclass(frozen=True)
class Play:
    clip: str
    loop: bool = False
    blend_s: float = 0.3
    at_s: float | None = None  # session time to start at; None: now


@dataclass(frozen=True)
class End:
    pass


LANDMARK_COUNT = 33  # MediaPipe's pose landmarks, in its order (models/pose_retarget.LANDMARKS)
MAX_LANDMARK_M = 10.0  # world landmarks are metres from the hips: a body fits well inside
MAX_ROOT_M = 100.0  # how far a tracked body may walk from where it started


@dataclass(frozen=True)
class Landmarks:
    """Pose sessions: one video frame's body landmarks, MediaPipe's 33 world landmarks
    (metres, origin between the hips, x to the image's right, y down, z away from the
    camera), each one's visibility 0..1, and the frame's capture time."""

    time_s: float
    points: tuple[tuple[float, float, float], ...]
    visibility: tuple[float, ...]
    root_m: tuple[float, float, float] | None = None  # the body's move since tracking began, same axes


ClientMessage = Start | Audio | Words | Play | Style | End | Landmarks


@dataclass(frozen=True)
class SourceInputs:
    """What a session of one source takes while streaming, declared so the state machine
    (protocol/session.py) routes and refuses by it: its message types, and the type a raw
    binary payload is (None: the source takes none)."""

    messages: tuple[type, ...]
    binary: type | None


# The session sources, by the name ``start.source`` gives. A new source is one entry
# here (plus its message types above), one module under server/sources/ and one line
# in its default_sources.
SOURCE_INPUTS: dict[str, SourceInputs] = {
    "clip": SourceInputs(messages=(Play,), binary=None),
    "speech": SourceInputs(messages=(Audio, Words, Style), binary=Audio),
    "pose": SourceInputs(messages=(Landmarks,), binary=None),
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


def _invalid(message: str) -> PeerError:
    return PeerError("invalid_message", message)


def _check_keys(obj: dict[str, Any], allowed: frozenset[str], kind: str) -> None:
    if not all(isinstance(key, str) for key in obj):  # msgpack maps may have bin keys
        raise _invalid(f"{kind}: field names must be strings")
    unknown = sorted(set(obj) - allowed - {"type"})
    if unknown:
        raise _invalid(f"{kind}: unknown field(s) {unknown}")


def _string(obj: dict[str, Any], key: str, default: str | None, kind: str, max_chars: int = 256) -> str:
    value = obj.get(key, default)
    if not isinstance(value, str):
        raise _invalid(f"{kind}.{key} must be a string")
    if not value or len(value) > max_chars:
        raise _invalid(f"{kind}.{key} must have 1 to {max_chars} characters")
    return value


def _choice(obj: dict[str, Any], key: str, default: str, choices: tuple[str, ...], kind: str, code: str) -> str:
    value = obj.get(key, default)
    if not isinstance(value, str):
        raise _invalid(f"{kind}.{key} must be a string")
    if value not in choices:
        raise PeerError(code, f"{kind}.{key}={value!r} is not one of {list(choices)}")
    return value


def _number(
    obj: dict[str, Any], key: str, default: float | None, kind: str, minimum: float = 0.0, maximum: float = math.inf
) -> float:
    value = obj.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _invalid(f"{kind}.{key} must be a number")
    try:
        number = float(value)  # a 400-digit JSON integer does not fit a float
    except OverflowError:
        number = math.inf
    if not math.isfinite(number) or number < minimum or number > maximum:
        bounds = f">= {minimum}" if maximum == math.inf else f"within [{minimum}, {maximum}]"
        raise _invalid(f"{kind}.{key} must be finite and {bounds}")
    return number


def _as_integer(value: object) -> int | None:
    """JSON has one number type: 16000.0 is the integer 16000, as JSON Schema says too."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    return None


def _integer(obj: dict[str, Any], key: str, default: int | None, kind: str) -> int:
    value = _as_integer(obj.get(key, default))
    if value is None:
        raise _invalid(f"{kind}.{key} must be an integer")
    return value


def _bool(obj: dict[str, Any], key: str, default: bool, kind: str) -> bool:
    value = obj.get(key, default)
    if not isinstance(value, bool):
        raise _invalid(f"{kind}.{key} must be true or false")
    return value


_START_KEYS = frozenset(Start.__dataclass_fields__)


def _parse_start(obj: dict[str, Any]) -> Start:
    _check_keys(obj, _START_KEYS, "start")
    if "version" not in obj:
        raise _invalid("start.version is required")
    version = _integer(obj, "version", None, "start")
    if version != PROTOCOL_VERSION:
        raise PeerError(
            "unsupported_version", f"protocol version {version} is not supported; this server speaks {PROTOCOL_VERSION}"
        )
    subject = None
    if obj.get("subject") is not None:
        subject = _string(obj, "subject", None, "start", MAX_SUBJECT_CHARS)
        if not subject.isascii() or not subject.isprintable():
            raise _invalid("start.subject must be printable ASCII (LiveLink reads names as ASCII)")
    speaker = _speaker(obj, "start")
    sample_rate_hz = _integer(obj, "sample_rate_hz", Start.sample_rate_hz, "start")
    if sample_rate_hz not in SAMPLE_RATES_HZ:
        raise PeerError("unsupported_sample_rate", f"sample_rate_hz={sample_rate_hz} is not one of {list(SAMPLE_RATES_HZ)}")
    duration_s = obj.get("duration_s")
    if duration_s is not None:
        duration_s = _number(obj, "duration_s", None, "start", maximum=MAX_SESSION_TIME_S)
    token = obj.get("token")
    if token is not None and not isinstance(token, str):
        raise _invalid("start.token must be a string")
    seed = _integer(obj, "seed", Start.seed, "start")
    if not 0 <= seed < 2**63:
        raise _invalid("start.seed must be a non-negative 64-bit integer")
    gain = _gain(obj, Start.gain, "start")
    words_wait_s = None
    if obj.get("words_wait_s") is not None:
        words_wait_s = _number(obj, "words_wait_s", None, "start", maximum=MAX_WORDS_WAIT_S)
    filter_min_cutoff_hz = _number(obj, "filter_min_cutoff_hz", Start.filter_min_cutoff_hz, "start", maximum=30.0)
    if filter_min_cutoff_hz <= 0:
        raise _invalid("start.filter_min_cutoff_hz must be above 0")
    filter_beta = _number(obj, "filter_beta", Start.filter_beta, "start", maximum=100.0)
    vmc_port = None
    if obj.get("vmc_port") is not None:
        vmc_port = _integer(obj, "vmc_port", 0, "start")
        if not 1 <= vmc_port <= 65535:
            raise _invalid("start.vmc_port must be a UDP port, 1 to 65535")
    face_subject = None
    if obj.get("face_subject") is not None:
        face_subject = _string(obj, "face_subject", None, "start", MAX_SUBJECT_CHARS)
    livelinkface_port = None
    if obj.get("livelinkface_port") is not None:
        livelinkface_port = _integer(obj, "livelinkface_port", 0, "start")
        if not 1 <= livelinkface_port <= 65535:
            raise _invalid("start.livelinkface_port must be a UDP port, 1 to 65535")
    opt = "unsupported_option"
    return Start(
        face_subject=face_subject,
        livelinkface_port=livelinkface_port,
        face=_bool(obj, "face", Start.face, "start"),
        version=version,
        subject=subject,
        source=_choice(obj, "source", Start.source, tuple(SOURCE_INPUTS), "start", opt),  # registered now
        speaker=speaker,
        sample_rate_hz=sample_rate_hz,
        audio_format=_choice(obj, "audio_format", Start.audio_format, AUDIO_FORMATS, "start", "unsupported_audio_format"),
        format=_choice(obj, "format", Start.format, FRAME_FORMATS, "start", opt),
        encoding=_choice(obj, "encoding", Start.encoding, ENCODINGS, "start", opt),
        pacing=_choice(obj, "pacing", Start.pacing, PACINGS, "start", opt),
        rotation_order=_choice(obj, "rotation_order", Start.rotation_order, ROTATION_ORDERS, "start", opt),
        coordinates=_choice(obj, "coordinates", Start.coordinates, COORDINATES, "start", opt),
        duration_s=duration_s,
        token=token,
        seed=seed,
        gain=gain,
        words_wait_s=words_wait_s,
        vmc_port=vmc_port,
        filter_min_cutoff_hz=filter_min_cutoff_hz,
        filter_beta=filter_beta,
    )


def _gain(obj: dict[str, Any], default: float, kind: str) -> float:
    return _number(obj, "gain", default, kind, maximum=MAX_GAIN)


def _speaker(obj: dict[str, Any], kind: str) -> int | None:
    if obj.get("speaker") is None:
        return None
    speaker = _as_integer(obj["speaker"])
    if speaker is None or not 0 <= speaker <= MAX_SPEAKER_ID:
        raise _invalid(f"{kind}.speaker must be an integer in [0, {MAX_SPEAKER_ID}] or null")
    return speaker


def _parse_style(obj: dict[str, Any]) -> Style:
    _check_keys(obj, frozenset({"speaker", "gain"}), "style")
    if obj.get("speaker") is None and obj.get("gain") is None:
        raise _invalid("style needs speaker and/or gain")
    gain = None if obj.get("gain") is None else _gain(obj, 1.0, "style")
    return Style(speaker=_speaker(obj, "style"), gain=gain)


def _parse_words(obj: dict[str, Any]) -> Words:
    _check_keys(obj, frozenset({"words"}), "words")
    items = obj.get("words")
    if not isinstance(items, list):
        raise _invalid("words.words must be a list")
    words = []
    for index, item in enumerate(items):
        kind = f"words.words[{index}]"
        if not isinstance(item, dict):
            raise _invalid(f"{kind} must be an object")
        _check_keys(item, frozenset({"word", "start_s", "end_s"}), kind)
        word = _string(item, "word", None, kind, MAX_WORD_CHARS)
        start_s = _number(item, "start_s", None, kind, maximum=MAX_SESSION_TIME_S)
        end_s = _number(item, "end_s", None, kind, maximum=MAX_SESSION_TIME_S)
        if end_s < start_s:
            raise _invalid(f"{kind}: end_s {end_s} is before start_s {start_s}")
        words.append(Word(word, start_s, end_s))
    return Words(tuple(words))


def _parse_landmarks(obj: dict[str, Any]) -> Landmarks:
    _check_keys(obj, frozenset({"time_s", "points", "visibility", "root_m"}), "landmarks")
    time_s = _number(obj, "time_s", None, "landmarks", maximum=MAX_SESSION_TIME_S)
    points = obj.get("points")
    if not isinstance(points, list) or len(points) != LANDMARK_COUNT:
        raise _invalid(f"landmarks.points must be a list of {LANDMARK_COUNT} [x, y, z] points")
    parsed = []
    for index, point in enumerate(points):
        if not isinstance(point, list) or len(point) != 3:
            raise _invalid(f"landmarks.points[{index}] must be [x, y, z]")
        parsed.append(tuple(_coordinate(value, f"landmarks.points[{index}]") for value in point))
    visibility = obj.get("visibility", [1.0] * LANDMARK_COUNT)
    if not isinstance(visibility, list) or len(visibility) != LANDMARK_COUNT:
        raise _invalid(f"landmarks.visibility must be a list of {LANDMARK_COUNT} numbers")
    seen = tuple(_number({"v": v}, "v", None, f"landmarks.visibility[{i}]", maximum=1.0) for i, v in enumerate(visibility))
    root_m = obj.get("root_m")
    if root_m is not None:
        if not isinstance(root_m, list) or len(root_m) != 3:
            raise _invalid("landmarks.root_m must be [x, y, z] metres")
        root_m = tuple(_coordinate(value, "landmarks.root_m", MAX_ROOT_M) for value in root_m)
    return Landmarks(time_s=time_s, points=tuple(parsed), visibility=seen, root_m=root_m)  # type: ignore[arg-type]


def _coordinate(value: object, kind: str, bound: float = MAX_LANDMARK_M) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _invalid(f"{kind} must hold numbers")
    try:
        number = float(value)
    except OverflowError:
        number = math.inf
    if not math.isfinite(number) or abs(number) > bound:
        raise _invalid(f"{kind}: coordinates must be finite metres within +-{bound}")
    return number


def _parse_play(obj: dict[str, Any]) -> Play:
    _check_keys(obj, frozenset({"clip", "loop", "blend_s", "at_s"}), "play")
    blend_s = _number(obj, "blend_s", Play.blend_s, "play", maximum=MAX_BLEND_S)
    at_s = None if obj.get("at_s") is None else _number(obj, "at_s", None, "play", maximum=MAX_SESSION_TIME_S)
    return Play(clip=_string(obj, "clip", None, "play"), loop=_bool(obj, "loop", False, "play"), blend_s=blend_s, at_s=at_s)


def _parse_audio(obj: dict[str, Any]) -> Audio:
    _check_keys(obj, frozenset({"data"}), "audio")
    data = obj.get("data")
    if not isinstance(data, bytes):
        raise _invalid("audio.data must be binary (msgpack bin)")
    return Audio(data)


def _parse_end(obj: dict[str, Any]) -> End:
    _check_keys(obj, frozenset(), "end")
    return End()


_PARSERS: dict[str, Callable[[dict[str, Any]], ClientMessage]] = {
    "start": _parse_start,
    "words": _parse_words,
    "play": _parse_play,
    "style": _parse_style,
    "audio": _parse_audio,
    "end": _parse_end,
    "landmarks": _parse_landmarks,
}


def parse_client_message(obj: object) -> ClientMessage:
    if not isinstance(obj, dict):
        raise PeerError("malformed_message", f"a message must be an object, got {type(obj).__name__}")
    if not all(isinstance(key, str) for key in obj):  # msgpack maps may have bin keys
        raise _invalid("field names must be strings")
    kind = obj.get("type")
    if not isinstance(kind, str):
        raise _invalid("message has no string 'type' field")
    parser = _PARSERS.get(kind)
    if parser is None:
        raise PeerError("unknown_message_type", f"unknown message type {kind!r}; expected one of {sorted(_PARSERS)}")
    return parser(obj)
