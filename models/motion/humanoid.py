"""A served skeleton as a Unity humanoid: the rotations VMC receivers (EVMC4U, VSeeFace,
Warudo, ...) put on an avatar's ``HumanBodyBones``.

A VMC receiver sets each humanoid bone's *local* rotation to what it receives, on an
avatar whose bones, in its T-pose, all have the identity rotation (a VRM's normalised
rig: every bone's axes along the world's). So each bone's rotation must be its rotation
away from a T-pose, in Unity's coordinates (left-handed, Y up, the character facing +Z,
metres). This module finds that T-pose for a served skeleton and converts poses:

1. **Map.** Each humanoid bone names one joint of the skeleton (``HumanoidMap``; the
   bundled Bandai Namco and GENEA 2022 skeletons have maps here, a ``--clips`` library
   brings its own JSON file). Joints with no humanoid counterpart are not dropped: every
   bone's rotation is computed from world rotations, so an unmapped joint between two
   mapped ones (GENEA's spine1-3, twist bones, scapulae) is folded into the rotation of the
   humanoid bone below it.
2. **Character frame.** From a standing rest pose: up is the skeleton's up axis, left the
   horizontal line from the right hip to the left one, forward = left x up.
3. **T-pose.** From the rest pose, top-down, each limb bone is swung (the smallest
   rotation, twist kept) until it points where a T-pose has it: arms out to their side,
   legs down; the trunk keeps the rest pose's natural curve (hips, spine, neck and head as
   they stand), and hands, feet, toes and fingers keep their rest orientation relative
   to their parent. ``Q_b`` is the world rotation of bone b's
   joint in that T-pose.
4. **Pose.** For a frame with world rotations ``W_j``: ``U_b = W_b Q_b^-1`` (how far the
   bone turned from its T-pose), changed into Unity's axes by the basis change ``M``
   (authored character axes to Unity's: left -> -X, up -> +Y, forward -> +Z; a reflection,
   so handedness flips with it), and made local to the humanoid parent:
   ``u_b = U'_parent^-1 U'_b``. The hips carry their position (metres, Unity axes).

The stick figure a receiver would draw comes back from the local rotations through
``humanoid_positions`` (the T-pose offsets of the skeleton itself); tests check it
against the skeleton's own forward kinematics.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.rotations import FloatArray, matrix_to_quat, quat_to_matrix
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics

# Unity's HumanBodyBones used here, each with its humanoid parent, parents first.
HUMAN_BONES: tuple[tuple[str, str | None], ...] = (
    ("Hips", None),
    ("Spine", "Hips"),
    ("Chest", "Spine"),
    ("UpperChest", "Chest"),
    ("Neck", "UpperChest"),
    ("Head", "Neck"),
    ("Jaw", "Head"),
    ("LeftEye", "Head"),
    ("RightEye", "Head"),
    *((f"{side}Shoulder", "UpperChest") for side in ("Left", "Right")),
    *((f"{side}UpperArm", f"{side}Shoulder") for side in ("Left", "Right")),
    *((f"{side}LowerArm", f"{side}UpperArm") for side in ("Left", "Right")),
    *((f"{side}Hand", f"{side}LowerArm") for side in ("Left", "Right")),
    *((f"{side}UpperLeg", "Hips") for side in ("Left", "Right")),
    *((f"{side}LowerLeg", f"{side}UpperLeg") for side in ("Left", "Right")),
    *((f"{side}Foot", f"{side}LowerLeg") for side in ("Left", "Right")),
    *((f"{side}Toes", f"{side}Foot") for side in ("Left", "Right")),
    *(
        (f"{side}{finger}{segment}", f"{side}Hand" if segment == "Proximal" else f"{side}{finger}{previous}")
        for side in ("Left", "Right")
        for finger in ("Thumb", "Index", "Middle", "Ring", "Little")
        for previous, segment in ((None, "Proximal"), ("Proximal", "Intermediate"), ("Intermediate", "Distal"))
    ),
)
HUMAN_BONE_NAMES = tuple(name for name, _ in HUMAN_BONES)
REQUIRED_BONES = (
    "Hips", "Spine", "Head",
    "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "RightUpperLeg", "RightLowerLeg", "RightFoot",
)  # fmt: skip

# Where each swung bone points in a T-pose (character axes: left, up, forward), and the
# bones along its chain whose joint gives its direction (the first one mapped).
_LEFT, _DOWN = (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)
_RIGHT = (-1.0, 0.0, 0.0)
# The trunk (hips to head) keeps the rest pose's natural curve: a standing person's spine
# is an avatar's T-pose spine; only the limbs move to their T-pose directions.
_SWUNG: dict[str, tuple[tuple[float, float, float], tuple[str, ...]]] = {
    "LeftShoulder": (_LEFT, ("LeftUpperArm",)),
    "LeftUpperArm": (_LEFT, ("LeftLowerArm",)),
    "LeftLowerArm": (_LEFT, ("LeftHand",)),
    "RightShoulder": (_RIGHT, ("RightUpperArm",)),
    "RightUpperArm": (_RIGHT, ("RightLowerArm",)),
    "RightLowerArm": (_RIGHT, ("RightHand",)),
    "LeftUpperLeg": (_DOWN, ("LeftLowerLeg",)),
    "LeftLowerLeg": (_DOWN, ("LeftFoot",)),
    "RightUpperLeg": (_DOWN, ("RightLowerLeg",)),
    "RightLowerLeg": (_DOWN, ("RightFoot",)),
}
# Authored character axes (left, up, forward) -> Unity's: the character faces +Z with
# +X on its right, so its left is -X.
_UNITY_AXES = np.array([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]).T

MAP_DIR = Path(__file__).parents[1] / "humanoid_maps"


class HumanoidMapError(ValueError):
    pass


@dataclass(frozen=True)
class HumanoidMap:
    """Humanoid bone name -> joint name of one skeleton, and how to read it."""

    name: str
    bones: dict[str, str]
    units_per_metre: float = 100.0  # the skeleton's authored unit: 100 for centimetres
    up_axis: str = "Y"

    @classmethod
    def load(cls, path: Path) -> HumanoidMap:
        """A map file: ``{"name", "bones": {HumanBodyBones name: joint name}, "units_per_metre"?, "up_axis"?}``."""
        try:
            data = json.loads(path.read_text())
            return cls(
                name=str(data["name"]),
                bones={str(k): str(v) for k, v in data["bones"].items()},
                units_per_metre=float(data.get("units_per_metre", 100.0)),
                up_axis=str(data.get("up_axis", "Y")),
            )
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:
            raise HumanoidMapError(f"{path}: not a humanoid map ({error})") from None

    def check(self, skeleton: Skeleton) -> None:
        unknown = sorted(set(self.bones) - set(HUMAN_BONE_NAMES))
        if unknown:
            raise HumanoidMapError(f"map {self.name!r}: not HumanBodyBones names: {unknown}")
        missing_bones = [bone for bone in REQUIRED_BONES if bone not in self.bones]
        if missing_bones:
            raise HumanoidMapError(f"map {self.name!r}: a humanoid needs {missing_bones}")
        missing_joints = sorted(joint for joint in self.bones.values() if joint not in skeleton.names)
        if missing_joints:
            raise HumanoidMapError(f"map {self.name!r}: the skeleton has no joints {missing_joints}")
        if self.up_axis not in ("X", "Y", "Z") or not self.units_per_metre > 0:
            raise HumanoidMapError(f"map {self.name!r}: up_axis must be X, Y or Z and units_per_metre positive")


def bundled_maps() -> list[HumanoidMap]:
    return [HumanoidMap.load(path) for path in sorted(MAP_DIR.glob("*.json"))]


def map_for(skeleton: Skeleton, extra: HumanoidMap | None = None) -> HumanoidMap | None:
    """The first map (``extra`` first, then the bundled ones) whose joints the skeleton has."""
    for candidate in ([extra] if extra else []) + bundled_maps():
        if set(candidate.bones.values()) <= set(skeleton.names):
            return candidate
    return None


def retarget_for(skeleton: Skeleton, library: ClipLibrary | None = None, extra: HumanoidMap | None = None) -> Retarget | None:
    """``skeleton``'s retarget with its map (``extra`` first, then the bundled ones), from
    the clip library's rest pose where the library has the same joints, else from the
    skeleton's bind pose; None when no map fits."""
    humanoid = map_for(skeleton, extra)
    if humanoid is None:
        return None
    if library is not None and library.skeleton.names == skeleton.names:
        return Retarget(skeleton, humanoid, library.rest_translations, library.rest_rotations)
    return Retarget(skeleton, humanoid, skeleton.offsets, np.tile([0.0, 0.0, 0.0, 1.0], (skeleton.joint_count, 1)))


@dataclass(frozen=True)
class HumanoidPose:
    """One frame as a receiver gets it: Unity axes, metres."""

    hips_position: FloatArray  # (3,)
    rotations: FloatArray  # (B, 4) local xyzw, in ``Retarget.bones`` order


class Retarget:
    """Skeleton poses -> humanoid bone rotations, for one skeleton and map."""

    def __init__(
        self, skeleton: Skeleton, humanoid: HumanoidMap, rest_translations: FloatArray, rest_rotations: FloatArray
    ) -> None:
        """``rest_*``: one standing pose of the skeleton (J, 3) and (J, 4) (its bind
        pose if that stands: ``skeleton.offsets`` and identity rotations)."""
        humanoid.check(skeleton)
        self.skeleton = skeleton
        self.map = humanoid
        self.bones = tuple(name for name in HUMAN_BONE_NAMES if name in humanoid.bones)
        self.joints = np.array([skeleton.names.index(humanoid.bones[name]) for name in self.bones])
        parent_of = dict(HUMAN_BONES)
        self.parent_bone = tuple(self._mapped_parent(name, parent_of) for name in self.bones)
        self.parent_index = np.array([-1 if p is None else self.bones.index(p) for p in self.parent_bone])
        self.scale = 1.0 / humanoid.units_per_metre
        positions, world = forward_kinematics(skeleton.parents, rest_translations[None], rest_rotations[None])
        rest_positions, rest_world = positions[0], quat_to_matrix(world[0])
        self.basis = self._character_basis(rest_positions, humanoid)  # columns: left, up, forward (authored)
        self.to_unity = _UNITY_AXES @ self.basis.T  # M: authored -> Unity axes
        tpose_positions, tpose_world = self._tpose(rest_positions, rest_world)
        self.rest_world = rest_world  # (J, 3, 3) every joint's world rotation in the rest pose
        self.rest_positions = rest_positions  # (J, 3)
        self.tpose_world = tpose_world  # (J, 3, 3) and in the T-pose (authored axes)
        self.tpose_positions = tpose_positions  # (J, 3) authored units
        self.tpose_inverse = np.swapaxes(tpose_world[self.joints], -1, -2)  # Q_b^-1
        unity_positions = tpose_positions[self.joints] @ self.to_unity.T * self.scale
        parents = np.where(self.parent_index >= 0, self.parent_index, 0)
        self.tpose_offsets = np.where(
            self.parent_index[:, None] >= 0, unity_positions - unity_positions[parents], unity_positions
        )

    def _mapped_parent(self, name: str, parent_of: dict[str, str | None]) -> str | None:
        parent = parent_of[name]
        while parent is not None and parent not in self.map.bones:
            parent = parent_of[parent]
        return parent

    def _character_basis(self, rest_positions: FloatArray, humanoid: HumanoidMap) -> FloatArray:
        up = np.zeros(3)
        up["XYZ".index(humanoid.up_axis)] = 1.0
        index = self.skeleton.names.index
        left = rest_positions[index(humanoid.bones["LeftUpperLeg"])] - rest_positions[index(humanoid.bones["RightUpperLeg"])]
        left -= up * (left @ up)
        if np.linalg.norm(left) < 1e-9:
            raise HumanoidMapError(f"map {humanoid.name!r}: the rest pose's hips are not side by side")
        forward = np.cross(left, up)
        forward /= np.linalg.norm(forward)
        left = np.cross(up, forward)
        return np.stack([left, up, forward], axis=1)

    def _tpose(self, positions: FloatArray, world: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The rest pose with every swung bone turned to its T-pose direction, top-down."""
        positions, world = positions.copy(), world.copy()
        parents = self.skeleton.parents
        for name in self.bones:
            if name not in _SWUNG:
                continue
            target_character, chain = _SWUNG[name]
            child = next((self.map.bones[c] for c in chain if c in self.map.bones), None)
            if child is None:
                continue
            joint, child_joint = self.skeleton.names.index(self.map.bones[name]), self.skeleton.names.index(child)
            swing_subtree(positions, world, parents, joint, child_joint, self.basis @ np.array(target_character))
        return positions, world

    def poses(self, translations: FloatArray, rotations: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Frames (F, J, 3) and (F, J, 4) -> hips positions (F, 3) and local humanoid
        rotations (F, B, 4) xyzw, Unity axes."""
        positions, world = forward_kinematics(self.skeleton.parents, translations, rotations)
        turned = quat_to_matrix(world[:, self.joints]) @ self.tpose_inverse  # U_b, authored axes
        unity = self.to_unity @ turned @ self.to_unity.T  # U'_b
        parents = np.where(self.parent_index >= 0, self.parent_index, 0)
        parent_world = np.where(self.parent_index[None, :, None, None] >= 0, unity[:, parents], np.eye(3))
        local = np.swapaxes(parent_world, -1, -2) @ unity
        hips = positions[:, self.joints[0]] @ self.to_unity.T * self.scale
        return hips, matrix_to_quat(local)

    def pose(self, translations: FloatArray, rotations: FloatArray) -> HumanoidPose:
        hips, local = self.poses(np.asarray(translations)[None], np.asarray(rotations)[None])
        return HumanoidPose(hips[0], local[0])


def humanoid_positions(retarget: Retarget, hips: FloatArray, rotations: FloatArray) -> FloatArray:
    """World positions (F, B, 3) of the humanoid bones (Unity axes, metres) from hips
    positions (F, 3) and local rotations (F, B, 4): what a receiver's avatar with this
    skeleton's proportions shows."""
    local = quat_to_matrix(rotations)
    world = np.empty_like(local)
    positions = np.empty((*rotations.shape[:-1], 3))
    for bone, parent in enumerate(retarget.parent_index):
        if parent < 0:
            world[:, bone] = local[:, bone]
            positions[:, bone] = hips
        else:
            world[:, bone] = world[:, parent] @ local[:, bone]
            positions[:, bone] = positions[:, parent] + (world[:, parent] @ retarget.tpose_offsets[bone][:, None])[..., 0]
    return positions


def swing_subtree(
    positions: FloatArray, world: FloatArray, parents: tuple[int, ...], joint: int, child: int, direction: FloatArray
) -> None:
    """Turn ``joint``'s subtree about ``joint`` (in place: world positions (J, 3) and world
    rotation matrices (J, 3, 3)) by the smallest rotation that points ``joint`` -> ``child``
    along ``direction``."""
    swing = rotation_between(positions[child] - positions[joint], direction)
    subtree = subtree_of(joint, parents)
    positions[subtree] = positions[joint] + (positions[subtree] - positions[joint]) @ swing.T
    world[subtree] = swing @ world[subtree]


def subtree_of(joint: int, parents: tuple[int, ...]) -> list[int]:
    """``joint`` and every joint below it. Joints are in depth-first order (every parent
    before its children, a subtree contiguous), so the subtree runs from ``joint`` to the
    first later joint whose parent comes before it."""
    end = joint + 1
    while end < len(parents) and parents[end] >= joint:
        end += 1
    return list(range(joint, end))


def rotation_between(source: FloatArray, target: FloatArray) -> FloatArray:
    """The smallest rotation (3 x 3) turning direction ``source`` onto ``target``."""
    a, b = source / np.linalg.norm(source), target / np.linalg.norm(target)
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(a @ b)
    if sine < 1e-12:
        if cosine > 0:
            return np.eye(3)
        # opposite: half a turn about any axis perpendicular to a
        perpendicular = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        perpendicular /= np.linalg.norm(perpendicular)
        return 2.0 * np.outer(perpendicular, perpendicular) - np.eye(3)
    k = axis / sine
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + sine * cross + (1.0 - cosine) * cross @ cross
