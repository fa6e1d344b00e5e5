"""Served motion on another skeleton: a client's own rig, or a bundled preset (Mixamo,
Unreal's mannequin, VRM's humanoid), for clients that cannot retarget themselves.

A target is a ``TargetSkeleton``: joint names, parents, rest offsets and rest local
rotations (its rest pose: a T-pose, an A-pose, any standing pose), and a
``HumanoidMap`` naming which of its joints each Unity ``HumanBodyBones`` bone is
(models/motion/humanoid.py). Presets are JSON files in models/target_skeletons/, in the
same layout a ``start`` uploads; a BVH file's hierarchy (with its first frame as the
rest pose, if it has frames) is read the same way.

Rest-pose aware, by world-space bone directions, not by copying local rotations (two
rigs' local axes differ: Bandai's bones run along their local X, a VRM's are the
world's):

1. Both skeletons' T-poses come from ``humanoid.Retarget`` (limbs swung to a T, the
   trunk as it stands). The target's *reference pose* is its T-pose with each humanoid
   bone both skeletons map turned, top-down, so that it points where the source's
   T-pose has it (the trunk's curve too): ``R'_b``, each bone's world rotation there.
   The target's character axes (left, up, forward of its rest pose) are met to the
   source's by ``A`` (source character axes -> the target's), and then the whole target
   is turned by ``G = A^-1`` so that it stands facing where the served skeleton faces
   (the capture's actor stands turned 14 deg in its rest pose: so does the target).
2. A source frame's humanoid turn ``U_b = W_b Q_b^-1`` (how far bone b turned from the
   source's T-pose) is put on the target: ``W'_b = U_b G R'_b``. So every mapped bone
   points where the served skeleton's points in world space (within rounding), whatever
   the two rigs' local axes and proportions.
3. Joints the map does not name keep their rest rotation relative to their parent
   (twist bones, fingers the source lacks, an end joint); a target bone whose parent
   chain skips source bones folds them (the source's bones in between add up in
   ``U_b``).
4. The hips move by the source's hips travel from its rest pose, scaled by the two
   hips heights; every other joint keeps its rest offset (the root's turned by ``G``).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.bvh import BvhError, parse_bvh
from gesturestream.models.motion.clips import ClipLibrary
from gesturestream.models.motion.conventions import CONVENTIONS
from gesturestream.models.motion.humanoid import (
    HumanoidMap,
    HumanoidMapError,
    Retarget,
    retarget_for,
    swing_subtree,
)
from gesturestream.models.motion.rotations import FloatArray, matrix_to_quat, quat_normalize, quat_to_matrix
from gesturestream.models.motion.skeleton import POSITION_CHANNELS, Skeleton

PRESET_DIR = Path(__file__).parents[1] / "target_skeletons"
MAX_TARGET_JOINTS = 256
_JSON_ROTATION_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")  # the usual BVH order, for Euler outputs

# Which bone gives each humanoid bone its direction: the first of these both skeletons
# map (a bone with none keeps its reference orientation: head, hands, toes).
_DIRECTION_CHILDREN: dict[str, tuple[str, ...]] = {
    "Hips": ("Spine", "Chest", "UpperChest", "Neck", "Head"),
    "Spine": ("Chest", "UpperChest", "Neck", "Head"),
    "Chest": ("UpperChest", "Neck", "Head"),
    "UpperChest": ("Neck", "Head"),
    "Neck": ("Head",),
    **{f"{side}Shoulder": (f"{side}UpperArm",) for side in ("Left", "Right")},
    **{f"{side}UpperArm": (f"{side}LowerArm",) for side in ("Left", "Right")},
    **{f"{side}LowerArm": (f"{side}Hand",) for side in ("Left", "Right")},
    **{f"{side}UpperLeg": (f"{side}LowerLeg",) for side in ("Left", "Right")},
    **{f"{side}LowerLeg": (f"{side}Foot",) for side in ("Left", "Right")},
    **{f"{side}Foot": (f"{side}Toes",) for side in ("Left", "Right")},
}


class TargetSkeletonError(ValueError):
    """A target that cannot be read or mapped; the message names what is missing."""


@dataclass(frozen=True)
class TargetSkeleton:
    """A skeleton to serve in: its joints, its rest pose and its humanoid map."""

    skeleton: Skeleton
    rest_rotations: FloatArray  # (J, 4) local xyzw of its rest pose (identity for a BVH's hierarchy)
    humanoid: HumanoidMap

    @property
    def name(self) -> str:
        return self.humanoid.name

    @classmethod
    def from_description(cls, description: dict[str, Any]) -> TargetSkeleton:
        """A preset file's or a start's description: ``{"name", "bones": {HumanBodyBones:
        joint}, "joints": [{"name", "parent", "offset", "rotation"?}, ...]}`` or
        ``{"name", "bones", "bvh": text}``; optional ``"coordinates"`` (the frame the
        offsets and rotations are in: authored (the default), unreal or unity) and
        ``"units_per_metre"``. Raises ``TargetSkeletonError``."""
        try:
            coordinates = CONVENTIONS[str(description.get("coordinates", "authored"))]
            name = str(description["name"])
            bones = {str(k): str(v) for k, v in dict(description["bones"]).items()}
            if "bvh" in description:
                skeleton, rest = _from_bvh(str(description["bvh"]))
            else:
                skeleton, rest = _from_joints(list(description["joints"]))
        except (KeyError, TypeError, ValueError) as error:
            if isinstance(error, TargetSkeletonError):
                raise
            raise TargetSkeletonError(f"target skeleton: not a skeleton description ({error})") from None
        if coordinates.name != "authored":  # stored in the authored frame; outputs convert as for any skeleton
            offsets = coordinates.to_authored_locations(skeleton.offsets)
            skeleton = Skeleton(skeleton.names, skeleton.parents, offsets, skeleton.channels, skeleton.end_sites)
            rest = coordinates.to_authored_rotations(rest)
        units = float(description.get("units_per_metre", 100.0))
        humanoid = HumanoidMap(name=name, bones=bones, units_per_metre=units, up_axis="Y")
        target = cls(_with_hips_positions(skeleton, humanoid), rest, humanoid)
        target.check()
        return target

    @classmethod
    def preset(cls, name: str) -> TargetSkeleton:
        """A bundled preset, read once (shared: read-only)."""
        if name not in preset_names():
            raise TargetSkeletonError(f"no target skeleton preset {name!r}; the presets are {list(preset_names())}")
        return _preset(name)

    def check(self) -> None:
        """Refuses a map the skeleton cannot carry, naming the humanoid bones it lacks."""
        odd = [name for name in self.skeleton.names if not (name.isascii() and name.isprintable() and len(name) <= 64)]
        if odd:  # a BVH file's names; LiveLink reads names as ASCII
            raise TargetSkeletonError(f"target skeleton {self.name!r}: joint names must be printable ASCII, <= 64: {odd[:3]}")
        try:
            self.humanoid.check(self.skeleton)
        except HumanoidMapError as error:
            raise TargetSkeletonError(f"target skeleton {self.name!r}: {error}") from None
        if self.skeleton.joint_count > MAX_TARGET_JOINTS:
            raise TargetSkeletonError(f"target skeleton {self.name!r}: more than {MAX_TARGET_JOINTS} joints")

    @cached_property
    def retarget(self) -> Retarget:
        """The target as a humanoid, from its own rest pose (its T-pose and character axes)."""
        try:
            return Retarget(self.skeleton, self.humanoid, self.skeleton.offsets, self.rest_rotations)
        except HumanoidMapError as error:
            raise TargetSkeletonError(f"target skeleton {self.name!r}: {error}") from None


@functools.cache
def preset_names() -> tuple[str, ...]:
    return tuple(sorted(path.stem for path in PRESET_DIR.glob("*.json")))


@functools.cache
def _preset(name: str) -> TargetSkeleton:
    return TargetSkeleton.from_description(json.loads((PRESET_DIR / f"{name}.json").read_text()))


def _from_joints(joints: list[Any]) -> tuple[Skeleton, FloatArray]:
    joints = _depth_first(joints)  # the joint count is check()'s, for BVH rigs too
    names = [str(joint["name"]) for joint in joints]
    index = {name: n for n, name in enumerate(names)}
    parents = [-1 if joint.get("parent") is None else index[joint["parent"]] for joint in joints]
    offsets = np.array([[float(v) for v in joint["offset"]] for joint in joints])
    rotations = np.array([[float(v) for v in joint.get("rotation", (0.0, 0.0, 0.0, 1.0))] for joint in joints])
    if offsets.shape != (len(joints), 3) or rotations.shape != (len(joints), 4):
        raise TargetSkeletonError("target skeleton: each joint's offset is 3 numbers, its rotation 4 (x, y, z, w)")
    if not (np.isfinite(offsets).all() and np.isfinite(rotations).all()) or (np.linalg.norm(rotations, axis=1) < 1e-6).any():
        raise TargetSkeletonError("target skeleton: offsets and rotations must be finite, rotations not zero")
    channels = tuple(((*POSITION_CHANNELS,) if p < 0 else ()) + _JSON_ROTATION_CHANNELS for p in parents)
    try:
        skeleton = Skeleton(tuple(names), tuple(parents), offsets, channels)
    except ValueError as error:
        raise TargetSkeletonError(f"target skeleton: {error}") from None
    return skeleton, quat_normalize(rotations)


def _depth_first(joints: list[Any]) -> list[Any]:
    """The joints in depth-first order, each parent's children in the order given (the
    order a BVH file lists them, which every skeleton here keeps)."""
    names = {str(joint["name"]) for joint in joints}
    if len(names) != len(joints):
        raise TargetSkeletonError("target skeleton: joint names must be unique")
    children: dict[str | None, list[Any]] = {}
    for joint in joints:
        parent = joint.get("parent")
        if parent is not None and parent not in names:
            raise TargetSkeletonError(f"target skeleton: joint {joint['name']!r} names an unknown parent {parent!r}")
        children.setdefault(parent, []).append(joint)
    roots = children.get(None, [])
    if len(roots) != 1:
        raise TargetSkeletonError(f"target skeleton: one root joint (parent null), got {len(roots)}")
    ordered: list[Any] = []
    stack = [roots[0]]
    while stack:
        joint = stack.pop()
        ordered.append(joint)
        stack.extend(reversed(children.get(str(joint["name"]), [])))
    if len(ordered) != len(joints):  # a joint under itself, through its parents
        raise TargetSkeletonError("target skeleton: the joints' parents form a cycle")
    return ordered


def _from_bvh(text: str) -> tuple[Skeleton, FloatArray]:
    """A BVH hierarchy; its first frame is the rest pose when the file has frames."""
    if "MOTION" not in text:
        text += "\nMOTION\nFrames: 0\nFrame Time: 0.033333\n"
    try:
        motion = parse_bvh(text)
    except BvhError as error:
        raise TargetSkeletonError(f"target skeleton: not a BVH file we can read ({error})") from None
    if motion.frame_count == 0:
        return motion.skeleton, np.tile([0.0, 0.0, 0.0, 1.0], (motion.skeleton.joint_count, 1))
    skeleton = motion.skeleton
    offsets = motion.local_translations()[0]
    rest = Skeleton(skeleton.names, skeleton.parents, offsets, skeleton.channels, skeleton.end_sites)
    return rest, motion.local_rotations()[0]


def _with_hips_positions(skeleton: Skeleton, humanoid: HumanoidMap) -> Skeleton:
    """The skeleton with position channels on the hips joint (it carries the travel; a BVH
    written in it keeps that)."""
    hips = humanoid.bones.get("Hips")
    if hips not in skeleton.names:
        return skeleton  # check() names it
    joint = skeleton.names.index(hips)
    if set(POSITION_CHANNELS) <= set(skeleton.channels[joint]):
        return skeleton
    channels = list(skeleton.channels)
    channels[joint] = (*POSITION_CHANNELS, *(c for c in channels[joint] if c not in POSITION_CHANNELS))
    return Skeleton(skeleton.names, skeleton.parents, skeleton.offsets, tuple(channels), skeleton.end_sites)


class SkeletonMap:
    """Frames of one source skeleton (with its humanoid ``Retarget``) -> frames of a
    target skeleton. Shared by every session that asks for the same target (read-only)."""

    def __init__(self, source: Retarget, target: TargetSkeleton) -> None:
        self.source = source
        self.target = target
        goal = target.retarget
        self.skeleton = target.skeleton
        shared = [bone for bone in source.bones if bone in goal.bones]
        self.source_joints = np.array([source.joints[source.bones.index(b)] for b in shared], dtype=np.intp)
        self.target_joints = np.array([goal.joints[goal.bones.index(b)] for b in shared], dtype=np.intp)
        # A: source character axes (columns of its basis) -> the target's.
        self._axes = goal.basis @ source.basis.T
        reference_positions, reference_world = self._reference_pose(shared)
        turn = self._axes.T  # G: the whole target faces where the served skeleton does
        reference_positions, reference_world = reference_positions @ turn.T, turn @ reference_world
        self._source_tpose_inverse = np.swapaxes(source.tpose_world[self.source_joints], -1, -2)  # Q_b^-1
        self._reference_world = reference_world[self.target_joints]  # G R'_b
        parents = target.skeleton.parents
        rest_local = quat_to_matrix(target.rest_rotations)
        rest_local[0] = turn @ rest_local[0]  # the root carries the turn
        self._rest_quats = matrix_to_quat(rest_local)  # unmapped joints' local rotations, every frame
        self._parent_anchor, self._parent_offset = _parent_worlds(parents, self.target_joints, rest_local)
        self._rest_translations = target.skeleton.offsets.copy()
        self._rest_translations[0] = turn @ self._rest_translations[0]
        # The hips: the source's travel from its rest, scaled by the two hips heights.
        self._source_hips = source.joints[0]
        self._target_hips = goal.joints[0]
        self._source_hips_rest = source.rest_positions[self._source_hips]
        self._target_hips_rest = reference_positions[self._target_hips]
        self.travel_scale = _hips_height(goal) / _hips_height(source)  # target hips height / served
        hips_parent = parents[self._target_hips]
        self._hips_parent_position = reference_positions[hips_parent] if hips_parent >= 0 else np.zeros(3)
        # The target as a humanoid from its reference pose (turned as its frames are): what
        # VMC sends for it, so its bundles turn from the same T-pose the served ones do.
        parent_world = np.where(np.array(parents)[:, None, None] >= 0, reference_world[list(parents)], np.eye(3))
        reference_local = matrix_to_quat(np.swapaxes(parent_world, -1, -2) @ reference_world)
        offsets = target.skeleton.offsets.copy()
        offsets[0] = reference_positions[0]
        self.humanoid = Retarget(target.skeleton, target.humanoid, offsets, reference_local)

    def _reference_pose(self, shared: list[str]) -> tuple[FloatArray, FloatArray]:
        """The target's T-pose with each shared bone turned to the source's T-pose direction."""
        goal, source = self.target.retarget, self.source
        positions, world = goal.tpose_positions.copy(), goal.tpose_world.copy()
        parents = self.target.skeleton.parents
        for bone in shared:
            child = next((c for c in _DIRECTION_CHILDREN.get(bone, ()) if c in shared), None)
            if child is None:
                continue
            s_from, s_to = (source.joints[source.bones.index(b)] for b in (bone, child))
            t_from, t_to = (goal.joints[goal.bones.index(b)] for b in (bone, child))
            wanted = self._axes @ (source.tpose_positions[s_to] - source.tpose_positions[s_from])
            swing_subtree(positions, world, parents, t_from, t_to, wanted)
        return positions, world

    def _source_world(self, translations: FloatArray, rotations: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The source's world rotation matrices (F, J, 3, 3) and its hips' place (F, 3): forward
        kinematics on matrices (a seventh of the quaternion form's cost)."""
        local = quat_to_matrix(quat_normalize(rotations))
        world = np.empty_like(local)
        for joint, parent in enumerate(self.source.skeleton.parents):
            world[:, joint] = local[:, joint] if parent < 0 else world[:, parent] @ local[:, joint]
        place: dict[int, FloatArray] = {}
        chain, joint = [], self._source_hips
        while joint >= 0:
            chain.append(joint)
            joint = self.source.skeleton.parents[joint]
        for joint in reversed(chain):
            parent = self.source.skeleton.parents[joint]
            offset = translations[:, joint]
            place[joint] = offset if parent < 0 else place[parent] + (world[:, parent] @ offset[..., None])[..., 0]
        return world, place[self._source_hips]

    def frames(self, translations: FloatArray, rotations: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Source frames (F, J, 3), (F, J, 4) -> target frames (F, Jt, 3), (F, Jt, 4)."""
        world, hips_position = self._source_world(translations, rotations)
        turned = world[:, self.source_joints] @ self._source_tpose_inverse  # U_b
        mapped_world = turned @ self._reference_world  # W'_b = U_b G R'_b
        frame_count = translations.shape[0]
        # Each mapped joint's parent's world rotation: a mapped ancestor's (or none: the
        # identity) times the rest rotations between them; one gather for all.
        anchors = np.concatenate([mapped_world, np.broadcast_to(np.eye(3), (frame_count, 1, 3, 3))], axis=1)
        parent_world = anchors[:, self._parent_anchor] @ self._parent_offset
        out_rotations = np.broadcast_to(self._rest_quats, (frame_count, *self._rest_quats.shape)).copy()
        out_rotations[:, self.target_joints] = matrix_to_quat(np.swapaxes(parent_world, -1, -2) @ mapped_world)
        out_translations = np.broadcast_to(self._rest_translations, (frame_count, *self._rest_translations.shape)).copy()
        travel = (hips_position - self._source_hips_rest) * self.travel_scale
        hips_world = self._target_hips_rest + travel
        if self.skeleton.parents[self._target_hips] >= 0:  # the joints above the hips are unmapped: at rest
            relative = (hips_world - self._hips_parent_position)[..., None]
            hips_parent_world = parent_world[:, 0]  # the hips are the first mapped joint
            out_translations[:, self._target_hips] = (np.swapaxes(hips_parent_world, -1, -2) @ relative)[..., 0]
        else:
            out_translations[:, self._target_hips] = hips_world
        return out_translations, out_rotations


def _parent_worlds(
    parents: tuple[int, ...], mapped: NDArray[np.intp], rest_local: FloatArray
) -> tuple[NDArray[np.intp], FloatArray]:
    """For each mapped joint, where its parent's world rotation comes from: the row of its
    nearest mapped ancestor (``len(mapped)``: none, the identity) and the product of the
    rest rotations from below that ancestor to the parent (unmapped joints keep theirs)."""
    row_of = {int(joint): row for row, joint in enumerate(mapped)}
    anchor = np.empty(len(parents), dtype=np.intp)
    offset = np.empty((len(parents), 3, 3))
    for joint, parent in enumerate(parents):  # parents first: each joint's world from its parent's
        if joint in row_of:
            anchor[joint], offset[joint] = row_of[joint], np.eye(3)
        elif parent < 0:
            anchor[joint], offset[joint] = len(mapped), rest_local[joint]
        else:
            anchor[joint], offset[joint] = anchor[parent], offset[parent] @ rest_local[joint]
    mapped_parents = [parents[int(joint)] for joint in mapped]
    if min(mapped_parents) < 0:  # a mapped root: its parent's world is the identity
        anchor, offset = np.append(anchor, len(mapped)), np.concatenate([offset, np.eye(3)[None]])
    return anchor[mapped_parents], offset[mapped_parents]


def skeleton_map_for(
    source: Skeleton, library: ClipLibrary | None, target: str | dict[str, Any], humanoid_map: HumanoidMap | None = None
) -> SkeletonMap:
    """The map from ``source`` (as a humanoid: its map the bundled one or ``humanoid_map``,
    its rest pose the library's where the library has its joints) to ``target``: a
    preset's name, or a rig as a start uploads it. ``TargetSkeletonError`` when either
    cannot be mapped."""
    try:
        retarget = retarget_for(source, library, humanoid_map)
    except HumanoidMapError as error:
        raise TargetSkeletonError(f"the served skeleton cannot be retargeted: {error}") from None
    if retarget is None:
        raise TargetSkeletonError("the served skeleton has no humanoid map (a --clips library's needs --humanoid-map)")
    rig = TargetSkeleton.preset(target) if isinstance(target, str) else TargetSkeleton.from_description(target)
    return SkeletonMap(retarget, rig)


def _hips_height(retarget: Retarget) -> float:
    """How high the hips stand above the lower foot in the rest pose (authored units)."""
    up = retarget.basis[:, 1]
    names = retarget.bones
    feet = [retarget.joints[names.index(f)] for f in ("LeftFoot", "RightFoot")]
    hips = retarget.rest_positions[retarget.joints[0]] @ up
    height = float(hips - min(retarget.rest_positions[f] @ up for f in feet))
    if height <= 1e-6:
        raise TargetSkeletonError(f"skeleton {retarget.map.name!r}: the rest pose's hips are not above its feet")
    return height
