"""Coordinate conventions: a change of basis applied to local transforms must equal the
same change applied to the global pose (the whole skeleton moves rigidly)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.motion.bvh import read_bvh
from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.rotations import matrix_to_quat
from gesturestream.models.motion.skeleton import forward_kinematics

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("name", ["authored", "unreal", "unity"])
def test_converted_local_pose_gives_converted_global_pose(name, bandai_clip):
    convention = CONVENTIONS[name]
    motion = read_bvh(bandai_clip)
    translations, rotations = motion.local_translations(), motion.local_rotations()
    positions, _ = forward_kinematics(motion.skeleton.parents, translations, rotations)
    converted_positions, _ = forward_kinematics(
        motion.skeleton.parents, convention.convert_locations(translations), convention.convert_rotations(rotations)
    )
    np.testing.assert_allclose(converted_positions, convention.convert_locations(positions), atol=1e-9)


def test_rotation_conjugation_matches_scipy():
    rotations = Rotation.random(100, random_state=1)
    for convention in CONVENTIONS.values():
        expected = convention.basis @ rotations.as_matrix() @ convention.basis.T
        converted = convention.convert_rotations(rotations.as_quat())
        ours = Rotation.from_quat(converted).as_matrix()
        np.testing.assert_allclose(ours, expected, atol=1e-12)
        if convention.name != "authored":  # passed through as given
            # The closed form gives the matrix route's quaternion, sign included (w >= 0).
            np.testing.assert_allclose(converted, matrix_to_quat(expected), atol=1e-12)


def test_axes_units_and_handedness():
    up = np.array([0.0, 100.0, 0.0])  # one metre up, authored (cm, Y up)
    np.testing.assert_allclose(CONVENTIONS["unreal"].convert_locations(up), [0, 0, 100])
    np.testing.assert_allclose(CONVENTIONS["unity"].convert_locations(up), [0, 1, 0])
    assert np.linalg.det(CONVENTIONS["unreal"].basis) == -1
    assert np.linalg.det(CONVENTIONS["unity"].basis) == -1
    assert CONVENTIONS["unreal"].describe() == {"coordinates": "unreal", "units": "cm", "up_axis": "Z", "handedness": "left"}
    assert CONVENTIONS["unity"].describe()["units"] == "m"


@pytest.mark.parametrize("frame_format", ["livelink", "livelink-euler", "arrays"])
@pytest.mark.parametrize("coordinates", ["authored", "unreal", "unity"])
def test_frames_made_together_equal_frames_made_one_at_a_time(frame_format, coordinates, bandai_clip):
    """Sessions frame a keyframe's worth of poses in one call; the bytes must not change."""
    from gesturestream.protocol.codec import encode_json
    from gesturestream.server.framer import Framer

    motion = read_bvh(bandai_clip)
    translations, rotations = motion.local_translations()[:7], motion.local_rotations()[:7]
    framer = Framer(motion.skeleton, frame_format, "wxyz", coordinates)
    together = framer.frames(list(range(7)), [n / 30 for n in range(7)], translations, rotations)
    for n, message in enumerate(together):
        alone = framer.frame(n, n / 30, translations[n], rotations[n])
        assert encode_json(message.to_wire()) == encode_json(alone.to_wire())
