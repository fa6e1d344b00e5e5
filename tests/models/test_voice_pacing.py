"""Voice pacing (models/speech/voice_pacing.py): the arms' pace follows the voice's loudness.

The unit tests drive ``VoicePacing`` with log energies and rotations directly (scipy's
rotations as the reference for angles); the pipeline tests run a real exported model
(the suite's tiny one, exported with and without pacing) through ``SpeechPipeline``."""

import itertools
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.speech.voice_pacing import VoicePacing, VoicePacingConfig, arm_joints

pytestmark = pytest.mark.unit

NAMES = ("Hips", "Spine", "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L", "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R")
LOUD, SILENT = math.log(0.3), math.log(1e-6)  # features' log RMS


def _pacing(**options):
    config = VoicePacingConfig(joints=arm_joints(NAMES), **options)
    return VoicePacing(config, NAMES, fps=30.0, audio_frames_per_motion_frame=2)


def _poses(frames, degrees_per_frame=0.0, start=None, seed=0):
    """(F, J, 4) xyzw: every joint turning about its own random axis."""
    rng = np.random.default_rng(seed)
    axes = rng.standard_normal((len(NAMES), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    base = Rotation.random(len(NAMES), random_state=seed) if start is None else start
    return np.stack([(Rotation.from_rotvec(axes * math.radians(degrees_per_frame * f)) * base).as_quat() for f in range(frames)])


def _angle_deg(a, b):
    return np.degrees((Rotation.from_quat(a).inv() * Rotation.from_quat(b)).magnitude())


def test_the_arm_joints_are_the_shoulders_to_the_hands():
    assert arm_joints(NAMES) == NAMES[2:]
    with pytest.raises(ValueError, match="no arm joints"):
        arm_joints(("Hips", "Head"))


@pytest.mark.parametrize(
    "options",
    [dict(min_follow=0.0), dict(min_follow=1.5), dict(follow_power=0), dict(smoothing_frames=2), dict(max_step_deg=0)],
)
def test_a_config_out_of_range_is_refused(options):
    with pytest.raises(ValueError, match="voice pacing"):
        VoicePacingConfig(joints=("Hand_L",), **options)


def test_at_the_voices_peak_the_arms_follow_the_model_exactly_and_other_joints_are_untouched():
    pacing = _pacing()
    pacing.push_log_energy(np.full(2 * 40, LOUD))  # steady loudness: level 1 throughout
    poses = _poses(30, degrees_per_frame=3.0)  # well under the step limit
    paced = pacing.pace(poses)
    np.testing.assert_allclose(np.abs(np.sum(paced * poses, axis=-1)), 1.0, atol=1e-12)
    np.testing.assert_array_equal(paced[:, :2], poses[:, :2])
    np.testing.assert_allclose(np.linalg.norm(paced, axis=-1), 1.0, atol=1e-12)


def test_in_a_pause_the_arms_nearly_hold_and_a_loud_onset_catches_up_no_faster_than_the_step_limit():
    pacing = _pacing()
    pacing.push_log_energy(np.concatenate([np.full(2 * 30, SILENT), np.full(2 * 34, LOUD)]))
    start = _poses(1)[0]
    far = (Rotation.from_rotvec([0.0, 0.0, math.radians(90.0)]) * Rotation.from_quat(start)).as_quat()
    first = pacing.pace(start[None])[0]  # where the arms are
    targets = np.repeat(far[None], 58, axis=0)
    paced = pacing.pace(targets)
    arm = slice(2, None)
    moved_in_pause = _angle_deg(first[arm], paced[23, arm])  # 24 frames of silence toward a 90 degree turn
    # min_follow 0.02 a frame: about 1 - 0.98^24 = 38 % of the way (frame 25's window reads the onset).
    assert np.all(moved_in_pause < 0.5 * 90.0) and np.all(moved_in_pause > 0.2 * 90.0)
    steps = np.array([_angle_deg(a[arm], b[arm]) for a, b in itertools.pairwise(paced)])
    assert steps.max() <= 8.0 * 1.05  # the step limit (nlerp: about, from below)
    assert np.all(_angle_deg(paced[-1, arm], far[arm]) < 1.0)  # the onset caught up


def test_the_off_hand_follows_a_middling_voice_more_slowly_and_the_speaker_picks_the_hand():
    def moved(speaker):
        pacing = _pacing()
        pacing.set_speaker(speaker, seed=0)
        # A voice at a steady 0.6 of its peak (after loud frames set the peak: the first
        # one read is frame 3's, the look-ahead).
        pacing.push_log_energy(np.concatenate([np.full(2 * 4, LOUD), np.full(2 * 30, LOUD + math.log(0.6))]))
        start = _poses(1)[0]
        turned = (Rotation.from_rotvec([0.0, math.radians(20.0), 0.0]) * Rotation.from_quat(start)).as_quat()
        pacing.pace(np.repeat(start[None], 4, axis=0))  # past the loud frames' smoothing window
        paced = pacing.pace(np.repeat(turned[None], 3, axis=0))
        return _angle_deg(start[[3, 7]], paced[-1, [3, 7]])  # the upper arms, left and right

    left, right = moved(speaker=0)  # even: right-handed, the left is the off hand
    assert right > 1.5 * left
    left, right = moved(speaker=1)
    assert left > 1.5 * right


def test_a_frame_before_its_loudness_is_refused():
    pacing = _pacing()
    pacing.push_log_energy(np.full(2 * 5, LOUD))  # 5 frames of loudness: levels for 2, ready 1
    assert pacing.frames_ready() == 1
    pacing.pace(_poses(1))
    with pytest.raises(RuntimeError, match="before its loudness"):
        pacing.pace(_poses(1))


def test_the_same_voice_in_any_pieces_gives_the_same_paced_frames():
    rng = np.random.default_rng(3)
    energy = np.log(np.abs(rng.standard_normal(2 * 200)) * 0.1 + 1e-6)
    poses = _poses(190, degrees_per_frame=4.0, seed=2)
    whole = _pacing()
    whole.push_log_energy(energy)
    reference = whole.pace(poses)
    pieces, out, fed, made = _pacing(), [], 0, 0
    while made < len(poses):
        take = int(rng.integers(1, 9))
        pieces.push_log_energy(energy[fed : fed + take])
        fed += take
        ready = min(pieces.frames_ready(), len(poses))
        if ready > made:
            count = int(rng.integers(1, ready - made + 1))
            out.append(pieces.pace(poses[made : made + count]))
            made += count
    np.testing.assert_array_equal(np.concatenate(out), reference)


# ------------------------------------------------------------ through the pipeline


def test_an_export_with_pacing_carries_it_and_a_model_without_has_none(paced_onnx_model, token_onnx_model):
    assert token_onnx_model.voice_pacing is None
    assert paced_onnx_model.voice_pacing is not None
    assert paced_onnx_model.voice_pacing.joints == arm_joints(paced_onnx_model.layout.skeleton.names)
    assert paced_onnx_model.voice_pacing.reach_frames <= paced_onnx_model.lookahead_frames


def test_a_model_whose_pacing_reaches_past_its_look_ahead_is_refused(paced_onnx_model, tmp_path):
    import onnx

    from gesturestream.models.speech.onnx_model import ModelLoadError, OnnxGestureModel

    for name in ("encoder.onnx", "decoder_step.onnx"):
        graph = onnx.load(str(paced_onnx_model.directory / name))
        entry = next(p for p in graph.metadata_props if p.key == "gesturestream")
        meta = json.loads(entry.value)
        meta["voice_pacing"]["lookahead_frames"] = meta["lookahead_frames"]  # + smoothing's half: past it
        entry.value = json.dumps(meta)
        onnx.save(graph, str(tmp_path / name))
    with pytest.raises(ModelLoadError, match="voice pacing reaches"):
        OnnxGestureModel.load(tmp_path)


def _hand_speed(model, frames):
    from gesturestream.models.motion.skeleton import forward_kinematics
    from gesturestream.training.voice_coupling import hand_joints, hand_speed

    translations = np.stack([f.translations for f in frames])
    rotations = np.stack([f.rotations for f in frames])
    positions, _ = forward_kinematics(model.layout.skeleton.parents, translations, rotations)
    return hand_speed(positions, model.fps, hand_joints(model.layout.skeleton.names))


def test_paced_hands_slow_down_in_the_pauses_of_speech_and_move_in_it(paced_onnx_model, token_onnx_model, word_vectors):
    """The shipped fixture (a synthetic voice, a pause from 8.5 s), the same decoder with
    and without pacing: in the pause the paced hands are far slower than the unpaced
    ones (measured 0.30x), and faster in speech than in the pause (1.5x; the tiny
    model's jittery motion is slowed in speech too, 0.44x)."""
    from gesturestream.models.speech.pipeline import generate_offline
    from gesturestream.tools.commands.generate import read_speech_float
    from tests.conftest import FIXTURES

    samples, rate = read_speech_float(FIXTURES / "speech_hello.wav")
    speeds = {}
    for label, model in (("paced", paced_onnx_model), ("unpaced", token_onnx_model)):
        frames = generate_offline(model, word_vectors, samples, rate, (), speaker=0, seed=0)
        speeds[label] = _hand_speed(model, frames)
    pause = slice(round(8.7 * 30), None)
    speech = slice(round(2.2 * 30), round(6.8 * 30))
    assert speeds["paced"][pause].mean() < 0.5 * speeds["unpaced"][pause].mean()
    assert speeds["paced"][speech].mean() > 1.2 * speeds["paced"][pause].mean()


def test_the_evaluations_offline_takes_are_paced_as_a_session_paces_them(paced_onnx_model, token_onnx_model, tiny_token_model):
    """`gesturestream evaluate STORE` generates held-out takes from the store's features,
    not through a session: with a paced model it paces them from the features' own
    log energy, so its figures are of what a session serves. The same decoder's frames
    with and without: the arms differ, every other joint is the same."""
    from gesturestream.models.dataset.feature_store import FeatureStore
    from gesturestream.training.data import TrainingData
    from gesturestream.training.evaluate import generate

    data = TrainingData(FeatureStore(tiny_token_model["store"]), "validation")
    take = data.takes[0]
    frames = take.motion.shape[0]
    features = data.features(take, 0, frames)
    paced = generate(paced_onnx_model, features, take.speaker, 0, frames)
    unpaced = generate(token_onnx_model, features, take.speaker, 0, frames)
    arms = [paced_onnx_model.layout.skeleton.names.index(j) for j in paced_onnx_model.voice_pacing.joints]
    others = [j for j in range(len(paced_onnx_model.layout.skeleton.names)) if j not in arms]
    np.testing.assert_array_equal(paced.rotations[:, others], unpaced.rotations[:, others])
    assert np.abs(paced.rotations[:, arms] - unpaced.rotations[:, arms]).max() > 1e-3
