"""The cached, memory-mappable feature store that training reads.

Built from a corpus in the GENEA 2022 layout (``models/dataset/genea.py``) by
``gesturestream features CORPUS -o STORE``. Layout of STORE::

    meta.json               config, fingerprint of the corpus, motion layout, takes,
                            windows, vocabulary, normalisation statistics
    takes/<name>.motion.npy (F, 3 + 6 J') float32, 30 fps (see models/motion/features.py)
    takes/<name>.audio.npy  (2 F, n_mels + 3) float32, 60 Hz (models/speech/audio_features.py)
    takes/<name>.words.npy  (F,) int32 index into word_vectors.npy, -1 where no word
    word_vectors.npy        (V, 384) float32, the store's vocabulary (models/speech/word_vectors.py)

Every array opens with ``np.load(..., mmap_mode="r")``. Normalisation (documented in
meta.json): ``zscore`` (default) stores per-dimension mean and std of the training
takes; ``thesis`` is eq. 5.9, ``(x - mean) / (max - mean + 1e-8)`` on the 3 root
position numbers only, 6D left as it is. Windows are 10 s with a 5 s hop (thesis 5.1),
the last one shorter; the train/validation split is by take: the corpus's ``val``
split when there is one, else a seeded hash of the take name.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.dataset.genea import GeneaTake, TakeData, load_take, read_split
from gesturestream.models.motion.features import MotionLayout
from gesturestream.models.speech.audio_features import AudioFeatureConfig, extract_features
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import frame_span

log = logging.getLogger(__name__)

STORE_VERSION = 1
NORMALISATIONS = ("zscore", "thesis")


@dataclass(frozen=True)
class FeatureStoreConfig:
    audio: AudioFeatureConfig = field(default_factory=AudioFeatureConfig)
    fps: float = 30.0
    window_s: float = 10.0
    hop_s: float = 5.0
    validation_fraction: float = 0.1
    seed: int = 0
    normalisation: str = "zscore"
    splits: tuple[str, ...] = ("trn", "val")
    # Channel-augmented copies of each training take's audio (noise, level, band, room:
    # models/dataset/audio_augment.py), with the take's motion and words; 0: none.
    augment_copies: int = 0

    def __post_init__(self) -> None:
        if self.normalisation not in NORMALISATIONS:
            raise ValueError(f"normalisation must be one of {NORMALISATIONS}")
        if abs(self.audio.frame_rate_hz / self.fps - round(self.audio.frame_rate_hz / self.fps)) > 1e-9:
            raise ValueError("the audio frame rate must be a whole multiple of the motion frame rate")

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["splits"] = list(self.splits)
        return data


def gestures_path(take: GeneaTake) -> Path:
    """The demo corpus's lexical-gesture annotations (tools/corpus/build.py), if any."""
    return take.tsv_path.parent.parent / "gestures" / f"{take.name}.tsv"


def read_gestures(take: GeneaTake, fps: float) -> list[list[Any]] | None:
    """[[stroke frame, kind, trigger word], ...] or None where the corpus has none; a
    fourth entry, the trigger word's onset frame, where the file gives it."""
    path = gestures_path(take)
    if not path.exists():
        return None
    rows = [line.split("\t") for line in path.read_text().splitlines() if line.strip()]
    return [
        [round(float(r[0]) * fps), r[1], r[2] if len(r) > 2 else "", *([round(float(r[3]) * fps)] if len(r) > 3 else [])]
        for r in rows
    ]


def _fingerprint(takes: list[GeneaTake], config: FeatureStoreConfig) -> str:
    digest = hashlib.sha256(json.dumps(config.to_dict(), sort_keys=True).encode())
    digest.update(str(STORE_VERSION).encode())
    for take in takes:
        for path in (take.wav_path, take.tsv_path, take.bvh_path, gestures_path(take)):
            if path is not None and path.exists():
                stat = path.stat()
                digest.update(f"{path.name}:{stat.st_size}:{stat.st_mtime_ns}".encode())
        digest.update(f"{take.speaker}:{take.has_fingers}:{take.split}".encode())
    return digest.hexdigest()[:24]


def _is_validation(take: GeneaTake, config: FeatureStoreConfig, has_val_split: bool) -> bool:
    if has_val_split:
        return take.split == "val"
    value = int(hashlib.sha256(f"{config.seed}:{take.name}".encode()).hexdigest()[:8], 16) / 0xFFFFFFFF
    return value < config.validation_fraction


class _Running:
    """Per-dimension count, sum, sum of squares and max, accumulated in float64."""

    def __init__(self) -> None:
        self.count = 0
        self.total: NDArray[np.float64] | None = None
        self.squares: NDArray[np.float64] | None = None
        self.maximum: NDArray[np.float64] | None = None

    def add(self, values: NDArray[np.floating]) -> None:
        values = np.asarray(values, dtype=np.float64)
        if self.total is None:
            self.total = np.zeros(values.shape[1])
            self.squares = np.zeros(values.shape[1])
            self.maximum = np.full(values.shape[1], -np.inf)
        assert self.squares is not None and self.maximum is not None
        self.count += values.shape[0]
        self.total += values.sum(axis=0)
        self.squares += (values * values).sum(axis=0)
        self.maximum = np.maximum(self.maximum, values.max(axis=0))

    def result(self) -> dict[str, list[float]]:
        assert self.total is not None and self.squares is not None and self.maximum is not None
        mean = self.total / self.count
        std = np.sqrt(np.maximum(self.squares / self.count - mean * mean, 0.0))
        # A floor well above float32 rounding, so a (nearly) constant dimension stays ~0
        # instead of amplifying noise.
        return {"mean": mean.tolist(), "std": np.maximum(std, 1e-3).tolist(), "max": self.maximum.tolist()}


def build_feature_store(corpus: Path, out: Path, config: FeatureStoreConfig | None = None, force: bool = False) -> Path:
    """Build (or reuse, when the corpus and config are unchanged) the store at ``out``."""
    from tqdm import tqdm

    config = config or FeatureStoreConfig()
    corpus, out = Path(corpus), Path(out)
    splits = [s for s in config.splits if (corpus / s).is_dir()]
    if not splits:
        raise FileNotFoundError(f"{corpus}: none of the splits {list(config.splits)}")
    takes = [t for split in splits for t in read_split(corpus, split) if t.bvh_path is not None]
    if not takes:
        raise FileNotFoundError(f"{corpus}: no takes with motion")
    fingerprint = _fingerprint(takes, config)
    meta_path = out / "meta.json"
    if not force and meta_path.exists() and json.loads(meta_path.read_text()).get("fingerprint") == fingerprint:
        log.info("feature store %s is up to date", out)
        return out
    (out / "takes").mkdir(parents=True, exist_ok=True)
    loaded, layout = _load_takes(takes, config)
    builder = _StoreBuilder(out, config, layout, has_val_split="val" in splits)
    for data in tqdm(loaded, desc="computing features", unit="take"):
        builder.add(data)
    if not any(t["split"] == "train" for t in builder.take_entries):
        raise ValueError("every take fell into validation; add takes or lower validation_fraction")
    vectors = WordVectors.load()
    vocabulary = builder.vocabulary
    word_table = np.stack([vectors.vector(w) for w in vocabulary]) if vocabulary else np.zeros((0, vectors.dim))
    np.save(out / "word_vectors.npy", word_table.astype(np.float32))
    meta = {
        "version": STORE_VERSION,
        "fingerprint": fingerprint,
        "corpus": str(corpus),
        "config": config.to_dict(),
        "layout": layout.to_dict(),
        "motion_dim": layout.dim,
        "audio_dim": config.audio.feature_dim,
        "audio_frames_per_motion_frame": builder.audio_per_motion,
        "normalisation": config.normalisation,
        "motion_stats": builder.motion_stats.result(),
        "audio_stats": builder.audio_stats.result(),
        "vocabulary": list(vocabulary),
        "takes": builder.take_entries,
        "windows": builder.windows,
    }
    meta_path.write_text(json.dumps(meta))
    return out


def _load_takes(takes: list[GeneaTake], config: FeatureStoreConfig) -> tuple[list[TakeData], MotionLayout]:
    """Every take's audio and motion, checked for one frame rate and one skeleton, and
    the motion layout fitted to all of them."""
    from tqdm import tqdm

    loaded = []
    for take in tqdm(takes, desc="reading takes", unit="take"):
        data = load_take(take, config.audio.sample_rate_hz)
        assert data.motion is not None
        if abs(data.motion.fps - config.fps) > 1e-6:
            raise ValueError(f"{take.name}: motion at {data.motion.fps} fps, the store wants {config.fps}")
        loaded.append(data)
    skeleton = loaded[0].motion.skeleton  # type: ignore[union-attr]
    for data in loaded:
        assert data.motion is not None
        if not data.motion.skeleton.same_topology(skeleton):
            raise ValueError(f"{data.take.name}: skeleton differs from {loaded[0].take.name}")
    layout = MotionLayout.for_motions(
        skeleton,
        ((d.motion.local_translations(), d.motion.local_rotations()) for d in loaded if d.motion is not None),
    )
    return loaded, layout


class _StoreBuilder:
    """The per-take work of ``build_feature_store``: features and word ids written, the
    training statistics, the take entries (augmented copies too) and training windows."""

    def __init__(self, out: Path, config: FeatureStoreConfig, layout: MotionLayout, has_val_split: bool) -> None:
        self.out, self.config, self.layout, self.has_val_split = out, config, layout, has_val_split
        self.audio_per_motion = round(config.audio.frame_rate_hz / config.fps)
        self.vocabulary: dict[str, int] = {}
        self.motion_stats, self.audio_stats = _Running(), _Running()
        self.take_entries: list[dict[str, Any]] = []
        self.windows: list[list[int]] = []

    def add(self, data: TakeData) -> None:
        config, out = self.config, self.out
        assert data.motion is not None
        name = data.take.name
        motion = self.layout.encode(data.motion.local_translations(), data.motion.local_rotations())
        frame_count = motion.shape[0]
        # Audio frames are defined in time; keep exactly two per motion frame.
        audio = _fit(extract_features(data.audio, config.audio), frame_count * self.audio_per_motion)
        np.save(out / "takes" / f"{name}.motion.npy", motion)
        np.save(out / "takes" / f"{name}.audio.npy", audio)
        np.save(out / "takes" / f"{name}.words.npy", self._word_ids(data, frame_count))
        validation = _is_validation(data.take, config, self.has_val_split)
        if not validation:
            self.motion_stats.add(motion)
            self.audio_stats.add(audio)
        index = len(self.take_entries)
        self.take_entries.append(
            {
                "name": name,
                "speaker": data.take.speaker,
                "has_fingers": data.take.has_fingers,
                "split": "validation" if validation else "train",
                "frames": frame_count,
                "duration_s": frame_count / config.fps,
                "words": len(data.words),
            }
        )
        if (gestures := read_gestures(data.take, config.fps)) is not None:
            self.take_entries[-1]["gestures"] = gestures
        entries = [index]
        if not validation:
            for copy in range(1, config.augment_copies + 1):
                copy_name, copy_audio = _save_augmented_copy(out, name, data.audio, copy, config, frame_count)
                entries.append(len(self.take_entries))
                self.take_entries.append({**self.take_entries[index], "name": copy_name, "augmented_from": name})
                self.audio_stats.add(copy_audio)
                self.motion_stats.add(motion)
        for entry_index in entries:
            self._add_windows(entry_index, frame_count)

    def _word_ids(self, data: TakeData, frame_count: int) -> NDArray[np.int32]:
        """Per motion frame, the id of the word filling it (-1: none); new words join the
        vocabulary in order of appearance."""
        word_ids = np.full(frame_count, -1, dtype=np.int32)
        for word in data.words:
            word_id = self.vocabulary.setdefault(word.word.lower(), len(self.vocabulary))
            first, stop = frame_span(word.start_s, word.end_s, self.config.fps)
            word_ids[first : min(stop, frame_count)] = word_id
        return word_ids

    def _add_windows(self, entry_index: int, frame_count: int) -> None:
        window_frames, hop_frames = round(self.config.window_s * self.config.fps), round(self.config.hop_s * self.config.fps)
        for start in range(0, max(frame_count - window_frames, 0) + hop_frames, hop_frames):
            length = min(window_frames, frame_count - start)
            if length > 0:
                self.windows.append([entry_index, start, length])


def _save_augmented_copy(
    out: Path, name: str, samples: NDArray[np.floating], copy: int, config: FeatureStoreConfig, frames: int
) -> tuple[str, NDArray[np.float32]]:
    """Copy ``copy`` of take ``name``: augmented audio's features (saved, and returned
    with the copy's name); motion and words are the take's own (hard links: no second
    copy on disk)."""
    import os

    from gesturestream.models.dataset.audio_augment import augment_speech, augmentation_seed

    copy_name = f"{name}.aug{copy}"
    rate = config.audio.sample_rate_hz
    augmented = augment_speech(samples, rate, augmentation_seed(config.seed, name, copy))
    audio_per_motion = round(config.audio.frame_rate_hz / config.fps)
    audio = _fit(extract_features(augmented, config.audio), frames * audio_per_motion)
    np.save(out / "takes" / f"{copy_name}.audio.npy", audio)
    for kind in ("motion", "words"):
        target = out / "takes" / f"{copy_name}.{kind}.npy"
        target.unlink(missing_ok=True)
        os.link(out / "takes" / f"{name}.{kind}.npy", target)
    return copy_name, audio


def _fit(array: NDArray[np.float32], length: int) -> NDArray[np.float32]:
    """Trim, or repeat the last row, to ``length`` rows (they differ by at most one)."""
    if array.shape[0] >= length:
        return array[:length]
    padding = (
        np.repeat(array[-1:], length - array.shape[0], axis=0)
        if array.shape[0]
        else np.zeros((length, array.shape[1]), np.float32)
    )
    return np.concatenate([array, padding])


class FeatureStore:
    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)
        self.meta: dict[str, Any] = json.loads((self.directory / "meta.json").read_text())
        if self.meta.get("version") != STORE_VERSION:
            raise ValueError(f"{directory}: store version {self.meta.get('version')}, this code reads {STORE_VERSION}")
        self.layout = MotionLayout.from_dict(self.meta["layout"])
        self.word_vectors = np.load(self.directory / "word_vectors.npy", mmap_mode="r")
        stats = self.meta["motion_stats"]
        self._motion_mean = np.asarray(stats["mean"], dtype=np.float32)
        self._motion_std = np.asarray(stats["std"], dtype=np.float32)
        self._motion_max = np.asarray(stats["max"], dtype=np.float32)
        self._audio_mean = np.asarray(self.meta["audio_stats"]["mean"], dtype=np.float32)
        self._audio_std = np.asarray(self.meta["audio_stats"]["std"], dtype=np.float32)

    @property
    def takes(self) -> list[dict[str, Any]]:
        return list(self.meta["takes"])

    def windows(self, split: str) -> list[tuple[int, int, int]]:
        return [(t, s, n) for t, s, n in self.meta["windows"] if self.meta["takes"][t]["split"] == split]

    def _array(self, take: int, kind: str) -> NDArray[Any]:
        name = self.meta["takes"][take]["name"]
        return np.load(self.directory / "takes" / f"{name}.{kind}.npy", mmap_mode="r")

    def motion(self, take: int) -> NDArray[np.float32]:
        return self._array(take, "motion")

    def audio(self, take: int) -> NDArray[np.float32]:
        return self._array(take, "audio")

    def word_ids(self, take: int) -> NDArray[np.int32]:
        return self._array(take, "words")

    def normalise_motion(self, motion: NDArray[np.floating]) -> NDArray[np.float32]:
        motion = np.asarray(motion, dtype=np.float32)
        if self.meta["normalisation"] == "zscore":
            return (motion - self._motion_mean) / self._motion_std
        result = motion.copy()
        result[..., :3] = (motion[..., :3] - self._motion_mean[:3]) / (self._motion_max[:3] - self._motion_mean[:3] + 1e-8)
        return result

    def denormalise_motion(self, motion: NDArray[np.floating]) -> NDArray[np.float32]:
        motion = np.asarray(motion, dtype=np.float32)
        if self.meta["normalisation"] == "zscore":
            return motion * self._motion_std + self._motion_mean
        result = motion.copy()
        result[..., :3] = motion[..., :3] * (self._motion_max[:3] - self._motion_mean[:3] + 1e-8) + self._motion_mean[:3]
        return result

    def normalise_audio(self, audio: NDArray[np.floating]) -> NDArray[np.float32]:
        return (np.asarray(audio, dtype=np.float32) - self._audio_mean) / self._audio_std

    def word_features(self, word_ids: NDArray[np.int32]) -> NDArray[np.float32]:
        """(F,) ids -> (F, 384) vectors, zero where no word (the thesis's 0 vector)."""
        table = np.asarray(self.word_vectors, dtype=np.float32)
        out = np.zeros((len(word_ids), table.shape[1] if table.size else 384), dtype=np.float32)
        has_word = word_ids >= 0
        out[has_word] = table[word_ids[has_word]]
        return out

    def window(self, index: int, split: str = "train") -> dict[str, Any]:
        take, start, length = self.windows(split)[index]
        motion = self.motion(take)[start : start + length]
        per = self.meta["audio_frames_per_motion_frame"]
        audio = self.audio(take)[start * per : (start + length) * per]
        words = np.asarray(self.word_ids(take)[start : start + length])
        return {
            "motion": self.normalise_motion(motion),
            "audio": self.normalise_audio(audio),
            "words": self.word_features(words),
            "speaker": self.meta["takes"][take]["speaker"],
            "take": take,
            "start_frame": start,
        }
