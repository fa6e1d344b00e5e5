"""Reader for the GENEA Challenge 2022 layout (Talking With Hands 16.2M), per split:

    <root>/<split>/wav/<name>.wav      speech (stereo is mixed to mono)
    <root>/<split>/tsv/<name>.tsv      start<TAB>end<TAB>word(s), seconds
    <root>/<split>/bvh/<name>.bvh      30 fps motion (absent in the test split)
    <root>/<split>/<split>_metadata.csv   name, fingers flag, speaker id

The CSV may start with a header line; the fingers flag may be ``fingers_incl`` /
``fingers_excl``, ``true`` / ``false`` or ``1`` / ``0``. A TSV line with several words
(GENEA annotations sometimes hold a phrase) is split into words sharing its interval
evenly. Each take is trimmed to min(audio, motion) duration (thesis eq. 5.8).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.bvh import BvhMotion, read_bvh
from gesturestream.models.speech.words import TimedWord


class CorpusError(ValueError):
    pass


@dataclass(frozen=True)
class GeneaTake:
    name: str
    split: str
    speaker: int
    has_fingers: bool
    wav_path: Path
    tsv_path: Path
    bvh_path: Path | None


@dataclass(frozen=True)
class TakeData:
    take: GeneaTake
    audio: NDArray[np.float32]  # mono, at the requested rate, trimmed
    sample_rate_hz: int
    words: tuple[TimedWord, ...]
    motion: BvhMotion | None  # trimmed to the same duration
    duration_s: float


def _fingers(flag: str) -> bool:
    flag = flag.strip().lower()
    if "incl" in flag or flag in ("1", "true", "yes"):
        return True
    if "excl" in flag or flag in ("0", "false", "no"):
        return False
    raise CorpusError(f"unknown fingers flag {flag!r}")


def read_split(root: Path, split: str) -> list[GeneaTake]:
    directory = Path(root) / split
    candidates = [directory / f"{split}_metadata.csv", directory / "metadata.csv"]
    metadata = next((p for p in candidates if p.exists()), None)
    if metadata is None:
        raise CorpusError(f"{directory}: no {split}_metadata.csv")
    takes = []
    with open(metadata, newline="", encoding="utf-8") as handle:
        for number, row in enumerate(csv.reader(handle), start=1):
            if not row or not row[0].strip():
                continue
            if len(row) < 3:
                raise CorpusError(f"{metadata}:{number}: expected name, fingers flag, speaker id")
            name, flag, speaker = row[0].strip(), row[1], row[2].strip()
            if number == 1 and not speaker.lstrip("-").isdigit():
                continue  # a header line
            bvh_path = directory / "bvh" / f"{name}.bvh"
            takes.append(
                GeneaTake(
                    name=name,
                    split=split,
                    speaker=int(speaker),
                    has_fingers=_fingers(flag),
                    wav_path=directory / "wav" / f"{name}.wav",
                    tsv_path=directory / "tsv" / f"{name}.tsv",
                    bvh_path=bvh_path if bvh_path.exists() else None,
                )
            )
    for take in takes:
        if not take.wav_path.exists():
            raise CorpusError(f"{take.wav_path}: missing")
    return takes


def read_words(path: Path) -> tuple[TimedWord, ...]:
    words: list[TimedWord] = []
    if not Path(path).exists():
        return ()
    for number, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip():
            continue
        parts = line.split("\t")
        if len(parts) < 3:
            raise CorpusError(f"{path}:{number}: expected start<TAB>end<TAB>word")
        try:
            start_s, end_s = float(parts[0]), float(parts[1])
        except ValueError:
            raise CorpusError(f"{path}:{number}: bad time") from None
        tokens = parts[2].split()
        if not tokens or end_s < start_s:
            continue
        # Shared evenly; the outer bounds stay exactly as written.
        bounds = [start_s + (end_s - start_s) * i / len(tokens) for i in range(len(tokens))] + [end_s]
        for index, token in enumerate(tokens):
            words.append(TimedWord(bounds[index], bounds[index + 1], token))
    return tuple(sorted(words))


def read_audio(path: Path, sample_rate_hz: int) -> NDArray[np.float32]:
    from gesturestream.models.speech.audio_features import import_librosa

    librosa = import_librosa("core.audio")
    samples, _ = librosa.load(str(path), sr=sample_rate_hz, mono=True, res_type="soxr_hq")
    return np.asarray(samples, dtype=np.float32)


def load_take(take: GeneaTake, sample_rate_hz: int) -> TakeData:
    audio = read_audio(take.wav_path, sample_rate_hz)
    duration_s = audio.size / sample_rate_hz
    motion = None
    if take.bvh_path is not None:
        motion = read_bvh(take.bvh_path)
        motion_frames = int(np.floor(min(motion.frame_count, duration_s * motion.fps + 1e-9)))
        duration_s = min(duration_s, motion_frames / motion.fps)
        motion = BvhMotion(motion.skeleton, motion.frame_time_s, motion.channel_values[:motion_frames])
    audio = audio[: round(duration_s * sample_rate_hz)]
    words = tuple(w for w in read_words(take.tsv_path) if w.start_s < duration_s)
    return TakeData(take, audio, sample_rate_hz, words, motion, duration_s)
