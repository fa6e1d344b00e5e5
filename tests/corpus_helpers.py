"""Tiny corpora in the GENEA 2022 layout, written by the tests themselves: real Bandai
Namco clips or random motion on the GENEA skeleton, with synthetic speech-like audio."""

from __future__ import annotations

import wave
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from gesturestream.models.motion import rotations as rot
from gesturestream.models.motion.bvh import BvhMotion, read_bvh, write_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from tests.conftest import GENEA_SKELETON


def speechlike(seconds: float, sample_rate_hz: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * sample_rate_hz)) / sample_rate_hz
    f0 = 110 + 30 * seed + 40 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sample_rate_hz
    voiced = sum(np.sin(h * phase) / h for h in range(1, 6))
    envelope = (np.sin(2 * np.pi * 1.1 * t + seed) > -0.3).astype(float)
    return (0.3 * voiced * envelope + 0.01 * rng.normal(size=t.size)).astype(np.float32)


def write_wav(path: Path, samples: np.ndarray, sample_rate_hz: int, channels: int = 1) -> None:
    data = np.clip(samples, -1, 1)
    if channels == 2:
        data = np.stack([data, 0.5 * data], axis=1).ravel()
    with wave.open(str(path), "wb") as writer:
        writer.setnchannels(channels)
        writer.setsampwidth(2)
        writer.setframerate(sample_rate_hz)
        writer.writeframes((data * 32767).astype("<i2").tobytes())


def genea_random_motion(seconds: float, seed: int) -> BvhMotion:
    """Smooth random motion on the GENEA skeleton; position channels equal the offsets
    (as in the real data), body_world stays put, b_root moves."""
    skeleton = read_bvh(GENEA_SKELETON).skeleton
    frame_count = int(seconds * 30)
    rng = np.random.default_rng(seed)
    keys = Rotation.random(4 * skeleton.joint_count, random_state=rng).as_quat().reshape(4, skeleton.joint_count, 4)
    identity = rot.quat_identity((skeleton.joint_count,))
    keys = np.stack([rot.slerp(identity, k, np.full(skeleton.joint_count, 0.25)) for k in keys])
    t = np.linspace(0, 3, frame_count)
    segment = np.minimum(t.astype(int), 2)
    rotations = np.stack(
        [rot.slerp(keys[s], keys[s + 1], np.full(skeleton.joint_count, f - s)) for s, f in zip(segment, t, strict=True)]
    )
    rotations[:, 0] = [0.0, 0.0, 0.0, 1.0]
    translations = np.broadcast_to(skeleton.offsets, (frame_count, skeleton.joint_count, 3)).copy()
    translations[:, 1] += np.stack([10 * np.sin(t), np.zeros_like(t), 5 * np.cos(t)], axis=1)
    return BvhMotion.from_transforms(skeleton, 1 / 30, translations, rotations)


TAKE_WORDS = [
    [(0.20, 0.50, "hello"), (0.55, 0.90, "there"), (1.20, 1.80, "thank you")],
    [(0.10, 0.40, "this"), (0.45, 0.80, "way"), (2.00, 2.30, "bye")],
]


def make_corpus(root: Path, skeleton: str, with_val_split: bool = True, long_take_s: float | None = None) -> Path:
    """Two speakers; ``trn`` (3 takes) and optionally ``val`` (1 take)."""
    plan = (
        {"trn": [("a", 0), ("b", 1), ("c", 0)], "val": [("d", 1)]}
        if with_val_split
        else {"trn": [("a", 0), ("b", 1), ("c", 0), ("d", 1)]}
    )
    clips = ["bye", "guide", "bow", "call"]
    seed = 0
    for split, takes in plan.items():
        directory = root / split
        for sub in ("wav", "tsv", "bvh"):
            (directory / sub).mkdir(parents=True, exist_ok=True)
        rows = ["name,fingers,speaker_id"]
        for name, speaker in takes:
            take = f"{split}_{name}"
            if skeleton == "bandai":
                motion = read_bvh(BUNDLED_CLIP_DIR / f"{clips[seed % 4]}.bvh")
            else:
                motion = genea_random_motion(long_take_s if (long_take_s and seed == 0) else 3.0, seed)
            write_bvh(directory / "bvh" / f"{take}.bvh", motion)
            seconds = motion.frame_count / 30 + 0.7  # audio runs longer: the take is trimmed
            rate = 22050 if seed == 1 else 16000  # resampled to 16 kHz on reading
            write_wav(directory / "wav" / f"{take}.wav", speechlike(seconds, rate, seed), rate, channels=2 if seed == 2 else 1)
            words = TAKE_WORDS[seed % 2]
            (directory / "tsv" / f"{take}.tsv").write_text("".join(f"{s}\t{e}\t{w}\n" for s, e, w in words))
            rows.append(f"{take},{'fingers_incl' if seed % 2 else 'fingers_excl'},{speaker}")
            seed += 1
        (directory / f"{split}_metadata.csv").write_text("\n".join(rows) + "\n")
    return root
