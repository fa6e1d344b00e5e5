"""BVH read/write and forward kinematics on real motion capture, cross-checked with the
independent bvhio parser from PyPI."""

from pathlib import Path

import bvhio
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gesturestream.models.motion import rotations as rot
from gesturestream.models.motion.bvh import BvhError, BvhMotion, format_bvh, parse_bvh, read_bvh, write_bvh
from gesturestream.models.motion.skeleton import Skeleton, complete_animation, forward_kinematics
from tests.conftest import BANDAI_CLIPS, GENEA_SKELETON

pytestmark = pytest.mark.unit

TOLERANCE_CM = 1e-3


def bvhio_global_positions(path: Path, frames: list[int]) -> np.ndarray:
    root = bvhio.readAsHierarchy(str(path))
    result = []
    for frame in frames:
        root.loadPose(frame)
        result.append([list(joint.PositionWorld) for joint, _, _ in root.layout()])
    return np.asarray(result)


def our_global_positions(motion: BvhMotion) -> np.ndarray:
    positions, _ = forward_kinematics(motion.skeleton.parents, motion.local_translations(), motion.local_rotations())
    return positions


@pytest.mark.parametrize("path", BANDAI_CLIPS, ids=lambda p: p.stem)
def test_round_trip_keeps_every_value(path, tmp_path):
    motion = read_bvh(path)
    out = tmp_path / "copy.bvh"
    write_bvh(out, motion)
    again = read_bvh(out)
    assert again.skeleton.names == motion.skeleton.names
    assert again.skeleton.parents == motion.skeleton.parents
    assert again.skeleton.channels == motion.skeleton.channels
    assert again.skeleton.end_sites == motion.skeleton.end_sites
    np.testing.assert_array_equal(again.skeleton.offsets, motion.skeleton.offsets)
    np.testing.assert_array_equal(again.channel_values, motion.channel_values)
    assert again.frame_time_s == motion.frame_time_s
    # And against the printed text: every number of the original MOTION section, exactly.
    original_numbers = np.array(path.read_text().split("Frame Time:")[1].split()[1:], dtype=float)
    np.testing.assert_array_equal(again.channel_values.ravel(), original_numbers)


@pytest.mark.parametrize("path", BANDAI_CLIPS, ids=lambda p: p.stem)
def test_global_positions_agree_with_bvhio(path):
    motion = read_bvh(path)
    assert motion.skeleton.joint_count == 22
    frames = list(range(0, motion.frame_count, 7))
    error = np.abs(our_global_positions(motion)[frames] - bvhio_global_positions(path, frames)).max()
    assert error < TOLERANCE_CM


def test_genea_skeleton_reads_and_agrees_with_bvhio_under_random_motion(tmp_path):
    rest = read_bvh(GENEA_SKELETON)
    skeleton = rest.skeleton
    assert skeleton.joint_count == 83 and len(skeleton.end_sites) == 27
    assert skeleton.names[:2] == ("body_world", "b_root")
    rng = np.random.default_rng(3)
    frame_count = 12
    rotations = Rotation.random(frame_count * skeleton.joint_count, random_state=rng).as_quat()
    # Moderate rotations (as in real motion), and a moving root.
    rotations = rot.slerp(rot.quat_identity((frame_count * skeleton.joint_count,)), rotations, np.full(len(rotations), 0.3))
    rotations = rotations.reshape(frame_count, skeleton.joint_count, 4)
    translations = np.broadcast_to(skeleton.offsets, (frame_count, skeleton.joint_count, 3)).copy()
    translations[:, 0] = rng.normal(scale=50.0, size=(frame_count, 3))
    motion = BvhMotion.from_transforms(skeleton, 1 / 30, translations, rotations)
    path = tmp_path / "genea_random.bvh"
    write_bvh(path, motion)
    ours = our_global_positions(read_bvh(path))
    expected, _ = forward_kinematics(skeleton.parents, translations, rotations)
    np.testing.assert_allclose(ours, expected, atol=1e-9)
    error = np.abs(ours - bvhio_global_positions(path, list(range(frame_count)))).max()
    assert error < TOLERANCE_CM


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_any_channel_set_and_order(seed, tmp_path, bandai_clip):
    """Rewrite a real clip with a random rotation order per joint and 3 channels on
    non-root joints; the motion (global positions) must not change, by us and by bvhio."""
    motion = read_bvh(bandai_clip)
    skeleton = motion.skeleton
    rng = np.random.default_rng(seed)
    channels = []
    for joint in range(skeleton.joint_count):
        order = rot.EULER_ORDERS[rng.integers(6)]
        rotation_channels = tuple(f"{axis}rotation" for axis in order)
        if joint <= 1:  # joint_Root and Hips: Hips carries the root motion in these files
            channels.append(("Zposition", "Xposition", "Yposition", *rotation_channels))  # positions in an odd order too
        elif rng.random() < 0.5:
            channels.append(rotation_channels)
        else:
            channels.append((*rotation_channels, "Xposition", "Yposition", "Zposition"))  # interleaved after rotations
    rewritten_skeleton = Skeleton(skeleton.names, skeleton.parents, skeleton.offsets, tuple(channels), skeleton.end_sites)
    translations = motion.local_translations()
    rewritten = BvhMotion.from_transforms(rewritten_skeleton, motion.frame_time_s, translations, motion.local_rotations())
    path = tmp_path / "reordered.bvh"
    write_bvh(path, rewritten)
    reread = read_bvh(path)
    assert reread.skeleton.channels == tuple(channels)
    # Joints left with 3 channels use their OFFSET, which the capture's position channels
    # match to the printed precision (differences up to ~2e-5 cm).
    np.testing.assert_allclose(our_global_positions(reread), our_global_positions(motion), atol=1e-4)
    frames = list(range(0, motion.frame_count, 11))
    assert np.abs(our_global_positions(reread)[frames] - bvhio_global_positions(path, frames)).max() < TOLERANCE_CM


def test_animation_completion_reproduces_the_capture(bandai_clip):
    """Thesis 3.2.2: root position + rotations are enough to rebuild every joint."""
    motion = read_bvh(bandai_clip)
    translations = motion.local_translations()
    rotations = motion.local_rotations()
    hips = motion.skeleton.names.index("Hips")
    completed = complete_animation(motion.skeleton, translations[:, hips], rotations, root_joint=hips)
    assert completed.locations.shape == (motion.frame_count, 22, 3)
    np.testing.assert_array_equal(completed.scales, 1.0)
    np.testing.assert_allclose(completed.locations, translations, atol=1e-4)
    rebuilt, _ = forward_kinematics(motion.skeleton.parents, completed.locations, completed.rotations)
    np.testing.assert_allclose(rebuilt, our_global_positions(motion), atol=1e-3)


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "HIERARCHY"),
        ("HIERARCHY\nROOT a\n{\nOFFSET 0 0\n}\n", "bad number"),
        ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Wrotation\n}\nMOTION\nFrames: 0\nFrame Time: 0.1\n", "unknown channels"),
        (
            "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n1\n",
            "expected 2 frames",
        ),
        ("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 1 Xposition\n}\nMOTION\nFrames: 1\nFrame Time: 0\n1\n", "positive"),
    ],
)
def test_bad_files_give_clear_errors(text, message):
    with pytest.raises(BvhError, match=message):
        parse_bvh(text)


def test_formatted_text_is_plain_bvh(bandai_clip):
    text = format_bvh(read_bvh(bandai_clip))
    assert text.startswith("HIERARCHY\nROOT joint_Root\n")
    assert "\nMOTION\nFrames: 111\nFrame Time: 0.0333333\n" in text
