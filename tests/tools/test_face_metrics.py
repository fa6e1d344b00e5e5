"""The face's figures (tools/commands/face_metrics.py, what `gesturestream evaluate
--face` reports) on curves and phones made here, where each figure's answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from gesturestream.models.face.model import ARKIT_CURVES, CURVE_INDEX
from gesturestream.tools.commands.face_metrics import face_figures, summarise

pytestmark = pytest.mark.unit

FPS = 30


def _curves(apertures: list[float]) -> np.ndarray:
    curves = np.zeros((len(apertures), len(ARKIT_CURVES)))
    curves[:, CURVE_INDEX["JawOpen"]] = apertures
    return curves


def test_closures_vowel_aperture_and_false_closures_are_counted_as_defined():
    # 0-9 AA open at 0.4 (frame 4 shut: a vowel frame closed), 10-12 M shut, 13-22 IY at
    # 0.4, 23-25 B at 0.3 (more than 0.3 x the vowel median: missed), 26-35 AA again.
    apertures = [0.4] * 36
    apertures[4] = 0.0
    apertures[10:13] = [0.0] * 3
    apertures[23:26] = [0.3] * 3
    # p/b/m spans are read +-1 frame: keep the frames next to B above the threshold too
    phones = [("AA", 0 / FPS, 10 / FPS), ("M", 10 / FPS, 13 / FPS), ("IY", 13 / FPS, 23 / FPS),
              ("B", 23 / FPS, 26 / FPS), ("AA", 26 / FPS, 36 / FPS)]  # fmt: skip
    samples = np.random.default_rng(0).normal(0, 0.1, 36 * 16000 // FPS)
    figures = face_figures(_curves(apertures), samples, 16000, phones)
    assert figures["vowel_aperture"] == pytest.approx(0.4)
    assert figures["pbm_phones"] == 2
    assert figures["pbm_closure"] == pytest.approx(0.5)  # the M, not the B
    assert figures["vowel_closed"] == pytest.approx(1 / 30)  # frame 4 of the 30 vowel frames
    summary = summarise([{**figures, "frames": 36}])
    assert summary["vowel_closed"] == pytest.approx(1 / 30)
