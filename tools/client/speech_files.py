"""Speech and word-timing files for the commands (`client`, `generate`, `render --audio`):
one decoder for every audio format (models/speech/audio_files.py), one answer on sample rates for
live and offline use, and one-line errors (CommandError) for what cannot be used.

Sample rates: a session takes the protocol's rates (protocol/messages.SAMPLE_RATES_HZ,
8-48 kHz). A file at another rate in or above that range (11.025 kHz, 96 kHz) is
resampled here to the next rate the protocol takes (48 kHz at most), the same way for
`client` and `generate`, so a file gives the same motion live and offline; below 8 kHz
there is too little of the voice left and the file is refused.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from gesturestream.models.dataset.genea import CorpusError, read_words
from gesturestream.models.speech.audio_files import AudioFileError, DecodedAudio, read_audio_file
from gesturestream.models.speech.words import TimedWord
from gesturestream.protocol.messages import SAMPLE_RATES_HZ
from gesturestream.tools.errors import CommandError


def session_rate_for(file_rate_hz: int) -> int:
    """The rate a file at ``file_rate_hz`` is streamed and generated at."""
    if file_rate_hz in SAMPLE_RATES_HZ:
        return file_rate_hz
    if file_rate_hz < SAMPLE_RATES_HZ[0]:
        raise CommandError(
            f"{file_rate_hz} Hz is below the lowest rate the model takes ({SAMPLE_RATES_HZ[0]} Hz): record at 16 kHz or more"
        )
    higher = [rate for rate in SAMPLE_RATES_HZ if rate > file_rate_hz]
    return higher[0] if higher else SAMPLE_RATES_HZ[-1]


def read_speech_file(path: Path, quiet: bool = False) -> DecodedAudio:
    """A speech file, mono, at a rate a session takes (resampled with soxr if it was not)."""
    try:
        audio = read_audio_file(path)
    except AudioFileError as error:
        raise CommandError(str(error)) from None
    rate = session_rate_for(audio.sample_rate_hz)
    if rate == audio.sample_rate_hz:
        return audio
    import soxr

    resampled = soxr.resample(audio.samples, audio.sample_rate_hz, rate, quality="HQ").astype(np.float32)
    if not quiet:
        print(f"{path}: {audio.sample_rate_hz} Hz resampled to {rate} Hz (sessions take {_rates_text()})", file=sys.stderr)
    return replace(audio, samples=np.ascontiguousarray(resampled), sample_rate_hz=rate)


def read_word_file(path: Path) -> tuple[TimedWord, ...]:
    """GENEA word timings (``start<TAB>end<TAB>word``, seconds); a missing or malformed file is an error."""
    if not Path(path).is_file():
        raise CommandError(f"no such words file: {path} (word timings: start<TAB>end<TAB>word lines, in seconds)")
    try:
        return read_words(path)
    except CorpusError as error:
        raise CommandError(f"{error} (word timings: start<TAB>end<TAB>word lines, in seconds)") from None
    except UnicodeDecodeError:
        raise CommandError(f"{path}: not a UTF-8 text file (word timings: start<TAB>end<TAB>word lines)") from None


def _rates_text() -> str:
    return ", ".join(f"{rate / 1000:g}" for rate in SAMPLE_RATES_HZ) + " kHz"
