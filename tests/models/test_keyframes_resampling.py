"""Keyframe interpolation (against scipy) and chunk-invariant resampling."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from gesturestream.models.motion.keyframes import Keyframe, KeyframeInterpolator
from gesturestream.models.speech.audio_features import StreamingResampler

pytestmark = pytest.mark.unit


def _run(interpolator, roots, rotations, total):
    out_root, out_rot = [], []
    for k in range(len(roots)):
        root, rot = interpolator.push(Keyframe(roots[k], rotations[k]))
        out_root.append(root)
        out_rot.append(rot)
    root, rot = interpolator.finish(total)
    return np.concatenate([*out_root, root]), np.concatenate([*out_rot, rot])


def _hermite(t):
    return t**3 - 2 * t**2 + t, -(t**3) + 2 * t**2  # h10; h01 + h11


def test_frames_between_keyframes_follow_the_hermite_curve_written_with_scipy():
    """The curve, computed independently with scipy's rotation vectors: frame k*interval+s
    is q_k * exp(h10(t) log(q_k-1^-1 q_k) + (h01 + h11)(t) log(q_k^-1 q_k+1)); the root the
    same Hermite in R^3; the first segment Slerp (no key before it)."""
    rng = np.random.default_rng(0)
    joints, interval, keys = 5, 5, 7
    rotations = Rotation.random(keys * joints, random_state=rng).as_quat().reshape(keys, joints, 4)
    roots = rng.normal(size=(keys, 3)) * 10
    interpolator = KeyframeInterpolator(interval)
    total = (keys - 1) * interval + 3
    root, rot = _run(interpolator, roots, rotations, total)
    assert root.shape == (total, 3) and rot.shape == (total, joints, 4) and interpolator.frames_out == total
    for frame in range((keys - 1) * interval):
        k, step = divmod(frame, interval)
        t = step / interval
        h_in, h_step = _hermite(t)
        root_in = roots[k] - roots[k - 1] if k else roots[1] - roots[0]
        np.testing.assert_allclose(root[frame], roots[k] + h_in * root_in + h_step * (roots[k + 1] - roots[k]), atol=1e-9)
        for joint in range(joints):
            here = Rotation.from_quat(rotations[k, joint])
            step_out = (here.inv() * Rotation.from_quat(rotations[k + 1, joint])).as_rotvec()
            step_in = (Rotation.from_quat(rotations[k - 1, joint]).inv() * here).as_rotvec() if k else step_out
            expected = (here * Rotation.from_rotvec(h_in * step_in + h_step * step_out)).as_quat()
            assert abs(abs(np.dot(rot[frame, joint], expected)) - 1) < 1e-9
            if k == 0:  # the first segment is Slerp
                slerped = Slerp([0, 1], Rotation.from_quat([rotations[0, joint], rotations[1, joint]]))([t]).as_quat()[0]
                assert abs(abs(np.dot(rot[frame, joint], slerped)) - 1) < 1e-9
    # Past the last keyframe: held.
    np.testing.assert_allclose(rot[-3:], np.broadcast_to(rotations[-1], (3, joints, 4)))


def test_constant_angular_velocity_is_slerp_and_the_velocity_is_continuous_at_keyframes():
    rng = np.random.default_rng(1)
    axis_angle = rng.normal(size=(3, 3)) * 0.3  # per keyframe, three joints
    start = Rotation.random(3, random_state=rng)
    keys = 6
    steady = np.stack([(start * Rotation.from_rotvec(axis_angle * k)).as_quat() for k in range(keys)])
    roots = np.outer(np.arange(keys), [1.0, 2.0, 3.0])
    root, rot = _run(KeyframeInterpolator(4), roots, steady, (keys - 1) * 4 + 1)
    for frame in range(len(rot)):
        expected = (start * Rotation.from_rotvec(axis_angle * frame / 4)).as_quat()
        assert np.all(np.abs(np.abs(np.sum(rot[frame] * expected, axis=-1)) - 1) < 1e-9)
    np.testing.assert_allclose(root, np.outer(np.arange(len(root)) / 4, [1.0, 2.0, 3.0]), atol=1e-12)
    # Random keys at a fine interval: the step into a keyframe and the step out of it
    # agree to first order (Slerp's differ by the whole change of the key-to-key step).
    fine = 400
    randoms = Rotation.random(5, random_state=rng).as_quat()[:, None]
    _, curve = _run(KeyframeInterpolator(fine), np.zeros((5, 3)), randoms, 4 * fine + 1)
    for k in (2, 3):
        into = (Rotation.from_quat(curve[k * fine - 1, 0]).inv() * Rotation.from_quat(curve[k * fine, 0])).as_rotvec()
        out = (Rotation.from_quat(curve[k * fine, 0]).inv() * Rotation.from_quat(curve[k * fine + 1, 0])).as_rotvec()
        change = np.linalg.norm(out - into) / np.linalg.norm(into)
        assert change < 0.02, change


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
