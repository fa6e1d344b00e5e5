"""The corpus's voice-following arm layer (tools/corpus/prosody.py) on real speech (the
Piper fixture) and the bundled capture: still in silence, lifting with a phrase, a beat
on each loud syllable and larger on louder ones; idle stretches stand upright."""

from pathlib import Path

import numpy as np
import pytest

from gesturestream.models.dataset.genea import read_audio
from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.clips import BUNDLED_CLIP_DIR
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.tools.corpus import prosody
from gesturestream.tools.corpus.motion import load_style, upright
from tests.tools.test_corpus_builder import bundled_capture

pytestmark = pytest.mark.unit

FIXTURE = Path(__file__).parents[1] / "fixtures" / "speech_hello.wav"
FPS = 30.0
RATE_HZ = 16_000
WORDS_S = (2.02, 6.68)  # the sentence's first word onset and last word end (speech_hello.tsv)


def _loudness(audio: np.ndarray) -> np.ndarray:
    return prosody.frame_loudness(audio, RATE_HZ, int(len(audio) / RATE_HZ * FPS), FPS)


def test_still_in_silence_moving_with_the_phrase():
    audio = read_audio(FIXTURE, RATE_HZ)
    weight = prosody.layer_weight(_loudness(audio), [], FPS)
    start, end = (round(s * FPS) for s in WORDS_S)
    assert weight[: start - 10].max() < 0.01  # the leading silence (Piper's floor is not speech)
    assert weight[end + 45 :].max() < 0.02  # 1.5 s after the last word the arms are back
    assert weight[start:end].mean() > 0.2
    _, peaks = prosody.beat_weights(_loudness(audio), FPS)
    assert 8 <= len(peaks) <= 30  # about a beat per loud syllable, not per frame
    assert all(start - 3 <= p <= end + 3 for p in peaks)
    assert np.min(np.diff(peaks)) >= prosody.BEAT_MIN_GAP_S * FPS - 1e-9


def test_louder_syllables_beat_larger():
    audio = read_audio(FIXTURE, RATE_HZ)
    middle = round(4.5 * RATE_HZ)  # between "here" and "this"
    quieter = audio.copy()
    quieter[middle:] *= 10 ** (-8 / 20)  # the second half 8 dB down
    beats, peaks = prosody.beat_weights(_loudness(quieter), FPS)
    first = [beats[p] for p in peaks if p < 4.5 * FPS]
    second = [beats[p] for p in peaks if p > 4.5 * FPS]
    assert first and second and np.mean(first) > np.mean(second) + 0.1
    # The same audio without the drop: no such difference.
    beats, peaks = prosody.beat_weights(_loudness(audio), FPS)
    assert abs(np.mean([beats[p] for p in peaks if p < 4.5 * FPS]) - np.mean([beats[p] for p in peaks if p > 4.5 * FPS])) < 0.1


def test_the_hands_follow_the_weight_and_lexical_gestures_keep_their_arms(tmp_path):
    library = load_style(bundled_capture(tmp_path), "normal", "normal")
    skeleton = library.skeleton
    raise_right = library.gestures["raise-up-right-hand"][0]
    poses = prosody.gesture_space_pose(skeleton, {"R": (raise_right.translations, raise_right.rotations, raise_right.stroke)})
    idle = library.idle[0]
    frames = 90
    index = np.arange(frames) % idle.frames
    translations, rotations = idle.translations[index], idle.rotations[index]
    weight = np.zeros(frames)
    weight[30:60] = np.sin(np.linspace(0, np.pi, 30)) ** 2
    layered = prosody.apply_layer(rotations, poses, weight)
    hand = list(skeleton.names).index("Hand_R")
    chest = list(skeleton.names).index("Chest")
    before = forward_kinematics(skeleton.parents, translations, rotations)[0]
    after = forward_kinematics(skeleton.parents, translations, layered)[0]
    assert np.allclose(after[weight == 0], before[weight == 0])  # untouched where the weight is 0
    lift_cm = (after[45, hand, 1] - after[45, chest, 1]) - (before[45, hand, 1] - before[45, chest, 1])
    assert lift_cm > 10  # the hand rises toward the chest
    # A lexical gesture's window gets no layer.
    audio = read_audio(FIXTURE, RATE_HZ)
    window = (round(2.5 * FPS), round(4.0 * FPS))
    gated = prosody.layer_weight(_loudness(audio), [window], FPS)
    assert gated[window[0] + 8 : window[1] - 8].max() == 0.0
    assert gated[round(4.5 * FPS) : round(6.5 * FPS)].max() > 0.2


def test_idle_stretches_stand_upright(tmp_path):
    """The bottom of a bow is calm with the hands low: it must not become an idle
    stream (before the upright check, 13 of 172 demo takes stood bowed for most of the
    take)."""
    bow = read_bvh(BUNDLED_CLIP_DIR / "bow.bvh")
    positions, _ = forward_kinematics(bow.skeleton.parents, bow.local_translations(), bow.local_rotations())
    standing = upright(bow.skeleton, positions)
    head = list(bow.skeleton.names).index("Head")
    assert standing[0] and not standing[int(np.argmin(positions[:, head, 1]))]  # the bottom of the bow
    library = load_style(bundled_capture(tmp_path), "normal", "normal")
    for segment in library.idle:
        positions, _ = forward_kinematics(library.skeleton.parents, segment.translations, segment.rotations)
        assert upright(library.skeleton, positions).all(), segment.source


def test_the_layer_moves_no_more_abruptly_than_the_capture(tmp_path):
    """The voice layer on a calm idle stream, driven by real speech: the hands' largest
    per-frame velocity change stays below the largest in the style's gesture capture."""
    library = load_style(bundled_capture(tmp_path), "normal", "normal")
    skeleton = library.skeleton
    raise_right = library.gestures["raise-up-right-hand"][0]
    poses = prosody.gesture_space_pose(skeleton, {"R": (raise_right.translations, raise_right.rotations, raise_right.stroke)})
    audio = read_audio(FIXTURE, RATE_HZ)
    loudness = _loudness(audio)
    idle = max(library.idle, key=lambda segment: segment.frames)
    ping_pong = np.concatenate([np.arange(idle.frames), np.arange(idle.frames - 2, 0, -1)])  # as the composer plays it
    index = ping_pong[np.arange(len(loudness)) % len(ping_pong)]
    translations, rotations = idle.translations[index], idle.rotations[index]
    layered = prosody.apply_layer(rotations, poses, prosody.layer_weight(loudness, [], FPS))
    hands = [list(skeleton.names).index(name) for name in ("Hand_L", "Hand_R")]

    def largest_velocity_change_cm(translations, rotations):
        positions = forward_kinematics(skeleton.parents, translations, rotations)[0][:, hands]
        return float(np.linalg.norm(np.diff(positions, n=2, axis=0), axis=-1).max())

    capture = max(largest_velocity_change_cm(g.translations, g.rotations) for gs in library.gestures.values() for g in gs)
    idle_alone = largest_velocity_change_cm(translations, rotations)
    assert idle_alone < largest_velocity_change_cm(translations, layered) < capture
