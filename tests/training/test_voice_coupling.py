"""The real-speech check's measure (training/voice_coupling.py): it must tell motion
that follows the voice from motion that does not, and run on any folder of audio."""

import json
import shutil

import numpy as np
import pytest

from gesturestream.training.voice_coupling import coupling, frame_rms, speech_and_silence
from tests.conftest import FIXTURES

pytestmark = [pytest.mark.slow, pytest.mark.unit]  # evaluates real-speech folders with the shipped model

FPS = 30.0
RATE = 16000


def _talk(seconds: float, seed: int) -> np.ndarray:
    """Bursts of 'speech' (noise under a syllable envelope) with pauses of 1-2 s."""
    rng = np.random.default_rng(seed)
    audio = np.zeros(int(seconds * RATE))
    t = 0.5
    while t < seconds - 1:
        length = rng.uniform(1.0, 3.0)
        span = slice(int(t * RATE), int(min(seconds, t + length) * RATE))
        n = span.stop - span.start
        audio[span] = rng.standard_normal(n) * (0.5 + 0.5 * np.sin(np.arange(n) / RATE * 2 * np.pi * 4)) * 0.3
        t += length + rng.uniform(1.0, 2.0)
    return audio + 0.001 * rng.standard_normal(audio.size)


def _hands_following(envelope: np.ndarray, seed: int) -> np.ndarray:
    """(F, 2, 3) positions whose speed is the envelope (plus a little noise)."""
    rng = np.random.default_rng(seed)
    speed = 5.0 + 80.0 * envelope / envelope.max() + rng.uniform(0, 3, envelope.size)  # cm/s
    directions = rng.standard_normal((envelope.size, 2, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    return np.cumsum(directions * speed[:, None, None] / FPS, axis=0)


def test_motion_that_follows_the_voice_scores_apart_from_motion_that_does_not():
    audio = _talk(60.0, 1)
    frames = int(60.0 * FPS)
    rms = frame_rms(audio, RATE, frames, FPS)
    coupled = coupling(_hands_following(rms, 2), audio, RATE, FPS, [0, 1])
    uncoupled = coupling(_hands_following(frame_rms(_talk(60.0, 9), RATE, frames, FPS), 2), audio, RATE, FPS, [0, 1])
    assert coupled.silence_to_speech_ratio < 0.4 and coupled.correlation > 0.8
    assert abs(coupled.best_lag_s) <= 1 / FPS
    assert coupled.control_correlation < 0.3 and coupled.control_ratio > 0.6  # the rolled audio: no longer coupled
    assert uncoupled.correlation < 0.3 and uncoupled.silence_to_speech_ratio > 0.6
    assert coupled.speech_s > 20 and coupled.silence_s > 10


def test_silence_runs_are_at_least_half_a_second_and_trimmed():
    rms = np.ones(300)
    rms[100:115] = 0.0  # 0.5 s pause: 0.5 - 2 x 0.2 s trimmed = 3 frames
    rms[200:212] = 0.0  # 0.4 s: too short to count
    speech, silence = speech_and_silence(rms, FPS)
    assert np.flatnonzero(silence).tolist() == [106, 107, 108]
    assert not speech[100:115].any() and speech[:100].all()


def test_evaluate_real_speech_on_a_folder(tiny_model, tmp_path):
    pytest.importorskip("torch")
    from gesturestream.tools.cli import main

    folder = tmp_path / "voices"
    folder.mkdir()
    shutil.copy(FIXTURES / "speech_hello.wav", folder / "hello.wav")
    shutil.copy(FIXTURES / "speech_hello.tsv", folder / "hello.tsv")
    out = tmp_path / "eval"
    args = ["evaluate", "--model", str(tiny_model["model"]), "--real-speech", str(folder), "--join", "-o", str(out)]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())["real_speech"]
    assert report["joined"] is True and report["files"] == ["hello.wav"]
    assert set(report["audio_only"]) >= {
        "speech_hand_speed_cm_s",
        "silence_to_speech_ratio",
        "correlation",
        "control_correlation",
    }
    assert report["with_words"]["speech_s"] == report["audio_only"]["speech_s"] > 2  # words moved with their clip
    args = ["evaluate", "--model", str(tiny_model["model"]), "--real-speech", str(folder), "-o", str(out)]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())["real_speech"]
    assert report["with_words"]["speech_hand_speed_cm_s"] >= 0 and report["clips"]["hello"]["seconds"] == 12.82
    assert report["speakers"] == list(range(8)) and report["seeds"] == [0, 1, 2]  # the 8 x 3 by default
    # A quicker look (a checkpoint during training): fewer speakers and one seed, which
    # leaves no pair of seeds to correlate.
    args += ["--real-speakers", "2", "--real-seeds", "1"]
    assert main(args) == 0
    report = json.loads((out / "report.json").read_text())["real_speech"]
    assert report["speakers"] == [0, 1] and report["seeds"] == [0]
    assert np.isfinite(report["audio_only"]["speakers_hand_height_r"])
    assert np.isnan(report["audio_only"]["seeds_hand_height_r"])


def test_asr_words_writes_a_recognisers_timings_beside_the_audio(tmp_path):
    """PocketSphinx on the fixture (synthetic speech with known word timings): the TSV
    it writes is read by the project's reader, and most words it finds are the spoken
    ones near their true times."""
    pytest.importorskip("pocketsphinx")
    from gesturestream.models.dataset.genea import read_words
    from gesturestream.tools.cli import main

    wav = tmp_path / "hello.wav"
    shutil.copy(FIXTURES / "speech_hello.wav", wav)
    assert main(["asr-words", str(wav)]) == 0
    recognised = read_words(tmp_path / "hello.tsv")
    truth = read_words(FIXTURES / "speech_hello.tsv")
    assert len(recognised) >= len(truth) // 2
    near = [w for w in recognised if any(t.word.lower() == w.word and abs(t.start_s - w.start_s) < 0.3 for t in truth)]
    assert len(near) >= len(recognised) // 2, (recognised, truth)
