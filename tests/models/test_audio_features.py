"""Streaming audio features equal the whole-file ones, whatever the chunking."""

import numpy as np
import pytest

from gesturestream.models.speech.audio_features import AudioFeatureConfig, AudioFeatureExtractor, extract_features

pytestmark = pytest.mark.unit

CONFIG = AudioFeatureConfig()


def speechlike(seconds: float, seed: int = 0) -> np.ndarray:
    """Voiced harmonic segments with a gliding pitch, noise bursts, and silences."""
    rng = np.random.default_rng(seed)
    sr = CONFIG.sample_rate_hz
    t = np.arange(int(seconds * sr)) / sr
    f0 = 120 + 40 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / sr
    voiced = sum(np.sin(h * phase) / h for h in range(1, 8))
    envelope = (np.sin(2 * np.pi * 1.3 * t) > -0.2).astype(float)
    noise = 0.05 * rng.normal(size=t.size) * (np.sin(2 * np.pi * 0.4 * t) > 0.6)
    return (0.3 * voiced * envelope + noise).astype(np.float32)


def chunked(samples: np.ndarray, sizes: list[int]) -> np.ndarray:
    extractor = AudioFeatureExtractor(CONFIG)
    out, position = [], 0
    for size in sizes:
        out.append(extractor.push(samples[position : position + size]))
        position += size
    out.append(extractor.push(samples[position:]))
    out.append(extractor.finish())
    return np.concatenate(out)


def test_shape_and_frame_count():
    samples = speechlike(2.5)
    features = extract_features(samples, CONFIG)
    assert features.shape == (150, CONFIG.feature_dim) and features.dtype == np.float32
    assert np.all(np.isfinite(features))


@pytest.mark.parametrize("seed", range(5))
def test_random_chunks_from_1ms_to_2s_give_identical_features(seed):
    samples = speechlike(7.3, seed)
    rng = np.random.default_rng(seed)
    sizes = []
    while sum(sizes) < samples.size:
        sizes.append(int(rng.integers(16, 32_000)))  # 1 ms to 2 s at 16 kHz
    whole = extract_features(samples, CONFIG)
    streamed = chunked(samples, sizes)
    assert streamed.shape == whole.shape
    np.testing.assert_array_equal(streamed, whole)


def test_sample_by_sample_tail_and_empty_pushes():
    samples = speechlike(0.6)
    whole = extract_features(samples, CONFIG)
    np.testing.assert_array_equal(chunked(samples, [0, 1, 1, 0, 7] + [1] * 300), whole)


def test_pitch_and_voicing_track_a_known_tone():
    sr = CONFIG.sample_rate_hz
    t = np.arange(sr) / sr
    tone = 0.5 * np.sin(2 * np.pi * 200.0 * t) + 0.2 * np.sin(2 * np.pi * 400.0 * t)
    silence = np.zeros(sr // 2)
    features = extract_features(np.concatenate([tone, silence]).astype(np.float32), CONFIG)
    log_f0, voicing = features[:, -2], features[:, -1]
    inner = slice(5, 55)
    np.testing.assert_allclose(np.exp(log_f0[inner]), 200.0, rtol=0.01)
    assert voicing[inner].min() > 0.9
    assert np.all(log_f0[-20:] == 0) and np.all(voicing[-20:] == 0)
    energy = features[:, -3]
    assert energy[inner].mean() > energy[-20:].mean() + 5


def test_buffer_stays_bounded():
    extractor = AudioFeatureExtractor(CONFIG)
    samples = speechlike(3.0)
    for start in range(0, samples.size, 160):
        extractor.push(samples[start : start + 160])
        assert extractor._buffer.size <= 160 + 2 * CONFIG.reach + CONFIG.sample_rate_hz / CONFIG.frame_rate_hz + 2


@pytest.mark.parametrize(
    ("rate_hz", "frame_rate_hz"), [(16_000, 60.0), (22_050, 60.0), (16_000, 50.0), (48_000, 60.0), (8_000, 30.0)]
)
def test_one_frame_centre_is_numpys_answer(rate_hz, frame_rate_hz):
    config = AudioFeatureConfig(sample_rate_hz=rate_hz, frame_rate_hz=frame_rate_hz)
    frames = np.arange(200_000, dtype=np.int64)
    assert [config.centre_of(f) for f in frames.tolist()] == _numpy_centres(frames, config).tolist()


def _numpy_centres(frames, config):
    """Frame centres as the extractor computed them with numpy before ``centre_of``."""
    return np.round((frames + 0.5) * config.sample_rate_hz / config.frame_rate_hz).astype(np.int64)


@pytest.mark.parametrize("seed", range(3))
def test_streamed_windows_are_the_padded_signal_around_each_centre(seed):
    """Whatever the chunking, frame f's windows are the samples around its centre in the
    clip padded with ``reach`` zeros either side (beyond them: zeros, as ``finish`` pads)."""
    samples = speechlike(2.3, seed)
    rng = np.random.default_rng(seed)
    extractor = AudioFeatureExtractor(CONFIG)
    parts, position = [], 0
    while position < samples.size:
        size = int(rng.integers(1, 5_000))
        parts.append(extractor.push_windows(samples[position : position + size]))
        position += size
    parts.append(extractor.finish_windows())
    mel = np.concatenate([p.mel for p in parts])
    pitch = np.concatenate([p.pitch for p in parts])
    reach = CONFIG.reach
    padded = np.concatenate([np.zeros(reach, np.float32), samples, np.zeros(3 * reach, np.float32)])
    centres = _numpy_centres(np.arange(mel.shape[0], dtype=np.int64), CONFIG) + reach
    assert mel.shape[0] == CONFIG.frame_count(samples.size)
    for window, got in ((CONFIG.mel_window, mel), (CONFIG.pitch_window, pitch)):
        expected = padded[centres[:, None] + np.arange(-window // 2, window // 2)[None, :]]
        np.testing.assert_array_equal(got, expected)
