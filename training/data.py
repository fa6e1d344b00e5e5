"""Training batches from a feature store (``models/dataset/feature_store.py``), held in memory.

A batch is random crops of ``frames`` motion frames from random takes of a split. Per
crop: encoder input (two stacked audio frames + the word vector per motion frame),
normalised motion, the speaker, and -- for the semantic discriminator -- the motion of
the same take 10 s away (thesis 5.2), or of another take when the take is too short.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.dataset.feature_store import FeatureStore

SHIFT_S = 10.0
IGNORED_KIND = -100  # torch's cross-entropy ignore_index: no gesture label for the crop
GESTURE_WINDOW_S = 1.5  # frames after a lexical gesture's cue that belong to it (the trigger check's window)


def word_onsets(word_ids: NDArray[np.int32]) -> NDArray[np.int64]:
    """Frames where a word starts (its id differs from the frame before)."""
    return np.flatnonzero((word_ids >= 0) & (np.concatenate([[-1], word_ids[:-1]]) != word_ids))


def gesture_onsets(gestures: list[list[Any]], word_ids: NDArray[np.int32]) -> dict[int, str]:
    """Word-onset frame -> kind of the lexical gesture the corpus placed on that word:
    the trigger word's onset where the annotation gives it (start-timed corpus), else
    the last onset before the stroke (tools/corpus/build.py)."""
    starts = word_onsets(word_ids)
    onsets: dict[int, str] = {}
    for stroke, kind, _, *cue in gestures:
        before = starts[starts <= (cue[0] if cue else stroke)]
        if before.size:
            onsets[int(before[-1])] = str(kind)
    return onsets


@dataclass
class Take:
    name: str
    speaker: int
    motion: NDArray[np.float32]  # (F, D) normalised
    audio: NDArray[np.float32]  # (F, 2 * audio_dim) normalised, two frames stacked
    word_ids: NDArray[np.int32]  # (F,)
    # (F,) 0 = no lexical gesture, k = the k-th of TrainingData.gesture_kinds (the
    # GESTURE_WINDOW_S after its cue); all 0 where the corpus has no annotations
    gesture_kind: NDArray[np.int64]


class TrainingData:
    def __init__(self, store: FeatureStore, split: str) -> None:
        self.store = store
        self.per = int(store.meta["audio_frames_per_motion_frame"])
        self.fps = float(store.meta["config"]["fps"])
        table = np.asarray(store.word_vectors, dtype=np.float32)
        self.word_table = np.concatenate([table.reshape(-1, 384), np.zeros((1, 384), np.float32)])  # row -1: no word
        # Every split sees the same kinds, numbered from 1 (0 = none).
        self.gesture_kinds = sorted({str(g[1]) for t in store.takes for g in t.get("gestures", [])})
        window = round(GESTURE_WINDOW_S * self.fps)
        self.takes: list[Take] = []
        for index, entry in enumerate(store.takes):
            if entry["split"] != split:
                continue
            frames = int(entry["frames"])
            audio = store.normalise_audio(store.audio(index)[: frames * self.per])
            word_ids = np.asarray(store.word_ids(index))
            kinds = np.zeros(frames, np.int64)
            for onset, kind in sorted(gesture_onsets(entry.get("gestures", []), word_ids).items()):
                kinds[onset : onset + window] = 1 + self.gesture_kinds.index(kind)
            self.takes.append(
                Take(
                    entry["name"],
                    int(entry["speaker"]),
                    store.normalise_motion(store.motion(index)),
                    audio.reshape(frames, -1),
                    word_ids,
                    kinds,
                )
            )
        if not self.takes:
            raise ValueError(f"the store has no {split} takes")

    @property
    def shortest_take_frames(self) -> int:
        return min(t.motion.shape[0] for t in self.takes)

    @property
    def total_frames(self) -> int:
        return sum(t.motion.shape[0] for t in self.takes)

    def features(self, take: Take, start: int, stop: int) -> NDArray[np.float32]:
        words = self.word_table[take.word_ids[start:stop]]
        return np.concatenate([take.audio[start:stop], words], axis=1)

    def sample(
        self, rng: np.random.Generator, batch: int, frames: int, word_dropout: float = 0.0
    ) -> dict[str, NDArray[np.generic]]:
        """``word_dropout``: the chance that a crop comes with no words at all (the word
        vectors zero, as when no ASR words arrive), so the audio path has to carry the
        motion; such a crop's lexical-gesture labels are ``IGNORED_KIND``."""
        frames = min(frames, self.shortest_take_frames)
        shift = round(SHIFT_S * self.fps)
        lengths = np.array([t.motion.shape[0] for t in self.takes], dtype=np.float64)
        chosen = rng.choice(len(self.takes), size=batch, p=lengths / lengths.sum())
        features, motion, shifted, speakers, kinds = [], [], [], [], []
        for index in chosen:
            take = self.takes[index]
            start = int(rng.integers(0, take.motion.shape[0] - frames + 1))
            features.append(self.features(take, start, start + frames))
            motion.append(take.motion[start : start + frames])
            kinds.append(take.gesture_kind[start : start + frames])
            speakers.append(take.speaker)
            options = [s for s in (start - shift, start + shift) if 0 <= s <= take.motion.shape[0] - frames]
            if options:
                other_take, other_start = take, options[int(rng.integers(len(options)))]
            else:
                other_take = self.takes[int(rng.integers(len(self.takes)))]
                other_start = int(rng.integers(0, other_take.motion.shape[0] - frames + 1))
            shifted.append(other_take.motion[other_start : other_start + frames])
        if word_dropout > 0:  # drawn after the crops: the same crops as without dropout
            audio_width = self.takes[0].audio.shape[1]
            for crop in np.flatnonzero(rng.random(batch) < word_dropout):
                features[crop] = features[crop].copy()
                features[crop][:, audio_width:] = 0.0
                kinds[crop] = np.full_like(kinds[crop], IGNORED_KIND)
        return {
            "features": np.stack(features),
            "motion": np.stack(motion),
            "shifted_motion": np.stack(shifted),
            "speaker": np.asarray(speakers, dtype=np.int64),
            "gesture_kind": np.stack(kinds),
        }
