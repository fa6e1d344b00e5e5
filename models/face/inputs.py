"""The face network's input rows from the speech features' raw rows (models/speech/audio_features:
log mel, log RMS, log F0, voicing): the mel spectrum's shape, loudness below a running
peak, voicing; the speaker's and channel's long-term spectrum taken out by a running
mean. Shared by training (a whole utterance at a time) and sessions (chunk by chunk, many
sessions at once): the same numbers either way.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.procedural import SPEECH_BELOW_PEAK

Float32Array = NDArray[np.float32]

N_MELS = 64
INPUT_DIM = N_MELS + 2  # spectral shape, loudness below the running peak, voicing
PEAK_DECAY_PER_ROW = 1.0 / 120.0  # the loudness peak follower falls 1 nat (8.7 dB) in 2 s
PEAK_START = -3.0  # log RMS the follower starts from (RMS 0.05, quiet speech)
SILENCE_BELOW_PEAK = -10.0  # the loudness input of padding rows (digital silence is ~-11)


def silence_input_row() -> Float32Array:
    """``(1, INPUT_DIM)``: the network's input row (before normalisation) for digital
    silence, what pads the windows before a session's first row and after its last
    (and each training utterance's)."""
    row = np.zeros((1, INPUT_DIM), np.float32)
    row[0, N_MELS] = SILENCE_BELOW_PEAK
    return row


class FaceInputs:
    """Raw audio feature rows ``(n, 67)`` (models/audio_features: log mel, log RMS, log
    F0, voicing) to the network's rows ``(n, INPUT_DIM)``: the mel spectrum's shape (its
    mean over bands removed: the level and the microphone's gain drop out), loudness
    below a decaying running peak, voicing. Streaming: the peak is the only state, so
    training (a whole utterance) and a session (chunk by chunk) give the same rows."""

    def __init__(self) -> None:
        self._peak = PEAK_START

    def rows(self, raw: Float32Array) -> Float32Array:
        out = stateless_rows(raw)
        out[:, N_MELS] = self.below_peak(out[:, N_MELS].tolist())
        return out

    def below_peak(self, loudness: list[float]) -> list[float]:
        """Each row's log RMS less the running peak (the one state, carried on)."""
        peak, below = self._peak, []
        for value in loudness:
            peak = max(value, peak - PEAK_DECAY_PER_ROW)
            below.append(value - peak)
        self._peak = peak
        return below


def stateless_rows(raw: Float32Array) -> Float32Array:
    """``FaceInputs`` rows but the running peak's column, which holds the raw log RMS
    here: row-wise, so many sessions' rows may go through at once."""
    raw = np.asarray(raw, np.float32)
    out = np.empty((raw.shape[0], INPUT_DIM), np.float32)
    mel = raw[:, :N_MELS]
    out[:, :N_MELS] = mel - mel.mean(axis=1, keepdims=True)
    out[:, N_MELS] = raw[:, N_MELS]
    out[:, N_MELS + 1] = raw[:, N_MELS + 2]
    return out


SPECTRAL_MEAN_RATE = 1.0 / 120.0  # per speech row: the mean spectrum follows over ~2 s of speech


def subtract_spectral_mean(rows: Float32Array, mean: Float32Array) -> tuple[Float32Array, Float32Array]:
    """The rows' mel shape less the speaker's and channel's long-term spectrum (a running
    mean over speech rows only, from ``mean``), and the mean after them: what stays is
    what the mouth changes. The same row by row, however the rows come."""
    out = rows.copy()
    (after,) = subtract_spectral_means(out, [(0, len(rows))], [mean])
    return out, after


def subtract_spectral_means(rows: Float32Array, spans: list[tuple[int, int]], means: list[Float32Array]) -> list[Float32Array]:
    """``subtract_spectral_mean`` for several sessions' rows at once (``spans``: each one's
    first row and count in ``rows``, changed in place; ``means``: each one's mean before
    them; returns each one's after): a step of the recurrence for every session per row
    index, not per row, with the same float32 operations on each element, so each
    session's numbers are what its own call gives."""
    longest = max(count for _, count in spans)
    if longest == 0:
        return [np.array(mean, np.float32) for mean in means]
    # Every session's rows gathered (S, longest) at once; a session with fewer rows reads
    # row 0 in its padding, at a rate of 0, and its padding is never written back.
    starts, counts = np.array([at for at, _ in spans]), np.array([count for _, count in spans])
    steps = np.arange(longest)
    valid = steps[None, :] < counts[:, None]
    index = np.where(valid, starts[:, None] + steps[None, :], 0)
    shapes = rows[index, :N_MELS]
    # Each row's rate: SPECTRAL_MEAN_RATE (as float32) on speech rows, 0 on the others,
    # so a step is mean + rate * (row - mean) in float32 where it moves and mean + 0,
    # exactly mean, where it does not: four in-place ufunc calls a step.
    rates = ((rows[index, N_MELS] > SPEECH_BELOW_PEAK) & valid).astype(np.float32)[..., None]
    rates *= np.float32(SPECTRAL_MEAN_RATE)
    mean = np.stack(means).astype(np.float32)
    out, step_delta = np.empty_like(shapes), np.empty_like(mean)
    for step in range(longest):
        row = shapes[:, step]
        np.subtract(row, mean, out=step_delta)
        step_delta *= rates[:, step]
        mean += step_delta
        np.subtract(row, mean, out=out[:, step])
    rows[index[valid], :N_MELS] = out[valid]
    return list(mean)
