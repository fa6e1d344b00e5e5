"""Skeleton model, forward kinematics and the thesis's animation completion (3.2.2).

Shapes: the skeleton once, then dense arrays ``(frames, joints, ...)``. Joints are in
depth-first file order, so every parent index is smaller than its child's and the
root has parent -1. Translations are in the skeleton's authored units (cm for the
Bandai Namco and GENEA data), quaternions ``(x, y, z, w)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gesturestream.models.motion.rotations import FloatArray, quat_identity, quat_multiply, quat_normalize, quat_rotate

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")


@dataclass(frozen=True)
class Skeleton:
    names: tuple[str, ...]
    parents: tuple[int, ...]
    offsets: FloatArray  # (J, 3) rest offset from the parent, authored units
    channels: tuple[tuple[str, ...], ...]  # per joint, in file order
    # End Sites: (parent joint index, offset (3,)) in file order.
    end_sites: tuple[tuple[int, tuple[float, float, float]], ...] = field(default=())

    def __post_init__(self) -> None:
        joint_count = len(self.names)
        if len(self.parents) != joint_count or len(self.channels) != joint_count:
            raise ValueError("names, parents and channels must have one entry per joint")
        if np.shape(self.offsets) != (joint_count, 3):
            raise ValueError(f"offsets must be ({joint_count}, 3), got {np.shape(self.offsets)}")
        for index, parent in enumerate(self.parents):
            if (index == 0) != (parent == -1) or parent >= index:
                raise ValueError(f"joint {self.names[index]!r}: parents must come before children, root first")
        if len(set(self.names)) != joint_count:
            raise ValueError("joint names must be unique")

    @property
    def joint_count(self) -> int:
        return len(self.names)

    def rotation_order(self, joint: int) -> str:
        """Axis letters of the joint's rotation channels in file order, e.g. ``"ZXY"``."""
        return "".join(c[0].upper() for c in self.channels[joint] if c in ROTATION_CHANNELS)

    def same_topology(self, other: Skeleton) -> bool:
        return self.names == other.names and self.parents == other.parents


@dataclass(frozen=True)
class LocalTransforms:
    """Per-joint parent-relative transforms, the LiveLink record's content."""

    locations: FloatArray  # (F, J, 3)
    rotations: FloatArray  # (F, J, 4) xyzw
    scales: FloatArray  # (F, J, 3)


def forward_kinematics(
    parents: tuple[int, ...], local_translations: FloatArray, local_rotations: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Global joint positions ``(F, J, 3)`` and rotations ``(F, J, 4)`` from local ones.

    ``P_j = P_parent + G_parent * t_j`` and ``G_j = G_parent * R_j`` (equation 3.1 of the
    thesis, written per joint).
    """
    rotations = quat_normalize(local_rotations)
    positions = np.empty_like(np.asarray(local_translations, dtype=np.float64))
    global_rotations = np.empty_like(rotations)
    for joint, parent in enumerate(parents):
        if parent < 0:
            positions[:, joint] = local_translations[:, joint]
            global_rotations[:, joint] = rotations[:, joint]
        else:
            parent_rotation = global_rotations[:, parent]
            positions[:, joint] = positions[:, parent] + quat_rotate(parent_rotation, local_translations[:, joint])
            global_rotations[:, joint] = quat_multiply(parent_rotation, rotations[:, joint])
    return positions, global_rotations


def complete_animation(
    skeleton: Skeleton, root_translation: FloatArray, local_rotations: FloatArray, root_joint: int = 0
) -> LocalTransforms:
    """Thesis 3.2.2: from the root position and every joint's rotation, fill in each
    joint's parent-relative Location (its rest offset; the root's is the root position),
    Rotation and Scale (1). ``root_joint`` is the joint that carries the root motion:
    0 for most files, 1 (Hips, under a static ``joint_Root``) for Bandai Namco's."""
    root_translation = np.asarray(root_translation, dtype=np.float64)
    frame_count = root_translation.shape[0]
    locations = np.broadcast_to(skeleton.offsets, (frame_count, skeleton.joint_count, 3)).copy()
    locations[:, root_joint] = root_translation
    rotations = quat_normalize(local_rotations) if len(local_rotations) else quat_identity((0, skeleton.joint_count))
    return LocalTransforms(locations=locations, rotations=rotations, scales=np.ones_like(locations))
