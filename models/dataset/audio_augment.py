"""Speech audio as real channels make it: noise, level, band, rooms (for training only).

The demo corpus is synthetic speech with digital silence between utterances; real
microphones add a noise floor, rooms add reverberation, phones cut the band, people
speak louder and softer. ``augment_speech`` makes one such version of a take's audio
(the motion stays as it is: nothing here moves audio in time), reproducibly from a
seed. Built on ``audiomentations`` (the optional ``train`` extra); the reverberation is
a synthetic room (exponentially decaying noise, RT60 0.2-0.8 s), so no impulse-response
files are needed.
"""

from __future__ import annotations

import hashlib
import random
from typing import Any

import numpy as np
from numpy.typing import NDArray


def augmentation_seed(*parts: object) -> int:
    """A stable 32-bit seed from the parts (take name, copy number, store seed)."""
    return int.from_bytes(hashlib.sha256("|".join(map(str, parts)).encode()).digest()[:4], "little")


def _room(samples: NDArray[np.float32], rate: int, rng: np.random.Generator) -> NDArray[np.float32]:
    from scipy.signal import fftconvolve

    rt60_s = rng.uniform(0.2, 0.8)
    length = int(rt60_s * rate)
    t = np.arange(length) / rate
    tail = rng.standard_normal(length) * np.exp(-6.9 * t / rt60_s)  # -60 dB at rt60
    tail[0] = 1.0 / rng.uniform(0.3, 1.0)  # the direct sound, stronger when the speaker is near
    wet = fftconvolve(samples, tail)[: len(samples)]
    peak_in, peak_out = np.abs(samples).max(), np.abs(wet).max()
    return (wet * (peak_in / peak_out if peak_out > 0 else 1.0)).astype(np.float32)


def _pipeline() -> Any:
    from audiomentations import AddColorNoise, AddGaussianNoise, BandPassFilter, Compose, Gain

    return Compose(
        [
            Gain(min_gain_db=-12.0, max_gain_db=6.0, p=0.6),
            BandPassFilter(
                min_center_freq=900.0, max_center_freq=1600.0, min_bandwidth_fraction=1.2, max_bandwidth_fraction=1.9, p=0.2
            ),
            AddColorNoise(min_snr_db=5.0, max_snr_db=30.0, p=0.7),
            # A floor in the silences, always: real recordings are never digital zeros.
            AddGaussianNoise(min_amplitude=3e-4, max_amplitude=3e-3, p=1.0),
        ]
    )


def augment_speech(samples: NDArray[np.floating], rate: int, seed: int) -> NDArray[np.float32]:
    """One channel-augmented version of ``samples`` (mono, [-1, 1]), the same for a seed."""
    rng = np.random.default_rng(seed)
    audio = np.asarray(samples, dtype=np.float32)
    if rng.random() < 0.4:
        audio = _room(audio, rate, rng)
    # audiomentations draws from the random and numpy.random module states.
    random.seed(seed)
    np.random.seed(seed)
    augmented = _pipeline()(samples=audio, sample_rate=rate)
    return np.clip(augmented, -1.0, 1.0).astype(np.float32)
