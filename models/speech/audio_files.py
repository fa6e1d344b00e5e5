"""Audio files as the user has them: one decoder (libsndfile, through soundfile) for every
command that reads speech from a file (`client --wav`, `generate`, `render --audio`).

libsndfile reads WAV (8/16/24/32-bit integer, 32/64-bit float), FLAC, OGG/Vorbis, Opus
and MP3; several channels are mixed to mono. What it cannot read is refused with one
line that names the formats it can (``AudioFileError``), never a decoder traceback.
Which sample rates a session may use is the protocol's business (protocol/messages.py):
the tools check that, not this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

READABLE_FORMATS = "WAV (8/16/24/32-bit, float), FLAC, OGG/Vorbis, Opus or MP3"


class AudioFileError(ValueError):
    """A file that is missing or that the decoder cannot read; the message is for the user."""


@dataclass(frozen=True)
class DecodedAudio:
    samples: NDArray[np.float32]  # mono, in [-1, 1]
    sample_rate_hz: int
    channels: int  # in the file, before mixing down
    format_name: str  # libsndfile's words, e.g. "FLAC", "WAV, PCM_24"

    def pcm_s16le(self) -> bytes:
        """The samples as the wire's audio: 16-bit little-endian PCM (rounded, clipped). The
        scale is libsndfile's (x 32768), so a 16-bit file's samples come back unchanged."""
        scaled = np.clip(np.round(self.samples.astype(np.float64) * 32768.0), -32768, 32767)
        return scaled.astype("<i2").tobytes()


def read_audio_file(path: Path) -> DecodedAudio:
    """Decode ``path`` to mono float32 at the file's own rate."""
    import soundfile

    path = Path(path)
    if not path.is_file():
        raise AudioFileError(f"no such audio file: {path}")
    try:
        with soundfile.SoundFile(str(path)) as reader:
            rate, channels = int(reader.samplerate), int(reader.channels)
            format_name = f"{reader.format}, {reader.subtype}"
            samples = reader.read(dtype="float32", always_2d=True)
    except (soundfile.LibsndfileError, RuntimeError, TypeError) as error:
        raise AudioFileError(f"{path}: cannot read it as audio ({error}); readable: {READABLE_FORMATS}") from None
    if samples.shape[0] == 0:
        raise AudioFileError(f"{path}: the file holds no audio samples")
    mono = samples.mean(axis=1) if channels > 1 else samples[:, 0]
    return DecodedAudio(np.ascontiguousarray(mono, dtype=np.float32), rate, channels, format_name)
