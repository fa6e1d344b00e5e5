"""``start.target_skeleton``: the skeleton a session's frames come in, for clients that
cannot retarget (docs/PROTOCOL.md, "Your own skeleton").

Either a preset's name (``TARGET_SKELETON_PRESETS``: bundled rest poses and humanoid
maps, models/target_skeletons/) or the client's own rig: its humanoid map (``bones``:
Unity ``HumanBodyBones`` name -> joint name) and its rest pose, as joints
(``[{"name", "parent", "offset": [x, y, z], "rotation": [x, y, z, w]?}, ...]``, parents
first) or as a BVH file's text (``bvh``). Here the shape is checked; whether the rig can
be mapped (the humanoid bones it needs, a standing rest pose) is the server's check, with
the code ``unmappable_skeleton``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from gesturestream.protocol.errors import PeerError
from gesturestream.protocol.fields import COORDINATES, check_keys, choice, invalid, number

TARGET_SKELETON_PRESETS = ("mixamo", "ue5-mannequin", "vrm")  # the files in models/target_skeletons/, held equal by a test
MAX_TARGET_JOINTS = 256
MAX_TARGET_BONES = 64  # HumanBodyBones has 55 of the kind a map names
MAX_JOINT_NAME_CHARS = 64
MAX_BVH_CHARS = 60_000  # inside the 64 KiB a message before start may have
_KIND = "start.target_skeleton"
_FIELDS = frozenset({"name", "bones", "joints", "bvh", "coordinates", "units_per_metre"})
_JOINT_FIELDS = frozenset({"name", "parent", "offset", "rotation"})


@dataclass(frozen=True)
class TargetJoint:
    name: str
    parent: str | None
    offset: tuple[float, ...]  # (x, y, z)
    rotation: tuple[float, ...] = (0.0, 0.0, 0.0, 1.0)  # (x, y, z, w)


@dataclass(frozen=True)
class TargetSkeletonSpec:
    """What a start asked for: a preset, or a rig (joints or BVH text) with its map.
    Hashable (tuples), so the server can share one mapping among sessions that ask alike."""

    preset: str | None = None
    name: str = ""
    bones: tuple[tuple[str, str], ...] = ()
    joints: tuple[TargetJoint, ...] | None = None
    bvh: str | None = None
    coordinates: str = "authored"
    units_per_metre: float = 100.0

    def description(self) -> dict[str, Any]:
        """The rig as models/motion/skeleton_map.TargetSkeleton.from_description reads it."""
        described: dict[str, Any] = {
            "name": self.name,
            "bones": dict(self.bones),
            "coordinates": self.coordinates,
            "units_per_metre": self.units_per_metre,
        }
        if self.bvh is not None:
            described["bvh"] = self.bvh
        else:
            described["joints"] = [
                {"name": j.name, "parent": j.parent, "offset": list(j.offset), "rotation": list(j.rotation)}
                for j in self.joints or ()
            ]
        return described


def parse_target_skeleton(value: object) -> TargetSkeletonSpec | None:
    if value is None:
        return None
    if isinstance(value, str):
        if value not in TARGET_SKELETON_PRESETS:
            raise PeerError("unsupported_option", f"{_KIND}={value!r} is not one of {list(TARGET_SKELETON_PRESETS)}")
        return TargetSkeletonSpec(preset=value, name=value)
    if not isinstance(value, dict):
        raise invalid(f"{_KIND} must be a preset's name or an object (name, bones, joints or bvh)")
    check_keys(value, _FIELDS, _KIND)
    if ("joints" in value) == ("bvh" in value):
        raise invalid(f"{_KIND} needs its rest pose as exactly one of joints or bvh")
    name = _name(value.get("name"), "name")
    bones = _bones(value.get("bones"))
    coordinates = choice(value, "coordinates", "authored", COORDINATES, _KIND, "unsupported_option")
    units = number(value, "units_per_metre", 100.0, _KIND, minimum=1e-6, maximum=1e6)
    if "bvh" in value:
        bvh = value["bvh"]
        if not isinstance(bvh, str) or not bvh or len(bvh) > MAX_BVH_CHARS:
            raise invalid(f"{_KIND}.bvh must be a BVH file's text, 1 to {MAX_BVH_CHARS} characters")
        return TargetSkeletonSpec(name=name, bones=bones, bvh=bvh, coordinates=coordinates, units_per_metre=units)
    joints = value["joints"]
    if not isinstance(joints, list) or not 1 <= len(joints) <= MAX_TARGET_JOINTS:
        raise invalid(f"{_KIND}.joints must be a list of 1 to {MAX_TARGET_JOINTS} joints")
    parsed = tuple(_joint(joint, n) for n, joint in enumerate(joints))
    return TargetSkeletonSpec(name=name, bones=bones, joints=parsed, coordinates=coordinates, units_per_metre=units)


def _name(value: object, what: str) -> str:
    if not isinstance(value, str) or not 1 <= len(value) <= MAX_JOINT_NAME_CHARS:
        raise invalid(f"{_KIND}.{what} must be a string of 1 to {MAX_JOINT_NAME_CHARS} characters")
    if not value.isascii() or not value.isprintable():
        raise invalid(f"{_KIND}.{what} must be printable ASCII (LiveLink reads names as ASCII)")
    return value


def _bones(value: object) -> tuple[tuple[str, str], ...]:
    if not isinstance(value, dict) or not 1 <= len(value) <= MAX_TARGET_BONES:
        raise invalid(f"{_KIND}.bones must be an object of 1 to {MAX_TARGET_BONES} HumanBodyBones names -> joint names")
    return tuple((_name(bone, "bones"), _name(joint, f"bones.{bone}")) for bone, joint in sorted(value.items()))


def _joint(value: object, index: int) -> TargetJoint:
    where = f"joints[{index}]"
    if not isinstance(value, dict):
        raise invalid(f"{_KIND}.{where} must be an object (name, parent, offset, rotation)")
    check_keys(value, _JOINT_FIELDS, f"{_KIND}.{where}")
    parent = value.get("parent")
    return TargetJoint(
        name=_name(value.get("name"), f"{where}.name"),
        parent=None if parent is None else _name(parent, f"{where}.parent"),
        offset=_vector(value.get("offset"), 3, f"{where}.offset"),
        rotation=_vector(value.get("rotation", [0.0, 0.0, 0.0, 1.0]), 4, f"{where}.rotation"),
    )


def _vector(value: object, size: int, where: str) -> tuple[float, ...]:
    if not isinstance(value, list) or len(value) != size:
        raise invalid(f"{_KIND}.{where} must be {size} numbers")
    numbers = []
    for item in value:
        try:
            finite = not isinstance(item, bool) and isinstance(item, (int, float)) and math.isfinite(float(item))
        except OverflowError:  # a 400-digit JSON integer
            finite = False
        if not finite:
            raise invalid(f"{_KIND}.{where} must be {size} finite numbers")
        numbers.append(float(item))
    if size == 4 and math.fsum(v * v for v in numbers) < 1e-12:
        raise invalid(f"{_KIND}.{where} must not be zero (a rotation)")
    return tuple(numbers)
