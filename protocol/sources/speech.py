"""Speech sessions: audio (binary, or ``audio`` messages), ASR ``words`` and ``style``
changes in; the start options of the speech pipeline."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.fields import (
    MAX_SESSION_TIME_S,
    as_integer,
    boolean,
    check_keys,
    choice,
    integer,
    invalid,
    number,
    string,
)

AUDIO_FORMATS = ("pcm_s16le", "f32le")
SAMPLE_RATES_HZ = (8000, 16000, 22050, 24000, 32000, 44100, 48000)
MAX_WORD_CHARS = 64
# An ASR revision or a TTS sentence holds tens of words; each costs the event loop ~6 us
# to check, so one message is held to a few milliseconds (a 20,000-word message took the
# loop 0.1 s, and a flood of 2,000-word ones stalled every session beside it).
MAX_WORDS_PER_MESSAGE = 500
MAX_GAIN = 3.0
MAX_WORDS_WAIT_S = 5.0
MAX_SPEAKER_ID = 1_000_000


@dataclass(frozen=True)
class SpeechOptions:
    speaker: int | None = None
    sample_rate_hz: int = 16000
    audio_format: str = "pcm_s16le"
    seed: int = 0  # the style sample; the same seed gives the same motion
    gain: float = 1.0  # motion amount, 0 .. MAX_GAIN
    words_wait_s: float | None = None  # how late words may arrive and still count (None: the server's)
    face: bool = True  # the face's ARKit curves on every frame (when the server has a face model)


OPTION_KEYS = frozenset(SpeechOptions.__dataclass_fields__)


@dataclass(frozen=True)
class Style:
    """Change speaker and/or gain mid-session (they glide, never pop)."""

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


def gain(obj: dict[str, Any], default: float, kind: str) -> float:
    return number(obj, "gain", default, kind, maximum=MAX_GAIN)


def speaker(obj: dict[str, Any], kind: str) -> int | None:
    if obj.get("speaker") is None:
        return None
    value = as_integer(obj["speaker"])
    if value is None or not 0 <= value <= MAX_SPEAKER_ID:
        raise invalid(f"{kind}.speaker must be an integer in [0, {MAX_SPEAKER_ID}] or null")
    return value


def parse_options(obj: dict[str, Any]) -> SpeechOptions:
    """The speech fields of a (flat) start object."""
    chosen_speaker = speaker(obj, "start")
    sample_rate_hz = integer(obj, "sample_rate_hz", SpeechOptions.sample_rate_hz, "start")
    if sample_rate_hz not in SAMPLE_RATES_HZ:
        raise PeerError("unsupported_sample_rate", f"sample_rate_hz={sample_rate_hz} is not one of {list(SAMPLE_RATES_HZ)}")
    seed = integer(obj, "seed", SpeechOptions.seed, "start")
    if not 0 <= seed < 2**63:
        raise invalid("start.seed must be a non-negative 64-bit integer")
    words_wait_s = None
    if obj.get("words_wait_s") is not None:
        words_wait_s = number(obj, "words_wait_s", None, "start", maximum=MAX_WORDS_WAIT_S)
    audio_format = choice(obj, "audio_format", SpeechOptions.audio_format, AUDIO_FORMATS, "start", "unsupported_audio_format")
    return SpeechOptions(
        speaker=chosen_speaker,
        sample_rate_hz=sample_rate_hz,
        audio_format=audio_format,
        seed=seed,
        gain=gain(obj, SpeechOptions.gain, "start"),
        words_wait_s=words_wait_s,
        face=boolean(obj, "face", SpeechOptions.face, "start"),
    )


def parse_style(obj: dict[str, Any]) -> Style:
    check_keys(obj, frozenset({"speaker", "gain"}), "style")
    if obj.get("speaker") is None and obj.get("gain") is None:
        raise invalid("style needs speaker and/or gain")
    new_gain = None if obj.get("gain") is None else gain(obj, 1.0, "style")
    return Style(speaker=speaker(obj, "style"), gain=new_gain)


def parse_words(obj: dict[str, Any]) -> Words:
    check_keys(obj, frozenset({"words"}), "words")
    items = obj.get("words")
    if not isinstance(items, list):
        raise invalid("words.words must be a list")
    if len(items) > MAX_WORDS_PER_MESSAGE:
        raise invalid(f"{len(items)} words in one message; at most {MAX_WORDS_PER_MESSAGE}: send them in several")
    words = []
    for index, item in enumerate(items):
        kind = f"words.words[{index}]"
        if not isinstance(item, dict):
            raise invalid(f"{kind} must be an object")
        check_keys(item, frozenset({"word", "start_s", "end_s"}), kind)
        word = string(item, "word", None, kind, MAX_WORD_CHARS)
        start_s = number(item, "start_s", None, kind, maximum=MAX_SESSION_TIME_S)
        end_s = number(item, "end_s", None, kind, maximum=MAX_SESSION_TIME_S)
        if end_s < start_s:
            raise invalid(f"{kind}: end_s {end_s} is before start_s {start_s}")
        words.append(Word(word, start_s, end_s))
    return Words(tuple(words))


def parse_audio(obj: dict[str, Any]) -> Audio:
    check_keys(obj, frozenset({"data"}), "audio")
    data = obj.get("data")
    if not isinstance(data, bytes):
        raise invalid("audio.data must be binary (msgpack bin)")
    return Audio(data)


PARSERS: dict[str, Callable[[dict[str, Any]], Audio | Words | Style]] = {
    "audio": parse_audio,
    "words": parse_words,
    "style": parse_style,
}
BINARY = Audio
