"""Video-driven skeleton without video: the bundled capture through forward kinematics
gives MediaPipe-layout landmarks (tests/landmark_helpers.py); retargeted onto the same
skeleton (models/pose/retarget.py) and filtered (models/pose/filters.py), it must come
back near the capture. Errors and the filters' lag are printed, bounded and reported in
the issue note."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.motion.humanoid import MAP_DIR, HumanoidMap, Retarget
from gesturestream.models.motion.skeleton import forward_kinematics
from gesturestream.models.pose.filters import WEIGHTED_MEAN_DELAY_FRAMES, OneEuro, PoseFilter, PoseFilterSettings, WeightedMean
from gesturestream.models.pose.retarget import L, LandmarkRetarget
from tests.landmark_helpers import synthetic_landmarks

FPS = 30.0


def _track(retarget, landmarks, visibility=None, filtered=False):
    tracker = LandmarkRetarget(retarget)
    pose_filter = PoseFilter() if filtered else None
    translations, rotations = [], []
    for frame in range(len(landmarks)):
        seen = np.ones(len(L)) if visibility is None else visibility[frame]
        t, q = tracker.pose(landmarks[frame], seen, 1 / FPS)
        if pose_filter is not None:
            q, _ = pose_filter(q, t[0], 1 / FPS)
        translations.append(t)
        rotations.append(q)
    return np.array(translations), np.array(rotations)


def _errors(retarget, clip, translations, rotations):
    """Mapped joints: position error (cm, hips-relative) and world rotation error (degrees)."""
    skeleton = retarget.skeleton
    translations = translations.copy()
    translations[:, : retarget.joints[0] + 1] = clip.translations[:, : retarget.joints[0] + 1]  # same hips place
    ours, our_world = forward_kinematics(skeleton.parents, translations, rotations)
    theirs, their_world = forward_kinematics(skeleton.parents, clip.translations, clip.rotations)
    position_cm = np.linalg.norm(ours[:, retarget.joints] - theirs[:, retarget.joints], axis=-1)
    a = Rotation.from_quat(our_world[:, retarget.joints].reshape(-1, 4))
    b = Rotation.from_quat(their_world[:, retarget.joints].reshape(-1, 4))
    rotation_deg = np.degrees((a * b.inv()).magnitude()).reshape(position_cm.shape)
    return position_cm, rotation_deg


def _jerk(positions):
    return float(np.abs(np.diff(positions, n=3, axis=0)).mean())


@pytest.mark.unit
def test_the_capture_through_landmarks_and_back_stays_near_the_capture(library, bandai, capsys):
    report = []
    for name in ("wave_right_hand", "bow", "call", "guide"):
        clip = library.clips[name]
        translations, rotations = _track(bandai, synthetic_landmarks(bandai, clip.translations, clip.rotations))
        position_cm, rotation_deg = _errors(bandai, clip, translations, rotations)
        report.append((name, position_cm.mean(), position_cm.max(), rotation_deg.mean()))
        assert position_cm.mean() < 1.5 and position_cm.max() < 8.0, name
        assert rotation_deg.mean() < 15.0, name
        # the bones the landmarks pin down fully: hands (wrist + fingers) and upper arms (the
        # clips' elbows stay bent; a straight leg's twist is not in any landmark)
        for bone in ("LeftHand", "RightHand", "LeftUpperArm", "RightUpperArm"):
            assert rotation_deg[:, bandai.bones.index(bone)].mean() < 6.0, (name, bone)
    with capsys.disabled():
        for name, mean_cm, max_cm, mean_deg in report:
            print(f"\n  {name}: position {mean_cm:.2f} cm mean, {max_cm:.2f} max; rotation {mean_deg:.1f} deg mean")


@pytest.mark.unit
def test_noise_dropouts_and_another_body_size_stay_bounded_and_the_filters_smooth(library, bandai, capsys):
    clip = library.clips["call"]
    clean = synthetic_landmarks(bandai, clip.translations, clip.rotations)
    rng = np.random.default_rng(5)
    noisy = clean * 1.15 + rng.normal(0.0, 0.015, clean.shape)  # 15 % taller, 1.5 cm noise per axis
    visibility = np.ones((len(clean), len(L)))
    lost = rng.random(len(clean)) < 0.1  # one frame in ten the right wrist is not seen
    visibility[lost, L["right_wrist"]] = 0.0
    raw = _track(bandai, noisy, visibility)
    smooth = _track(bandai, noisy, visibility, filtered=True)
    hand = bandai.skeleton.names.index("Hand_R")
    raw_cm, raw_deg = _errors(bandai, clip, *raw)
    smooth_cm, smooth_deg = _errors(bandai, clip, *smooth)
    raw_positions = forward_kinematics(bandai.skeleton.parents, *raw)[0][:, hand]
    smooth_positions = forward_kinematics(bandai.skeleton.parents, *smooth)[0][:, hand]
    true_positions = forward_kinematics(bandai.skeleton.parents, clip.translations, clip.rotations)[0][:, hand]
    assert smooth_cm.mean() < 4.0 and raw_cm.mean() < 5.0
    assert _jerk(smooth_positions) < 0.3 * _jerk(raw_positions)  # the jitter goes
    # The lag: the shift that best lines the filtered hand up with the true one.
    shifts = range(0, 12)
    misfit = [np.linalg.norm(smooth_positions[s:] - true_positions[: len(true_positions) - s], axis=-1).mean() for s in shifts]
    lag_frames = int(np.argmin(misfit))
    assert lag_frames <= 6  # 200 ms at 30 fps
    with capsys.disabled():
        jerks = f"hand jerk {_jerk(raw_positions):.3f} -> {_jerk(smooth_positions):.3f} cm/frame^3"
        lag = f"lag {lag_frames} frames ({1000 * lag_frames / FPS:.0f} ms)"
        print(f"\n  noisy call: position {raw_cm.mean():.2f} -> {smooth_cm.mean():.2f} cm mean, rotation "
              f"{raw_deg.mean():.1f} -> {smooth_deg.mean():.1f} deg; {jerks}; {lag}")  # fmt: skip


@pytest.mark.unit
def test_a_bone_that_is_lost_glides_to_rest_and_never_jumps(library, bandai):
    clip = library.clips["wave_right_hand"]
    landmarks = synthetic_landmarks(bandai, clip.translations, clip.rotations)
    visibility = np.ones((len(landmarks), len(L)))
    visibility[60:, L["right_elbow"]] = 0.0  # the right arm vanishes from frame 60 on
    _, rotations = _track(bandai, landmarks, visibility)
    upper_arm = bandai.skeleton.names.index("UpperArm_R")
    local = Rotation.from_quat(rotations[:, upper_arm])
    steps = np.degrees((local[1:] * local[:-1].inv()).magnitude())
    # no faster than the tracked arm itself moved before it was lost: a glide, not a jump
    assert steps[59:].max() <= steps[:59].max()
    rest = Rotation.from_quat(library.rest_rotations[upper_arm])
    to_rest = np.degrees((local * rest.inv()).magnitude())
    assert to_rest[-1] < 0.2 * to_rest[60]  # most of the way home after 4 s


@pytest.mark.unit
def test_left_and_right_are_not_mirrored(library, bandai):
    clip = library.clips["wave_right_hand"]
    translations, rotations = _track(bandai, synthetic_landmarks(bandai, clip.translations, clip.rotations))
    names = bandai.skeleton.names
    positions, _ = forward_kinematics(bandai.skeleton.parents, translations, rotations)
    head = positions[:, names.index("Head"), 1]
    assert (positions[:, names.index("Hand_R"), 1] > head).any()
    assert not (positions[:, names.index("Hand_L"), 1] > head).any()


# ------------------------------------------------------------------ the filters


@pytest.mark.unit
def test_the_one_euro_filter_with_no_speed_term_is_the_first_order_low_pass():
    dt, cutoff = 1 / 30, 2.0
    alpha = 1.0 / (1.0 + 1.0 / (2 * np.pi * cutoff) / dt)
    euro = OneEuro(min_cutoff_hz=cutoff, beta=0.0)
    signal = np.sin(np.linspace(0, 6, 60))[:, None] * [1.0, -2.0]
    expected = signal[0].copy()
    assert np.allclose(euro(signal[0], dt), expected)
    for sample in signal[1:]:
        expected = expected + alpha * (sample - expected)
        assert np.allclose(euro(sample, dt), expected)


@pytest.mark.unit
def test_the_weighted_mean_is_equation_3_11_and_its_delay_two_thirds_of_a_frame():
    mean = WeightedMean()
    x = np.array([1.0, 4.0, 2.0, 8.0])
    out = [float(mean(np.array(v))) for v in x]
    assert out[2] == pytest.approx((3 * 2 + 2 * 4 + 1 * 1) / 6) and out[3] == pytest.approx((3 * 8 + 2 * 2 + 4) / 6)
    assert pytest.approx(2 / 3) == WEIGHTED_MEAN_DELAY_FRAMES


@pytest.mark.unit
def test_quaternions_are_filtered_across_the_sign_flip():
    """q and -q are one rotation: inputs that flip sign every frame filter to a smooth,
    unit result, not through zero."""
    pose_filter = PoseFilter()
    angles = np.linspace(0, 1.0, 40)
    outputs = []
    for index, angle in enumerate(angles):
        q = Rotation.from_euler("y", angle).as_quat()[None]
        q = -q if index % 2 else q
        out, _ = pose_filter(q, np.zeros(3), 1 / 30)
        outputs.append(Rotation.from_quat(out[0]).as_euler("xyz")[1])
        assert np.linalg.norm(out[0]) == pytest.approx(1.0)
    assert np.all(np.diff(outputs) > -1e-9) and outputs[-1] == pytest.approx(1.0, abs=0.15)


# ------------------------------------------------------------------ the pose source over a socket


@pytest.mark.sockets
async def test_a_pose_session_streams_the_retargeted_filtered_landmarks(library, bandai):
    import asyncio
    import json

    from gesturestream.protocol import client as messages
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig
    from gesturestream.server.framer import Framer
    from gesturestream.tools.client.run import run_session
    from tests.conftest import scaled

    clip = library.clips["call"]
    landmarks = synthetic_landmarks(bandai, clip.translations[:45], clip.rotations[:45])
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    try:

        async def send(connection, ready):
            await connection.send({"type": "landmarks", "time_s": 0.0, "points": [[0, 0, 0]] * 5})  # refused, not fatal
            for frame, points in enumerate(landmarks):
                root = [0.01 * frame, -0.002 * frame, 0.0]  # walking to the picture's right, rising a little
                await connection.send(messages.landmarks(np.round(points, 5).tolist(), frame / FPS, root_m=root))
                await asyncio.sleep(1 / FPS)
            await connection.send(messages.end())

        start = messages.start(source="pose", format="livelink", filter_min_cutoff_hz=1.5)
        result = await asyncio.wait_for(run_session(f"ws://127.0.0.1:{server.ws_port}/", start, send), scaled(30))
    finally:
        await server.stop()
    assert [e["code"] for e in result.errors] == ["invalid_message"]
    assert result.end["reason"] == "client_end" and result.end["dropped"] == 0
    assert result.ready["source"] == "pose" and result.ready["skeleton"]["names"] == list(library.skeleton.names)
    assert len(result.frames) == len(landmarks)
    # what the same retarget and filter give offline, through the same framer
    tracker, pose_filter = LandmarkRetarget(bandai), PoseFilter(PoseFilterSettings(min_cutoff_hz=1.5))
    framer = Framer(library.skeleton, "livelink", "xyzw", "authored")
    times = [round(frame / FPS, 6) for frame in range(len(landmarks))]  # as sent
    for frame, (points, received) in enumerate(zip(landmarks, result.frames, strict=True)):
        step = 1 / FPS if frame == 0 else times[frame] - times[frame - 1]
        t, q = tracker.pose(np.round(points, 5), np.ones(len(L)), step, np.array([0.01 * frame, -0.002 * frame, 0.0]))
        hips = bandai.joints[0]
        q, t[hips] = pose_filter(q, t[hips], step)
        expected = json.loads(json.dumps(framer.frame(frame, times[frame], t, q).to_wire()))
        assert received["joints"] == expected["joints"], frame


@pytest.mark.unit
def test_the_genea_skeleton_takes_landmarks_too():
    """The GENEA 2022 skeleton (T-pose bind pose, folded spine and twist bones): moderate
    turns of its limbs through landmarks and back. (A bend spread over its four spine
    joints comes back as the hips-to-shoulders turn shared halfway, not joint by joint.)"""
    from gesturestream.models.motion.bvh import read_bvh
    from tests.conftest import GENEA_SKELETON

    skeleton = read_bvh(GENEA_SKELETON).skeleton
    identity = np.tile([0.0, 0.0, 0.0, 1.0], (skeleton.joint_count, 1))
    genea = Retarget(skeleton, HumanoidMap.load(MAP_DIR / "genea-2022.json"), skeleton.offsets, identity)
    rng = np.random.default_rng(11)
    frames = 20
    rotations = np.tile(identity, (frames, 1, 1))
    for name in ("b_l_arm", "b_r_arm", "b_l_forearm", "b_r_forearm", "b_l_upleg", "b_r_leg"):
        rotations[:, skeleton.names.index(name)] = Rotation.from_rotvec(rng.normal(0, 0.35, (frames, 3))).as_quat()
    translations = np.broadcast_to(skeleton.offsets, (frames, skeleton.joint_count, 3)).copy()
    landmarks = synthetic_landmarks(genea, translations, rotations)
    tracker = LandmarkRetarget(genea)
    ours = np.array([tracker.pose(points, np.ones(len(L)), 1 / FPS)[1] for points in landmarks])
    got, _ = forward_kinematics(skeleton.parents, translations, ours)
    want, _ = forward_kinematics(skeleton.parents, translations, rotations)
    wrists = [skeleton.names.index(n) for n in ("b_l_wrist", "b_r_wrist", "b_head", "b_l_foot", "b_r_foot")]
    error_cm = np.linalg.norm(got[:, wrists] - want[:, wrists], axis=-1)
    assert error_cm.mean() < 3.0 and error_cm.max() < 10.0, error_cm.max()


@pytest.mark.unit
def test_degenerate_landmarks_give_a_finite_pose_not_a_failure(bandai):
    """All points at one place, or on one line (found by the fuzzer): no direction to
    follow, so the bones count as unseen and hold the rest pose; never a NaN frame."""
    tracker = LandmarkRetarget(bandai)
    for points in (np.zeros((len(L), 3)), np.linspace(0, 1, len(L))[:, None] * [1.0, 0.0, 0.0]):
        _, rotations = tracker.pose(points, np.ones(len(L)), 1 / FPS)
        assert np.isfinite(rotations).all()
        assert np.allclose(np.linalg.norm(rotations, axis=-1), 1.0)


@pytest.mark.unit
def test_the_body_moves_by_the_root_offset(library, bandai):
    """The capture's own hips path, given as the root offset (MediaPipe axes, metres from
    where it began), moves the retargeted hips the same way."""
    clip = library.clips["guide"]
    landmarks = synthetic_landmarks(bandai, clip.translations, clip.rotations)
    positions = forward_kinematics(bandai.skeleton.parents, clip.translations, clip.rotations)[0]
    hips = bandai.joints[0]
    moved = (positions[:, hips] - positions[0, hips]) @ bandai.basis / 100.0  # left, up, forward, metres
    root_m = np.stack([moved[:, 0], -moved[:, 1], -moved[:, 2]], axis=1)  # MediaPipe: x = left, y down, z away
    tracker = LandmarkRetarget(bandai)
    ours = []
    for points, root in zip(landmarks, root_m, strict=True):
        t, q = tracker.pose(points, np.ones(len(L)), 1 / FPS, root)
        ours.append(forward_kinematics(bandai.skeleton.parents, t[None], q[None])[0][0, hips])
    ours = np.array(ours)
    assert np.abs(moved).max() > 0.05  # the clip does move
    assert np.linalg.norm((ours - ours[0]) - (positions[:, hips] - positions[0, hips]), axis=-1).max() < 0.5  # cm


@pytest.mark.unit
def test_the_solver_filters_a_long_gap_as_half_a_second(library, bandai):
    """One solver for pose sessions and `track` without a server (models/pose_retarget.
    PoseSolver): a gap in the video (a lost detection, a paused camera) is filtered as a
    0.5 s step, so 10 s or 0.5 s of gap give the same frame and a shorter one does not."""
    from gesturestream.models.pose.retarget import PoseSolver

    clip = library.clips["call"]
    landmarks = synthetic_landmarks(bandai, clip.translations[:12], clip.rotations[:12])
    seen = np.ones(len(L))

    def after_gap(gap_s):
        solver = PoseSolver(bandai, 1 / FPS)
        for frame in range(10):
            solver.solve(landmarks[frame], seen, frame / FPS)
        assert solver.last_time_s == pytest.approx(9 / FPS)
        return solver.solve(landmarks[11], seen, 9 / FPS + gap_s)[1]

    np.testing.assert_array_equal(after_gap(10.0), after_gap(0.5))
    assert np.abs(after_gap(0.1) - after_gap(0.5)).max() > 1e-3
