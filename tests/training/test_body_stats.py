"""The body statistics of `gesturestream evaluate` (training/body_stats.py) on real talking
capture (the BEAT fixture) and on what the keyframe interpolation and the corpus's
gesture layer make of it: each figure tells apart the motion a viewer would tell apart."""

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.keyframes import Keyframe, KeyframeInterpolator
from gesturestream.training.body_stats import body_stats, bvh_body_stats, hand_heights, pair_correlation

pytestmark = pytest.mark.unit

REFERENCE = Path(__file__).parents[1] / "fixtures" / "beat_scott_talking_20s.bvh"


@pytest.fixture(scope="module")
def reference():
    motion = read_bvh(REFERENCE)
    return motion.skeleton, motion.local_translations(), motion.local_rotations(), motion.fps


def test_a_real_talking_body_meets_the_issues_bars(reference):
    stats = bvh_body_stats(REFERENCE)
    assert stats["hand_raised_share"] >= 0.35
    assert stats["elbow_flexion_deg"] >= 50
    assert stats["hand_spread"] >= 0.3
    assert stats["left_right_height_r"] <= 0.6
    assert stats["one_hand_alone_share"] >= 0.1
    assert stats["head_vs_chest_p95_deg"] >= 8
    assert stats["chest_speed_deg_s"] >= 5
    assert stats["phase_lock"] <= 1.3
    assert stats["zero_elbow_accel_share"] <= 0.2


def test_a_still_a_pose_fails_them(reference):
    skeleton, translations, rotations, fps = reference
    still = np.broadcast_to(rotations[:1], rotations.shape).copy()
    stats = body_stats(skeleton, translations, still, fps).as_dict()
    assert stats["hand_spread"] < 1e-6 and stats["chest_speed_deg_s"] < 1e-6 and stats["head_vs_chest_p95_deg"] < 1e-3
    # The same take with the hands swapped in time: heights of the two hands move together.
    mirrored = rotations.copy()
    names = list(skeleton.names)
    for left, right in (("LeftArm", "RightArm"), ("LeftForeArm", "RightForeArm")):
        flip = Rotation.from_quat(rotations[:, names.index(right)]).as_quat() * [1, -1, -1, 1]
        mirrored[:, names.index(left)] = flip
    together = body_stats(skeleton, translations, mirrored, fps).as_dict()
    assert together["left_right_height_r"] > 0.9


def _rekeyed(rotations, translations, interval, curve):
    keys = range(0, (len(rotations) - 1) // interval * interval + 1, interval)
    if curve == "slerp":
        out = np.empty_like(rotations[: keys[-1] + 1])
        for joint in range(rotations.shape[1]):
            spline = Slerp(list(keys), Rotation.from_quat(rotations[list(keys), joint]))
            out[:, joint] = spline(np.arange(keys[-1] + 1)).as_quat()
        return translations[: keys[-1] + 1], out
    interpolator = KeyframeInterpolator(interval)
    parts = [interpolator.push(Keyframe(translations[k, 0], rotations[k]))[1] for k in keys]
    return translations[: keys[-1] + 1], np.concatenate(parts)


def test_keyframes_every_five_frames_show_the_grid_and_the_hermite_curve_hides_most_of_it(reference):
    skeleton, translations, rotations, fps = reference
    # A keyframe every 5 frames, as served (here 15 fps capture: 3 keyframes a second, coarser
    # than the 6 served; at 3 frames the Hermite curve has a zero-acceleration frame at t = 2/3).
    raw = body_stats(skeleton, translations, rotations, fps)
    slerped = body_stats(skeleton, *_rekeyed(rotations, translations, 5, "slerp"), fps)
    served = body_stats(skeleton, *_rekeyed(rotations, translations, 5, "served"), fps)
    assert raw.phase_lock < 1.2 and raw.zero_elbow_accel_share < 0.05
    assert slerped.zero_elbow_accel_share > 0.5 and slerped.phase_lock > 1.8
    assert served.zero_elbow_accel_share < 0.1 and served.phase_lock < slerped.phase_lock - 0.3


def test_pair_correlation_tells_the_same_motion_from_another(reference):
    skeleton, translations, rotations, _ = reference
    heights = hand_heights(skeleton, translations, rotations)
    assert pair_correlation(heights, heights) == pytest.approx(1.0)
    shifted = np.roll(heights, 90, axis=0)  # 6 s later
    assert pair_correlation(heights, shifted) < 0.5


def test_jerk_is_compared_at_one_rate(reference):
    """The same take at 15 fps and interpolated to 30 (scipy's Slerp, frames between):
    its jerk at its own rate differs by far more than its jerk taken at 15 fps, which is
    what the table compares against the BEAT reference (15 fps)."""
    skeleton, translations, rotations, fps = reference
    assert fps == 15
    frames = len(rotations)
    doubled = np.empty((2 * frames - 1, *rotations.shape[1:]))
    times = np.arange(2 * frames - 1) / 2
    for joint in range(rotations.shape[1]):
        doubled[:, joint] = Slerp(np.arange(frames), Rotation.from_quat(rotations[:, joint]))(times).as_quat()
    doubled_translations = np.repeat(translations, 2, axis=0)[: 2 * frames - 1]
    at_15 = body_stats(skeleton, translations, rotations, fps)
    at_30 = body_stats(skeleton, doubled_translations, doubled, 2 * fps)
    assert at_15.hand_jerk_at_15_fps == at_15.hand_jerk
    assert abs(at_30.hand_jerk_at_15_fps / at_15.hand_jerk_at_15_fps - 1) < 0.01  # the same frames
    assert at_30.hand_jerk > 1.5 * at_30.hand_jerk_at_15_fps  # Slerp's kinks at 30 fps
