"""Training batches from a feature store (``models/feature_store.py``), held in memory.

A batch is random crops of ``frames`` motion frames from random takes of a split. Per
crop: encoder input (two stacked audio frames + the word vector per motion frame),
normalised motion, the speaker, and -- for the semantic discriminator -- the motion of
the same take 10 s away (thesis 5.2), or of another take when the take is too short.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from models.feature_store import FeatureStore

SHIFT_S = 10.0


@dataclass
class Take:
    name: str
    speaker: int
    motion: NDArray[np.float32]  # (F, D) normalised
    audio: NDArray[np.float32]  # (F, 2 * audio_dim) normalised, two frames stacked
    word_ids: NDArray[np.int32]  # (F,)


class TrainingData:
    def __init__(self, store: FeatureStore, split: str) -> None:
        self.store = store
        self.per = int(store.meta["audio_frames_per_motion_frame"])
        self.fps = float(store.meta["config"]["fps"])
        table = np.asarray(store.word_vectors, dtype=np.float32)
        self.word_table = np.concatenate([table.reshape(-1, 384), np.zeros((1, 384), np.float32)])  # row -1: no word
        self.takes: list[Take] = []
        for index, entry in enumerate(store.takes):
            if entry["split"] != split:
                continue
            frames = int(entry["frames"])
            audio = store.normalise_audio(store.audio(index)[: frames * self.per])
            self.takes.append(
                Take(
                    entry["name"],
                    int(entry["speaker"]),
                    store.normalise_motion(store.motion(index)),
                    audio.reshape(frames, -1),
                    np.asarray(store.word_ids(index)),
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

    def sample(self, rng: np.random.Generator, batch: int, frames: int) -> dict[str, NDArray[np.generic]]:
        frames = min(frames, self.shortest_take_frames)
        shift = round(SHIFT_S * self.fps)
        lengths = np.array([t.motion.shape[0] for t in self.takes], dtype=np.float64)
        chosen = rng.choice(len(self.takes), size=batch, p=lengths / lengths.sum())
        features, motion, shifted, speakers = [], [], [], []
        for index in chosen:
            take = self.takes[index]
            start = int(rng.integers(0, take.motion.shape[0] - frames + 1))
            features.append(self.features(take, start, start + frames))
            motion.append(take.motion[start : start + frames])
            speakers.append(take.speaker)
            options = [s for s in (start - shift, start + shift) if 0 <= s <= take.motion.shape[0] - frames]
            if options:
                other_take, other_start = take, options[int(rng.integers(len(options)))]
            else:
                other_take = self.takes[int(rng.integers(len(self.takes)))]
                other_start = int(rng.integers(0, other_take.motion.shape[0] - frames + 1))
            shifted.append(other_take.motion[other_start : other_start + frames])
        return {
            "features": np.stack(features),
            "motion": np.stack(motion),
            "shifted_motion": np.stack(shifted),
            "speaker": np.asarray(speakers, dtype=np.int64),
        }
