"""The corpus's gesture layer (tools/corpus/gestures.py) on real speech (the Piper fixture)
and the bundled capture: hands placed by IK exactly, gestures in gesture space with one
hand or both, a head and trunk that move, speakers that differ, lexical gestures keeping
their arms, and no motion more abrupt than the capture's."""

from pathlib import Path

import numpy as np
import pytest

from gesturestream.models.genea import read_audio
from gesturestream.models.skeleton import forward_kinematics
from gesturestream.tools.corpus import gestures, prosody
from gesturestream.tools.corpus.motion import Composer, load_style
from gesturestream.training.body_stats import body_stats, hand_heights, pair_correlation
from tests.test_corpus_builder import bundled_capture

FIXTURE = Path(__file__).parent / "fixtures" / "speech_hello.wav"
FPS = 30.0
RATE_HZ = 16_000
WORDS_S = (2.02, 6.68)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    library = load_style(bundled_capture(tmp_path_factory.mktemp("capture")), "normal", "normal")
    audio = read_audio(FIXTURE, RATE_HZ)
    frames = int(len(audio) / RATE_HZ * FPS)
    translations, rotations, _ = Composer(library, np.random.default_rng(0)).compose(frames, [])
    loudness = prosody.frame_loudness(audio, RATE_HZ, frames, FPS)
    return library.skeleton, translations, rotations, loudness


def _layered(scene, speaker, windows=(), seed=0):
    skeleton, translations, rotations, loudness = scene
    habits = gestures.speaker_habits(speaker)
    rng = np.random.default_rng(seed)
    return gestures.apply_gestures(skeleton, translations, rotations, loudness, habits, list(windows), FPS, rng)


def test_the_arm_solver_puts_the_hand_on_the_target(scene):
    skeleton, translations, rotations, _ = scene
    rig = gestures.Rig.of(skeleton)
    positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
    origin, axes, arm_cm = gestures.body_axes(positions, rig)
    for side, mirror in (("R", 1.0), ("L", -1.0)):
        arm = rig.arms[side]
        for place, _ in gestures.POSES.values():
            targets = origin + arm_cm * np.einsum("i,fij->fj", np.array(place) * [mirror, 1, 1], axes)
            solved = rotations.copy()
            solved[:, [arm.upper, arm.lower]] = gestures.solve_arm(rig, arm, translations, rotations, targets, axes)
            reached, _ = forward_kinematics(skeleton.parents, translations, solved)
            assert np.abs(reached[:, arm.hand] - targets).max() < 1e-4  # cm
            # Only the arm moved: the other hand and the head are where they were.
            other = rig.arms["L" if side == "R" else "R"].hand
            assert np.abs(reached[:, [other, rig.head]] - positions[:, [other, rig.head]]).max() < 1e-9
        # Out of reach: the arm points straight at it.
        far = positions[:, arm.upper] + [0.0, 0.0, 3 * arm_cm]
        solved = rotations.copy()
        solved[:, [arm.upper, arm.lower]] = gestures.solve_arm(rig, arm, translations, rotations, far, axes)
        reached, _ = forward_kinematics(skeleton.parents, translations, solved)
        straight = np.linalg.norm(reached[:, arm.hand] - reached[:, arm.upper], axis=-1) / arm_cm
        assert straight.min() > 0.99


def test_gestures_are_in_gesture_space_with_one_hand_or_both_and_the_head_moves(scene):
    skeleton, translations, _, _ = scene
    speech = slice(round(WORDS_S[0] * FPS), round(WORDS_S[1] * FPS))
    layered = [_layered(scene, s) for s in range(8)]
    rows = [body_stats(skeleton, t[speech], r[speech], FPS) for t, r in layered]
    assert np.mean([r.hand_raised_share for r in rows]) >= 0.5
    assert np.mean([r.elbow_flexion_deg for r in rows]) >= 50
    assert np.mean([r.left_right_height_r for r in rows]) <= 0.6
    assert np.mean([r.one_hand_alone_share for r in rows]) >= 0.1
    assert min(r.head_vs_chest_p95_deg for r in rows) >= 5
    assert np.mean([r.chest_speed_deg_s for r in rows]) >= 5
    # Weight shifts, in speech and before it; the feet stay where the capture put them.
    whole = [body_stats(skeleton, t, r, FPS) for t, r in layered]
    assert min(r.hip_sway_cm for r in whole) >= 1.0 and np.mean([r.hip_sway_cm for r in whole]) >= 2.0
    skeleton, translations, rotations, _ = scene
    captured, _ = forward_kinematics(skeleton.parents, translations, rotations)
    feet = [list(skeleton.names).index(n) for n in ("Foot_L", "Foot_R", "Toes_L", "Toes_R")]
    for t, r in layered:
        shifted, _ = forward_kinematics(skeleton.parents, t, r)
        assert np.abs(shifted[:, feet] - captured[:, feet]).max() < 0.01  # cm
    # Before the first word the elbows bend as captured (the trunk and hips already live).
    quiet = slice(0, round(1.5 * FPS))
    for arm in gestures.Rig.of(skeleton).arms.values():
        np.testing.assert_allclose(layered[0][1][quiet, arm.lower], rotations[quiet, arm.lower], atol=1e-6)


def test_speakers_differ_and_lexical_gestures_keep_their_arms(scene):
    skeleton, _, rotations, _ = scene
    speech = slice(round(WORDS_S[0] * FPS), round(WORDS_S[1] * FPS))
    heights = {}
    for s in range(4):
        t, r = _layered(scene, s)
        heights[s] = hand_heights(skeleton, t[speech], r[speech])
    pairs = [pair_correlation(heights[a], heights[b]) for a in heights for b in heights if a < b]
    assert np.mean(pairs) <= 0.7
    window = (round(3.0 * FPS), round(5.0 * FPS))
    _, layered = _layered(scene, 0, [window])
    inside = slice(window[0] + 10, window[1] - 10)
    for arm in gestures.Rig.of(skeleton).arms.values():
        np.testing.assert_allclose(layered[inside, arm.lower], rotations[inside, arm.lower], atol=1e-6)


def test_the_layer_moves_no_more_abruptly_than_the_capture(tmp_path, scene):
    skeleton = scene[0]
    library = load_style(bundled_capture(tmp_path), "normal", "normal")
    hands = [list(skeleton.names).index(name) for name in ("Hand_L", "Hand_R")]

    def largest_velocity_change_cm(translations, rotations):
        positions = forward_kinematics(skeleton.parents, translations, rotations)[0][:, hands]
        return float(np.linalg.norm(np.diff(positions, n=2, axis=0), axis=-1).max())

    capture = max(largest_velocity_change_cm(g.translations, g.rotations) for gs in library.gestures.values() for g in gs)
    for speaker in range(8):
        assert largest_velocity_change_cm(*_layered(scene, speaker)) < capture
