"""The corpus's inverse kinematics on the Bandai skeleton: the rig (arms, hips, chest,
head), the body's mid-shoulder axes, a two-bone solve (arm onto a hand target, leg onto
its ankle) that keeps each bone's twist, and a weight shift that keeps the feet."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.humanoid import rotation_between
from gesturestream.models.motion.rotations import matrix_to_quat, quat_conjugate, quat_multiply, quat_rotate
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics
from gesturestream.training.body_stats import shoulder_frame

Array = NDArray[np.float64]
LEG_REACH = 0.98  # of a leg's length: the knee never locks straight


@dataclass(frozen=True)
class Arm:
    upper: int  # the joint at the shoulder ball (UpperArm_*)
    lower: int  # the elbow
    hand: int
    side: float  # +1 right, -1 left


@dataclass(frozen=True)
class Rig:
    skeleton: Skeleton
    arms: dict[str, Arm]
    hips: int
    chest: int
    head: int

    @classmethod
    def of(cls, skeleton: Skeleton) -> Rig:
        names = list(skeleton.names)
        arms = {
            side: Arm(names.index(f"UpperArm_{side}"), names.index(f"LowerArm_{side}"), names.index(f"Hand_{side}"), sign)
            for side, sign in (("R", 1.0), ("L", -1.0))
        }
        return cls(skeleton, arms, names.index("Hips"), names.index("Chest"), names.index("Head"))


def body_axes(positions: Array, rig: Rig) -> tuple[Array, Array, float]:
    """Per frame the mid-shoulder origin (F, 3) and axes (F, 3, 3: rows x, y, z), and
    the arm length (cm) of the skeleton's rest offsets."""
    right, left = rig.arms["R"], rig.arms["L"]
    origin, axes = shoulder_frame(positions, left.upper, right.upper)
    offsets = rig.skeleton.offsets
    arm_cm = float(np.linalg.norm(offsets[right.lower]) + np.linalg.norm(offsets[right.hand]))
    return origin, axes, arm_cm


def solve_arm(rig: Rig, arm: Arm, translations: Array, rotations: Array, targets_world: Array, axes: Array) -> Array:
    """Local rotations (F, 2, 4) of the upper arm and elbow that put the hand on
    ``targets_world`` (F, 3) (clamped to the arm's reach), the elbow toward a pole down,
    out and back; each the smallest swing of the given pose's bone."""
    pole = -axes[:, 1] + 0.6 * arm.side * axes[:, 0] - 0.3 * axes[:, 2]
    return solve_two_bone(rig.skeleton, (arm.upper, arm.lower, arm.hand), translations, rotations, targets_world, pole)


def solve_two_bone(
    skeleton: Skeleton, chain: tuple[int, int, int], translations: Array, rotations: Array, targets: Array, pole: Array
) -> Array:
    """Local rotations (F, 2, 4) of a chain's first two joints (shoulder and elbow, hip
    and knee) that put its third on ``targets`` (F, 3), clamped to the chain's reach, the
    middle joint toward ``pole`` (F, 3); each the smallest swing of the given pose's bone
    (its twist kept)."""
    first, middle, end = chain
    offsets = skeleton.offsets
    upper_len, lower_len = float(np.linalg.norm(offsets[middle])), float(np.linalg.norm(offsets[end]))
    positions, world = forward_kinematics(skeleton.parents, translations, rotations)
    root = positions[:, first]
    reach = targets - root
    distance = np.linalg.norm(reach, axis=-1, keepdims=True)
    direction = reach / np.maximum(distance, 1e-9)
    distance = np.clip(distance, abs(upper_len - lower_len) + 1e-3, 0.995 * (upper_len + lower_len))
    cos_first = (upper_len**2 + distance**2 - lower_len**2) / (2 * upper_len * distance)
    pole = pole - np.sum(pole * direction, axis=-1, keepdims=True) * direction
    pole /= np.maximum(np.linalg.norm(pole, axis=-1, keepdims=True), 1e-9)
    sin_first = np.sqrt(np.clip(1 - cos_first**2, 0.0, 1.0))
    joint = root + upper_len * (cos_first * direction + sin_first * pole)
    tip = root + distance * direction
    parent_world = world[:, skeleton.parents[first]]
    upper_world = _swing(world[:, first], offsets[middle], joint - root)
    upper_local = quat_multiply(quat_conjugate(parent_world), upper_world)
    lower_world = _swing(quat_multiply(upper_world, rotations[:, middle]), offsets[end], tip - joint)
    lower_local = quat_multiply(quat_conjugate(upper_world), lower_world)
    return np.stack([upper_local, lower_local], axis=1)


def shift_weight(skeleton: Skeleton, translations: Array, rotations: Array, shift_cm: Array) -> tuple[Array, Array]:
    """The hips moved by ``shift_cm`` (F, 3, world) with both feet kept where they were
    (two-bone IK of each leg onto its ankle, the knee toward the body's front, the foot's
    world rotation kept): a weight shift that does not slide the feet."""
    names = list(skeleton.names)
    hips = names.index("Hips")
    positions, world = forward_kinematics(skeleton.parents, translations, rotations)
    rig_axes = body_axes(positions, Rig.of(skeleton))[1]
    moved_t, moved_r = translations.copy(), rotations.copy()
    moved_t[:, hips] += shift_cm
    chains = [(names.index(f"UpperLeg_{s}"), names.index(f"LowerLeg_{s}"), names.index(f"Foot_{s}")) for s in ("L", "R")]
    # A standing leg is nearly straight: where the shift asks more than LEG_REACH of a
    # leg's length, the hips come down by what it lacks (a weight shift lowers them).
    drop = np.zeros(len(translations))
    for chain in chains:
        length = LEG_REACH * float(np.linalg.norm(skeleton.offsets[chain[1]]) + np.linalg.norm(skeleton.offsets[chain[2]]))
        gap = positions[:, chain[0]] + shift_cm - positions[:, chain[2]]
        horizontal = np.linalg.norm(gap[:, [0, 2]], axis=-1)
        allowed = np.sqrt(np.maximum(length**2 - horizontal**2, 0.0))
        drop = np.maximum(drop, gap[:, 1] - allowed)
    moved_t[:, hips, 1] -= drop
    for chain in chains:
        solved = solve_two_bone(skeleton, chain, moved_t, moved_r, positions[:, chain[2]], rig_axes[:, 2])
        moved_r[:, [chain[0], chain[1]]] = solved
        _, new_world = forward_kinematics(skeleton.parents, moved_t, moved_r)
        moved_r[:, chain[2]] = quat_multiply(quat_conjugate(new_world[:, chain[1]]), world[:, chain[2]])
    return moved_t, moved_r


def _swing(world_rotation: Array, bone_offset: Array, wanted: Array) -> Array:
    """``world_rotation`` (F, 4) turned by the smallest rotation that takes its bone
    (local ``bone_offset``) onto the direction ``wanted`` (F, 3)."""
    current = quat_rotate(world_rotation, np.broadcast_to(bone_offset, wanted.shape))
    turn = np.stack([matrix_to_quat(rotation_between(c, w)) for c, w in zip(current, wanted, strict=True)])
    return quat_multiply(turn, world_rotation)
