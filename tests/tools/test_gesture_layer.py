"""The corpus's gesture layer (tools/corpus/gestures.py) on real speech (the Piper fixture)
and the bundled capture: hands placed by IK exactly, gestures in gesture space with one
hand or both, a head and trunk that move, speakers that differ, lexical gestures keeping
their arms, and no motion more abrupt than the capture's."""

from pathlib import Path

import numpy as np
import pytest

from gesturestream.models.dataset.genea import read_audio
from gesturestream.models.motion.rotations import quat_conjugate, quat_multiply, quat_to_axis_angle
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.tools.corpus import gestures, prosody
from gesturestream.tools.corpus.motion import Composer, load_style
from gesturestream.training.body_stats import body_stats, hand_heights, pair_correlation
from tests.tools.test_corpus_builder import bundled_capture

pytestmark = pytest.mark.unit

FIXTURE = Path(__file__).parents[1] / "fixtures" / "speech_hello.wav"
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
    assert np.mean([r.hand_raised_share for r in rows]) >= 0.35  # issue 28: a hand raised >= 35 % of speech time
    assert np.mean([r.elbow_flexion_deg for r in rows]) >= 50
    assert np.mean([r.left_right_height_r for r in rows]) <= 0.6
    assert np.mean([r.one_hand_alone_share for r in rows]) >= 0.1
    assert np.mean([r.chest_speed_deg_s for r in rows]) >= 5
    # Weight shifts from foot to foot, phrase by phrase (the sentence three times over:
    # three phrases); the feet stay where the capture put them.
    skeleton, translations, rotations, loudness = scene
    tiled = (skeleton, np.tile(translations, (3, 1, 1)), np.tile(rotations, (3, 1, 1)), np.tile(loudness, 3))
    three = [body_stats(skeleton, *_layered(tiled, s), FPS) for s in range(8)]
    assert min(r.hip_sway_cm for r in three) >= 1.5 and np.mean([r.hip_sway_cm for r in three]) >= 2.0
    # The head turns with each phrase and nods on strokes: issue 28's bar, every speaker.
    assert min(r.head_vs_chest_p95_deg for r in three) >= 8
    captured, _ = forward_kinematics(skeleton.parents, translations, rotations)
    feet = [list(skeleton.names).index(n) for n in ("Foot_L", "Foot_R", "Toes_L", "Toes_R")]
    for t, r in layered:
        shifted, _ = forward_kinematics(skeleton.parents, t, r)
        assert np.abs(shifted[:, feet] - captured[:, feet]).max() < 0.01  # cm
    # Before the first word both hands rest (the rest place, not the capture's own arm
    # motion, which no voice predicts): low, nearly still (the trunk and hips already live).
    quiet = slice(0, round(1.5 * FPS))
    for t, r in layered:
        resting = body_stats(skeleton, t[quiet], r[quiet], FPS)
        assert resting.hand_raised_share == 0.0
        assert resting.hand_speed < 0.1  # arm lengths/s; in speech the hands move several times faster
    assert np.mean([r.hand_speed for r in rows]) > 0.3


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


def test_what_the_model_must_guess_is_small(scene):
    """The layer's choices follow the speaker's cycle and the voice, not fresh draws: the
    same audio and speaker with another random seed (only the jitter and the small
    wander differ) gives nearly the same hands, head turns and weight shifts."""
    skeleton = scene[0]
    speech = slice(round(WORDS_S[0] * FPS), round(WORDS_S[1] * FPS))
    rig = gestures.Rig.of(skeleton)
    for speaker in (0, 3):
        (t0, r0), (t1, r1) = _layered(scene, speaker, seed=0), _layered(scene, speaker, seed=1)
        assert pair_correlation(hand_heights(skeleton, t0, r0)[speech], hand_heights(skeleton, t1, r1)[speech]) > 0.8
        p0, w0 = forward_kinematics(skeleton.parents, t0, r0)
        p1, w1 = forward_kinematics(skeleton.parents, t1, r1)
        hands = [rig.arms["R"].hand, rig.arms["L"].hand]
        apart_cm = np.linalg.norm(p0[speech][:, hands] - p1[speech][:, hands], axis=-1).mean()
        assert apart_cm < 6.0, apart_cm
        # The head: the two runs apart by much less than the head moves.
        between = np.degrees(_angle(w0[:, rig.head], w1[:, rig.head]))
        moving = np.degrees(_angle(w0[:, rig.head], np.broadcast_to(w0[len(w0) // 2, rig.head], w0[:, rig.head].shape)))
        assert between.mean() < 0.5 * moving.mean(), (between.mean(), moving.mean())
    # The weight shifts, over three phrases (the sentence three times over).
    skeleton, translations, rotations, loudness = scene
    tiled = (skeleton, np.tile(translations, (3, 1, 1)), np.tile(rotations, (3, 1, 1)), np.tile(loudness, 3))
    for speaker in (0, 3):
        t0, t1 = _layered(tiled, speaker, seed=0)[0], _layered(tiled, speaker, seed=1)[0]
        assert np.corrcoef(t0[:, rig.hips, 0], t1[:, rig.hips, 0])[0, 1] > 0.8


def _angle(first, second):
    return np.linalg.norm(quat_to_axis_angle(quat_multiply(quat_conjugate(first), second)), axis=-1)


def test_each_phrase_starts_the_speakers_cycle_again(scene):
    """What a model can know: the same sentence said three times gets the same gestures
    each time (the cycle of hands and poses restarts with every phrase, so the voice's last
    pause says which comes next), not poses counted since the take began."""
    skeleton, translations, rotations, loudness = scene
    tiled = (skeleton, np.tile(translations, (3, 1, 1)), np.tile(rotations, (3, 1, 1)), np.tile(loudness, 3))
    rig = gestures.Rig.of(skeleton)
    hands = [rig.arms["R"].hand, rig.arms["L"].hand]
    frames = len(loudness)
    speech = np.arange(round(WORDS_S[0] * FPS), round(WORDS_S[1] * FPS))
    for speaker in (0, 3):
        t, r = _layered(tiled, speaker)
        positions, _ = forward_kinematics(skeleton.parents, t, r)
        second, third = positions[frames + speech][:, hands], positions[2 * frames + speech][:, hands]
        apart_cm = np.linalg.norm(second - third, axis=-1).mean()
        moving_cm = np.linalg.norm(second - second.mean(axis=0), axis=-1).mean()
        assert apart_cm < 6.0 and apart_cm < 0.5 * moving_cm, (speaker, apart_cm, moving_cm)
