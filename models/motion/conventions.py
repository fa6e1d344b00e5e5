"""Coordinate conventions a client can ask for, applied to parent-relative transforms.

The authored frame is the BVH one: right-handed, Y up, centimetres (true of the Bandai
Namco and GENEA data; BVH itself states no unit). A target convention is a change of
basis ``C = scale * P`` with ``P`` a signed permutation (det -1 flips handedness).
Conjugating every joint's transform by ``C`` maps the whole pose, so per joint:
``location' = scale * P @ location`` and ``R' = P @ R @ P.T``. On quaternions that is
``(x, y, z)' = det(P) * P @ (x, y, z)``, ``w' = w``: the rotation axis is a pseudovector
and the angle is unchanged (sign then chosen with w >= 0, as everywhere).

- ``authored``: unchanged.
- ``unreal``: centimetres, Z up, left-handed: ``(x, y, z) -> (x, z, y)``, the axis swap
  Unreal's FBX importer applies to Y-up files, so a character facing +Z in the BVH faces
  +Y, like the UE mannequin.
- ``unity``: metres, Y up, left-handed: ``(x, y, z) -> (-x, y, z) / 100``, the mirror
  Unity's FBX importer applies.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from gesturestream.models.motion.rotations import FloatArray, quat_canonical, quat_normalize


@dataclass(frozen=True)
class CoordinateConvention:
    name: str
    basis: FloatArray  # (3, 3) signed permutation
    scale: float  # target units per authored unit
    units: str
    up_axis: str
    handedness: str

    def convert_locations(self, locations: FloatArray) -> FloatArray:
        return self.scale * (np.asarray(locations) @ self.basis.T)

    def convert_rotations(self, rotations_xyzw: FloatArray) -> FloatArray:
        if self.name == "authored":
            return np.asarray(rotations_xyzw, dtype=np.float64)
        q = quat_normalize(rotations_xyzw)
        converted = np.empty_like(q)
        converted[..., :3] = q[..., :3] @ self._axis_map
        converted[..., 3] = q[..., 3]
        return quat_canonical(converted)

    def to_authored_locations(self, locations: FloatArray) -> FloatArray:
        """The inverse of ``convert_locations`` (P is orthogonal: P^-1 = P^T)."""
        return (np.asarray(locations, dtype=np.float64) / self.scale) @ self.basis

    def to_authored_rotations(self, rotations_xyzw: FloatArray) -> FloatArray:
        """The inverse of ``convert_rotations``: xyz = det(P) P^T xyz'."""
        if self.name == "authored":
            return np.asarray(rotations_xyzw, dtype=np.float64)
        q = quat_normalize(rotations_xyzw)
        authored = np.empty_like(q)
        authored[..., :3] = q[..., :3] @ np.linalg.inv(self._axis_map)
        authored[..., 3] = q[..., 3]
        return quat_canonical(authored)

    @cached_property
    def _axis_map(self) -> FloatArray:
        """``det(P) * P.T``: row vectors of quaternion axes times it give ``det(P) P xyz``."""
        return np.linalg.det(self.basis) * self.basis.T

    def describe(self) -> dict[str, str]:
        return {"coordinates": self.name, "units": self.units, "up_axis": self.up_axis, "handedness": self.handedness}


CONVENTIONS: dict[str, CoordinateConvention] = {
    "authored": CoordinateConvention("authored", np.eye(3), 1.0, "cm", "Y", "right"),
    "unreal": CoordinateConvention(
        "unreal", np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]]), 1.0, "cm", "Z", "left"
    ),
    "unity": CoordinateConvention("unity", np.diag([-1.0, 1.0, 1.0]), 0.01, "m", "Y", "left"),
}
