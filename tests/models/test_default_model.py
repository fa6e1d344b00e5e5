"""The shipped default model (models/default): it loads, fits the size budget, and its
motion has the properties the model card claims, on real synthetic speech."""

from pathlib import Path

import numpy as np
import pytest

from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
from gesturestream.models.speech.word_vectors import TABLE_DIR
from gesturestream.tools.commands.generate import generate_frames, read_speech_float

pytestmark = pytest.mark.unit

FIXTURES = Path(__file__).parents[1] / "fixtures"


@pytest.fixture(scope="module")
def default_model():
    return OnnxGestureModel.load(DEFAULT_MODEL_DIR)


def _speed(model, frames):
    translations = np.stack([f.translations for f in frames])
    rotations = np.stack([f.rotations for f in frames])
    positions, _ = forward_kinematics(model.layout.skeleton.parents, translations, rotations)
    return np.linalg.norm(np.diff(positions, axis=0), axis=-1).mean(axis=1) * model.fps  # cm/s per frame


def test_default_model_loads_and_fits_the_budget(default_model):
    shipped = sum(p.stat().st_size for p in DEFAULT_MODEL_DIR.iterdir()) + sum(p.stat().st_size for p in TABLE_DIR.iterdir())
    assert shipped <= 30 * 1024 * 1024
    assert (DEFAULT_MODEL_DIR / "MODEL_CARD.md").exists()
    assert "CC BY-NC 4.0" in (DEFAULT_MODEL_DIR / "MODEL_CARD.md").read_text()
    assert default_model.fps == 30.0 and default_model.keyframe_interval == 5
    assert default_model.lookahead_frames == 8  # 267 ms, chosen from the look-ahead curve


def test_silence_is_calm_but_alive_and_speech_moves_more(default_model, word_vectors):
    from gesturestream.models.dataset.genea import read_words

    samples, rate = read_speech_float(FIXTURES / "speech_hello.wav")
    words = read_words(FIXTURES / "speech_hello.tsv")
    frames = generate_frames(default_model, word_vectors, samples, rate, words, speaker=0, seed=0)
    speed = _speed(default_model, frames)
    speech = speed[round(2.2 * 30) : round(6.8 * 30)].mean()
    silence = speed[round(8.5 * 30) :]  # > 1.5 s after the last word
    assert silence.mean() < speech
    per_second = [silence[i : i + 30].mean() for i in range(0, len(silence) - 29, 30)]
    assert min(per_second) > 0.05  # never frozen: cm/s of mean joint motion in every second


def test_its_feet_stay_planted_while_its_weight_shifts(default_model, word_vectors):
    """The bundled model carries the stance (models/motion/stance.py): in a session its
    toes do not move at all (the decoder's alone slide 0.5 cm/s) while its hips sway."""
    samples, rate = read_speech_float(FIXTURES / "speech_hello.wav")
    assert default_model.stance is not None
    names = list(default_model.layout.skeleton.names)
    for speaker in (0, 3):
        frames = generate_frames(default_model, word_vectors, samples, rate, (), speaker=speaker, seed=0)
        translations = np.stack([f.translations for f in frames])
        rotations = np.stack([f.rotations for f in frames])
        positions, _ = forward_kinematics(default_model.layout.skeleton.parents, translations, rotations)
        for toe in ("Toes_L", "Toes_R"):
            at = positions[:, names.index(toe)]
            assert np.abs(at - at[0]).max() < 1e-6
        hips = positions[:, names.index("Hips")]
        assert np.sqrt(hips[:, [0, 2]].var(axis=0).sum()) > 1.5  # cm
    # Gain 0 holds the mean pose: the weight shifts scale with the gain too, so it stands still.
    from gesturestream.models.speech.pipeline import generate_offline

    frames = generate_offline(default_model, word_vectors, samples, rate, (), speaker=0, seed=0, gain=0.0)
    translations = np.stack([f.translations for f in frames])
    rotations = np.stack([f.rotations for f in frames])
    positions, _ = forward_kinematics(default_model.layout.skeleton.parents, translations, rotations)
    assert np.ptp(positions[:, names.index("Hips")], axis=0).max() < 0.05
