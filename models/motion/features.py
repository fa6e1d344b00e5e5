"""Motion as the training vector: root position + 6D rotation per joint.

The thesis (5.1) keeps the root position and every other joint's rotation, as 6D
(the first two matrix columns): ``3 + 6 (J - 1)`` numbers per frame. Which joint is
"the root" depends on the rig: GENEA's ``body_world`` and Bandai Namco's
``joint_Root`` are static world nodes above the real root (``b_root``, ``Hips``). So:
if joint 0 never moves (constant translation and rotation over the whole corpus), it is
left out and joint 1 carries the root translation; otherwise joint 0 is the root and
all J rotations are kept (``3 + 6 J``). The layout records its choice and the static
values, and decodes back to full local transforms.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import FloatArray, matrix_to_6d, matrix_to_quat, quat_to_matrix, sixd_to_matrix
from gesturestream.models.motion.skeleton import Skeleton

STATIC_TOLERANCE = 1e-6


@dataclass(frozen=True)
class MotionLayout:
    skeleton: Skeleton
    translation_joint: int  # whose translation is the 3 root numbers
    rotation_joints: tuple[int, ...]  # whose rotations are encoded, in order
    static_translations: FloatArray  # (J, 3): used for every joint but translation_joint
    static_rotations: FloatArray  # (J, 4): used for joints not in rotation_joints

    @property
    def dim(self) -> int:
        return 3 + 6 * len(self.rotation_joints)

    @classmethod
    def for_motions(cls, skeleton: Skeleton, motions: Iterable[tuple[FloatArray, FloatArray]]) -> MotionLayout:
        """``motions``: (translations (F, J, 3), rotations (F, J, 4)) of every take."""
        first_translation: FloatArray | None = None
        first_rotation: FloatArray | None = None
        root_static = True
        mean_translations = np.zeros((skeleton.joint_count, 3))
        frames = 0
        for translations, rotations in motions:
            if first_translation is None:
                first_translation, first_rotation = translations[0, 0].copy(), rotations[0, 0].copy()
            assert first_rotation is not None
            root_static &= bool(np.abs(translations[:, 0] - first_translation).max() < STATIC_TOLERANCE)
            # q and -q are one rotation.
            root_static &= bool(np.abs(np.abs(rotations[:, 0] @ first_rotation) - 1).max() < STATIC_TOLERANCE)
            mean_translations += translations.sum(axis=0)
            frames += translations.shape[0]
        if first_translation is None or first_rotation is None:
            raise ValueError("no motion to derive a layout from")
        static_translations = mean_translations / frames
        static_rotations = np.zeros((skeleton.joint_count, 4))
        static_rotations[:, 3] = 1.0
        if root_static and skeleton.joint_count > 1:
            static_translations[0], static_rotations[0] = first_translation, first_rotation
            return cls(skeleton, 1, tuple(range(1, skeleton.joint_count)), static_translations, static_rotations)
        return cls(skeleton, 0, tuple(range(skeleton.joint_count)), static_translations, static_rotations)

    def encode(self, translations: FloatArray, rotations: FloatArray) -> FloatArray:
        """``(F, J, 3)``, ``(F, J, 4)`` -> ``(F, dim)`` float32."""
        joints = list(self.rotation_joints)
        sixd = matrix_to_6d(quat_to_matrix(rotations[:, joints]))
        root = translations[:, self.translation_joint]
        return np.concatenate([root, sixd.reshape(len(root), -1)], axis=1).astype(np.float32)

    def decode(self, features: NDArray[np.floating[Any]]) -> tuple[FloatArray, FloatArray]:
        """``(F, dim)`` -> local translations ``(F, J, 3)`` and rotations ``(F, J, 4)``."""
        features = np.asarray(features, dtype=np.float64)
        frame_count = features.shape[0]
        translations = np.broadcast_to(self.static_translations, (frame_count, self.skeleton.joint_count, 3)).copy()
        translations[:, self.translation_joint] = features[:, :3]
        rotations = np.broadcast_to(self.static_rotations, (frame_count, self.skeleton.joint_count, 4)).copy()
        sixd = features[:, 3:].reshape(frame_count, len(self.rotation_joints), 6)
        rotations[:, list(self.rotation_joints)] = matrix_to_quat(sixd_to_matrix(sixd))
        return translations, rotations

    def to_dict(self) -> dict[str, Any]:
        return {
            "names": list(self.skeleton.names),
            "parents": list(self.skeleton.parents),
            "offsets": self.skeleton.offsets.tolist(),
            "channels": [list(c) for c in self.skeleton.channels],
            "translation_joint": self.translation_joint,
            "rotation_joints": list(self.rotation_joints),
            "static_translations": self.static_translations.tolist(),
            "static_rotations": self.static_rotations.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MotionLayout:
        skeleton = Skeleton(
            names=tuple(data["names"]),
            parents=tuple(data["parents"]),
            offsets=np.asarray(data["offsets"], dtype=np.float64),
            channels=tuple(tuple(c) for c in data["channels"]),
        )
        return cls(
            skeleton,
            int(data["translation_joint"]),
            tuple(data["rotation_joints"]),
            np.asarray(data["static_translations"], dtype=np.float64),
            np.asarray(data["static_rotations"], dtype=np.float64),
        )
