"""Keyframe Slerp interpolation (against scipy) and chunk-invariant resampling."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gesturestream.models.audio_features import StreamingResampler
from gesturestream.models.keyframes import Keyframe, KeyframeInterpolator


def test_frames_between_keyframes_are_slerp_and_lerp():
    rng = np.random.default_rng(0)
    joints, interval, keys = 5, 5, 7
    rotations = Rotation.random(keys * joints, random_state=rng).as_quat().reshape(keys, joints, 4)
    roots = rng.normal(size=(keys, 3)) * 10
    interpolator = KeyframeInterpolator(interval)
    out_root, out_rot = [], []
    for k in range(keys):
        root, rot = interpolator.push(Keyframe(roots[k], rotations[k]))
        out_root.append(root)
        out_rot.append(rot)
    total = (keys - 1) * interval + 3
    root, rot = interpolator.finish(total)
    out_root.append(root)
    out_rot.append(rot)
    root, rot = np.concatenate(out_root), np.concatenate(out_rot)
    assert root.shape == (total, 3) and rot.shape == (total, joints, 4) and interpolator.frames_out == total
    for frame in range((keys - 1) * interval):
        k, step = divmod(frame, interval)
        t = step / interval
        np.testing.assert_allclose(root[frame], roots[k] + t * (roots[k + 1] - roots[k]), atol=1e-12)
        for joint in range(joints):
            expected = Slerp([0, 1], Rotation.from_quat([rotations[k, joint], rotations[k + 1, joint]]))([t]).as_quat()[0]
            assert abs(abs(np.dot(rot[frame, joint], expected)) - 1) < 1e-9
    # Past the last keyframe: held.
    np.testing.assert_allclose(rot[-3:], np.broadcast_to(rotations[-1], (3, joints, 4)))


def test_finish_before_any_keyframe_is_an_error():
    with pytest.raises(RuntimeError):
        KeyframeInterpolator(5).finish(10)


@pytest.mark.parametrize("in_rate", [8000, 22050, 44100, 48000, 16000])
def test_resampling_is_identical_for_any_chunking(in_rate):
    rng = np.random.default_rng(in_rate)
    samples = (0.1 * rng.normal(size=in_rate * 2)).astype(np.float32)

    def run(sizes):
        resampler = StreamingResampler(in_rate, 16000)
        out, position = [], 0
        for size in sizes:
            out.append(resampler.push(samples[position : position + size]))
            position += size
        out.append(resampler.push(samples[position:]))
        out.append(resampler.finish())
        return np.concatenate(out)

    whole = run([])
    assert abs(whole.size - 32000) <= 1
    np.testing.assert_array_equal(run(list(rng.integers(1, 20000, size=30))), whole)
    np.testing.assert_array_equal(run([1] * 200 + [3] * 100), whole)
