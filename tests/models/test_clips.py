"""The clip player: rest pose, exact playback, and blends without pops."""

import numpy as np
import pytest

from gesturestream.models.motion.clips import ClipLibrary, ClipPlayer
from gesturestream.models.motion.skeleton import forward_kinematics

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def library() -> ClipLibrary:
    return ClipLibrary.load()


def positions(library, poses):
    translations = np.stack([p[0] for p in poses])
    rotations = np.stack([p[1] for p in poses])
    return forward_kinematics(library.skeleton.parents, translations, rotations)[0]


def test_library_is_the_bundled_capture(library):
    assert library.fps == 30.0
    assert library.skeleton.joint_count == 22
    assert set(library.clips) >= {"bow", "bye", "guide", "wave_right_hand"}


def test_rest_pose_is_held_and_is_a_standing_human(library):
    player = ClipPlayer(library)
    poses = [player.next_pose() for _ in range(10)]
    assert player.settled and player.playing is None
    p = positions(library, poses)
    assert np.all(p == p[0])
    names = library.skeleton.names
    head, toes = p[0, names.index("Head")], p[0, names.index("Toes_L")]
    assert 130 < head[1] - toes[1] < 190  # Y up, cm: a standing adult


def test_playback_after_the_blend_is_the_clip_itself(library):
    player = ClipPlayer(library, default_blend_s=0.3)
    player.play("guide")
    clip = library.clips["guide"]
    poses = [player.next_pose() for _ in range(clip.frame_count)]
    # The offset from the rest pose decays over the first 9 frames (0.3 s).
    for frame in range(9, clip.frame_count):
        np.testing.assert_array_equal(poses[frame][0], clip.translations[frame])
        np.testing.assert_allclose(poses[frame][1], clip.rotations[frame], atol=1e-12)
    # Then it blends back to the rest pose over 9 frames and holds it.
    for _ in range(9):
        player.next_pose()
    assert player.settled
    np.testing.assert_allclose(player.next_pose()[1], library.rest_rotations, atol=1e-12)


def switch_step(library, blend_s: float) -> tuple[float, float]:
    """Largest per-frame joint displacement (cm) around a switch from the middle of one
    clip to another, and within the clips' own motion."""
    player = ClipPlayer(library, default_blend_s=blend_s)
    player.play("wave_both_hands", blend_s=0.0)
    poses = [player.next_pose() for _ in range(100)]
    player.play("bow", blend_s=blend_s)
    poses += [player.next_pose() for _ in range(40)]
    p = positions(library, poses)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=-1).max(axis=1)
    return float(steps[98:110].max()), float(np.delete(steps, range(98, 110)).max())


def test_blends_do_not_pop(library):
    hard_cut, natural = switch_step(library, 0.0)
    blended, _ = switch_step(library, 0.3)
    assert hard_cut > 3 * natural  # the two poses really are far apart
    # Smoothstep over 9 frames: at most 1.5/9 of the gap per frame, plus the clip's own motion.
    assert blended < 1.5 / 9 * hard_cut + natural
    assert blended < 0.35 * hard_cut


def natural_step(library, clip_name: str) -> float:
    clip = library.clips[clip_name]
    p = forward_kinematics(library.skeleton.parents, clip.translations, clip.rotations)[0]
    return float(np.linalg.norm(np.diff(p, axis=0), axis=-1).max())


@pytest.mark.parametrize(
    "clip_name", ["bow", "bye", "byebye", "call", "guide", "raise_right_hand", "respond", "wave_both_hands", "wave_right_hand"]
)
def test_looping_never_moves_faster_than_the_capture_plus_its_gap(library, clip_name):
    """Across loop points the largest per-frame joint step stays within the capture's
    own largest step plus the share of the end-to-start gap that one frame removes."""
    clip = library.clips[clip_name]
    player = ClipPlayer(library)
    player.play(clip_name, loop=True, blend_s=0.3)
    poses = [player.next_pose() for _ in range(3 * clip.frame_count)]
    assert player.looping
    steps = np.linalg.norm(np.diff(positions(library, poses)[clip.frame_count // 2 :], axis=0), axis=-1).max(axis=1)
    ends = positions(library, [(clip.translations[-1], clip.rotations[-1]), (clip.translations[0], clip.rotations[0])])
    gap = float(np.linalg.norm(ends[0] - ends[1], axis=-1).max())
    assert steps.max() <= natural_step(library, clip_name) * 1.05 + 1.5 / 9 * gap + 0.05
