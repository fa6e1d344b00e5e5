"""Objective motion metrics (thesis 5.6), numpy only. Motion here is joint positions
``(F, J, 3)`` in the skeleton's units (cm for Bandai, GENEA) and local rotations as
axis-angle ``(F, J, 3)`` radians, at ``fps``."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]


def l1(a: Array, b: Array) -> float:
    """Eq. 5.10, as a mean over frames, joints and axes."""
    n = min(len(a), len(b))
    return float(np.abs(a[:n] - b[:n]).mean())


def l2(a: Array, b: Array) -> float:
    """Eq. 5.11: the mean Euclidean distance per joint and frame."""
    n = min(len(a), len(b))
    return float(np.linalg.norm(a[:n] - b[:n], axis=-1).mean())


def derivative_magnitude(positions: Array, fps: float, order: int) -> float:
    """Mean |d^order x / dt^order| over joints and frames: order 2 = acceleration, 3 = jerk."""
    derivative = np.diff(positions, n=order, axis=0) * fps**order
    return float(np.linalg.norm(derivative, axis=-1).mean()) if len(derivative) else 0.0


def window_features(positions: Array, sixd: Array, fps: float, window_s: float = 2.0, hop_s: float = 1.0) -> Array:
    """Per window: mean pose (6D), mean joint speed and mean joint acceleration per joint --
    the motion features FGD compares (velocity and acceleration as in the thesis's 5.12)."""
    window, hop = round(window_s * fps), round(hop_s * fps)
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1) * fps  # (F-1, J)
    accel = np.linalg.norm(np.diff(positions, n=2, axis=0), axis=-1) * fps**2  # (F-2, J)
    rows = []
    for start in range(0, max(len(positions) - window, 0) + 1, hop):
        stop = start + window
        if stop > len(positions):
            break
        rows.append(
            np.concatenate(
                [sixd[start:stop].mean(axis=0), speed[start : stop - 1].mean(axis=0), accel[start : stop - 2].mean(axis=0)]
            )
        )
    return np.asarray(rows)


def frechet_distance(real: Array, generated: Array) -> float:
    """Eq. 5.12 between Gaussian fits of two feature sets (rows = samples)."""
    from scipy import linalg

    mu_r, mu_g = real.mean(axis=0), generated.mean(axis=0)
    # A small ridge: static joints make the covariances singular.
    ridge = 1e-6 * np.eye(real.shape[1])
    sigma_r, sigma_g = np.cov(real, rowvar=False) + ridge, np.cov(generated, rowvar=False) + ridge
    covmean = np.real(linalg.sqrtm(sigma_r @ sigma_g))  # (disp= is deprecated in SciPy 1.17)
    return float(np.sum((mu_r - mu_g) ** 2) + np.trace(sigma_r + sigma_g - 2 * covmean))


def pairwise_l1(sequences: list[Array]) -> float:
    """Eqs. 5.13 / 5.14: the mean L1 distance over all pairs."""
    if len(sequences) < 2:
        return 0.0
    n = min(len(s) for s in sequences)
    total, pairs = 0.0, 0
    for i in range(len(sequences)):
        for j in range(i + 1, len(sequences)):
            total += float(np.abs(sequences[i][:n] - sequences[j][:n]).mean())
            pairs += 1
    return total / pairs


def diversity(positions: Array, clip_frames: int = 300) -> float:
    """Eq. 5.13: non-overlapping clips of one long sequence, mean pairwise L1."""
    clips = [positions[s : s + clip_frames] for s in range(0, len(positions) - clip_frames + 1, clip_frames)]
    return pairwise_l1(clips)


def motion_beats(positions: Array, fps: float, min_speed_ratio: float = 0.1) -> Array:
    """Times (s) of local minima of the mean joint speed (the motion's beats, 5.6.4);
    minima in near-stillness are not beats."""
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1).mean(axis=1) * fps
    if len(speed) < 3:
        return np.zeros(0)
    minima = np.flatnonzero((speed[1:-1] < speed[:-2]) & (speed[1:-1] <= speed[2:])) + 1
    floor = min_speed_ratio * float(np.median(speed))
    minima = minima[speed[minima] > floor]
    return (minima + 1) / fps


def audio_beats(log_mel: Array, frame_rate_hz: float) -> Array:
    """Beat times (s) from librosa's beat tracker on the onset strength of the log-mel."""
    from gesturestream.models.speech.audio_features import import_librosa

    librosa = import_librosa("onset", "beat")
    hop = 512
    sr = round(frame_rate_hz * hop)
    envelope = librosa.onset.onset_strength(S=log_mel.T, sr=sr, hop_length=hop)
    _, beats = librosa.beat.beat_track(onset_envelope=envelope, sr=sr, hop_length=hop, units="time")
    return np.asarray(beats, dtype=np.float64)


def beat_alignment(motion_beat_s: Array, audio_beat_s: Array, sigma_s: float = 0.1) -> float:
    """Eq. 5.15: mean over motion beats of exp(-d^2 / 2 sigma^2), d to the nearest audio beat."""
    if not len(motion_beat_s) or not len(audio_beat_s):
        return 0.0
    distance = np.abs(motion_beat_s[:, None] - audio_beat_s[None, :]).min(axis=1)
    return float(np.exp(-(distance**2) / (2 * sigma_s**2)).mean())
