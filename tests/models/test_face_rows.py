"""The face's feature rows read for many sessions at once (models/face/model.py's
``_take_raw_rows``, ``subtract_spectral_means``) give each session the numbers its own
rows give it alone, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from gesturestream.models.face.inputs import (
    N_MELS,
    SPECTRAL_MEAN_RATE,
    FaceInputs,
    stateless_rows,
    subtract_spectral_mean,
    subtract_spectral_means,
)
from gesturestream.models.face.procedural import SPEECH_BELOW_PEAK

pytestmark = pytest.mark.unit


def _one_row_at_a_time(rows, mean):
    """The running spectral mean as its definition reads, row by row in float32: the
    reference both the one-session and the many-session calls must equal bit for bit."""
    out, mean = rows.copy(), mean.astype(np.float32, copy=True)
    for index in range(len(rows)):
        if rows[index, N_MELS] > SPEECH_BELOW_PEAK:
            mean += SPECTRAL_MEAN_RATE * (rows[index, :N_MELS] - mean)
        out[index, :N_MELS] -= mean
    return out, mean


def test_spectral_means_of_several_sessions_at_once_equal_each_sessions_own():
    rng = np.random.default_rng(11)
    counts = [0, 1, 7, 12, 3]
    rows = rng.normal(0.0, 2.0, (sum(counts), N_MELS + 2)).astype(np.float32)
    rows[:, N_MELS] = rng.uniform(SPEECH_BELOW_PEAK - 3, SPEECH_BELOW_PEAK + 3, len(rows))  # speech and pauses
    means = [rng.normal(0.0, 1.0, N_MELS).astype(np.float32) for _ in counts]
    spans, at = [], 0
    for count in counts:
        spans.append((at, count))
        at += count
    expected = [_one_row_at_a_time(rows[a : a + n], mean) for (a, n), mean in zip(spans, means, strict=True)]
    for (a, n), mean, (own_rows, own_mean) in zip(spans, means, expected, strict=True):  # one session's call
        alone_rows, alone_mean = subtract_spectral_mean(rows[a : a + n], mean)
        assert alone_rows.tobytes() == own_rows.tobytes() and alone_mean.tobytes() == own_mean.tobytes()
    together = rows.copy()
    after = subtract_spectral_means(together, spans, means)
    for (a, n), (own_rows, own_mean), mean in zip(spans, expected, after, strict=True):
        assert together[a : a + n].tobytes() == own_rows.tobytes()
        assert mean.tobytes() == own_mean.tobytes()
    assert not np.array_equal(together, rows)  # it did subtract


def test_stateless_rows_and_the_peak_are_face_inputs_rows():
    rng = np.random.default_rng(5)
    raw = rng.normal(0.0, 1.0, (40, N_MELS + 3)).astype(np.float32)
    inputs, split = FaceInputs(), FaceInputs()
    whole = inputs.rows(raw)
    parts = []
    for chunk in (raw[:13], raw[13:14], raw[14:]):
        rows = stateless_rows(chunk)
        rows[:, N_MELS] = split.below_peak(rows[:, N_MELS].tolist())
        parts.append(rows)
    assert np.concatenate(parts).tobytes() == whole.tobytes()
