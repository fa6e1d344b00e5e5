"""What a viewer sees of a talking body, in numbers (issue 28's measure).

The coupling figures (hand speed, pause ratio, loudness correlation) can be met by a body
that stands in an A-pose and flicks its hands; these cannot. Every figure is computed
from forward kinematics in the *body frame*: origin mid-shoulder, y up, x along the
shoulder line (projected to the horizontal), distances in arm lengths (upper arm +
forearm), so skeletons of any size and any facing compare. A hanging hand is near -1.

- ``hand_raised_share``: frames where either hand is above -0.6 (of speech frames when
  a speech mask is given);
- ``elbow_flexion_deg``: mean angle between upper arm and forearm (0 = straight);
- ``hand_spread``: RMS distance of each hand from its own mean position, mean of both;
- ``left_right_height_r``: Pearson r of the two hands' heights;
- ``one_hand_alone_share``: frames where one hand moves faster than
  ``MOVING_ARM_PER_S`` (arm lengths/s) and the other at less than a third of its speed;
- ``hand_pcs_90``: principal components of the two hands' positions (6-D) that explain
  90 % of their variance;
- ``head_vs_chest_p95_deg``: 95th percentile of the head's rotation relative to the
  chest, away from its median (a fixed neck tilt is not motion);
- ``chest_speed_deg_s``: the chest's mean world angular speed;
- ``hip_sway_cm``: std of the hips' horizontal position (both axes, cm);
- ``zero_elbow_accel_share``: frames whose elbow angular acceleration (local rotation)
  is below ``ZERO_ACCEL_RAD_S2``: Slerp between keyframes makes it exactly zero;
- ``phase_lock``: for periods 2-6 frames, the phase-folded mean |hand acceleration|
  over its mean, the largest: 1 for motion with no grid, the interval's ratio for
  motion that changes only on keyframes;
- ``hand_speed`` (arm lengths/s), ``hand_jerk`` (arm lengths/s^3), ``foot_slide_cm_s``
  (toe horizontal speed while the toe is within 2 cm of its lowest, median);
- ``hand_jerk_at_15_fps``: the jerk of the hands taken every ``round(fps / 15)`` frames:
  finite-difference jerk grows with the frame rate, so motion at 30 fps and the BEAT
  reference (15 fps) compare only at one rate, the reference's (the table's column).

numpy only (no torch): the server's dependencies compute it.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import quat_conjugate, quat_multiply, quat_to_axis_angle
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics

Array = NDArray[np.float64]
RAISED_HEIGHT = -0.6  # arm lengths below the shoulders
MOVING_ARM_PER_S = 0.3
ZERO_ACCEL_RAD_S2 = 0.05
PHASE_PERIODS = range(2, 7)
FOOT_CONTACT_CM = 2.0

# Role -> joint names in the skeletons we meet: Bandai Namco, GENEA 2022, BEAT (Mixamo-like).
ROLES: dict[str, tuple[str, ...]] = {
    "hips": ("Hips", "b_root"),
    "chest": ("Chest", "b_spine3", "Spine3", "Spine2"),
    "head": ("Head", "b_head"),
    "upper_l": ("UpperArm_L", "b_l_arm", "LeftArm"),
    "lower_l": ("LowerArm_L", "b_l_forearm", "LeftForeArm"),
    "hand_l": ("Hand_L", "b_l_wrist", "LeftHand"),
    "upper_r": ("UpperArm_R", "b_r_arm", "RightArm"),
    "lower_r": ("LowerArm_R", "b_r_forearm", "RightForeArm"),
    "hand_r": ("Hand_R", "b_r_wrist", "RightHand"),
    "toe_l": ("Toes_L", "LeftToeBase", "b_l_toe", "b_l_foot"),
    "toe_r": ("Toes_R", "RightToeBase", "b_r_toe", "b_r_foot"),
}


JERK_COMPARED_AT_FPS = 15.0  # the BEAT reference's true rate


@dataclass(frozen=True)
class BodyStats:
    hand_raised_share: float
    elbow_flexion_deg: float
    hand_spread: float
    left_right_height_r: float
    one_hand_alone_share: float
    hand_pcs_90: int
    head_vs_chest_p95_deg: float
    chest_speed_deg_s: float
    hip_sway_cm: float
    zero_elbow_accel_share: float
    phase_lock: float
    hand_speed: float
    hand_jerk: float
    foot_slide_cm_s: float
    hand_jerk_at_15_fps: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def joint_roles(skeleton: Skeleton) -> dict[str, int]:
    names = list(skeleton.names)
    roles = {}
    for role, candidates in ROLES.items():
        found = next((names.index(c) for c in candidates if c in names), None)
        if found is None:
            raise ValueError(f"no {role} joint among {names[:8]}...: expected one of {candidates}")
        roles[role] = found
    return roles


@dataclass(frozen=True)
class BodyFrame:
    """Hand positions in the body frame (F, 2, 3), arm lengths; index 0 left, 1 right."""

    hands: Array
    arm_length_cm: float


def shoulder_frame(positions: Array, left_upper_arm: int, right_upper_arm: int) -> tuple[Array, Array]:
    """Per frame the body frame's origin (F, 3: mid-shoulder, the upper arms' heads) and
    axes (F, 3, 3; rows x toward the right shoulder, horizontal; y up; z forward)."""
    left, right = positions[:, left_upper_arm], positions[:, right_upper_arm]
    origin = (right + left) / 2
    across = right - left
    across[:, 1] = 0.0
    across /= np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-9)
    up = np.broadcast_to(np.array([0.0, 1.0, 0.0]), across.shape)
    return origin, np.stack([across, up, np.cross(up, across)], axis=1)  # right-handed


def body_frame(positions: Array, roles: dict[str, int]) -> BodyFrame:
    upper = [roles["upper_l"], roles["upper_r"]]
    lower = [roles["lower_l"], roles["lower_r"]]
    hands = [roles["hand_l"], roles["hand_r"]]
    arm_cm = float(
        np.median(
            np.linalg.norm(positions[:, lower] - positions[:, upper], axis=-1)
            + np.linalg.norm(positions[:, hands] - positions[:, lower], axis=-1)
        )
    )
    origin, basis = shoulder_frame(positions, roles["upper_l"], roles["upper_r"])
    relative = positions[:, hands] - origin[:, None]
    local = np.einsum("fij,fhj->fhi", basis, relative) / max(arm_cm, 1e-9)
    return BodyFrame(local, arm_cm)


def _angle_deg(a: Array, b: Array) -> Array:
    cosine = np.sum(a * b, axis=-1) / np.maximum(np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1), 1e-9)
    return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def _correlation(a: Array, b: Array) -> float:
    if len(a) < 3 or a.std() < 1e-9 or b.std() < 1e-9:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def _relative_angle_rad(first: Array, second: Array) -> Array:
    """Angle of ``first^-1 second`` per frame."""
    return np.linalg.norm(quat_to_axis_angle(quat_multiply(quat_conjugate(first), second)), axis=-1)


def phase_lock(acceleration: Array) -> float:
    """(F,) |acceleration| -> the largest phase-folded mean over its mean, periods 2-6."""
    mean = float(acceleration.mean()) if len(acceleration) else 0.0
    if mean <= 0:
        return float("nan")
    best = 0.0
    for period in PHASE_PERIODS:
        usable = len(acceleration) // period * period
        if usable < 4 * period:
            continue
        folded = acceleration[:usable].reshape(-1, period).mean(axis=0)
        best = max(best, float(folded.max()) / mean)
    return best


def body_stats(
    skeleton: Skeleton, translations: Array, rotations: Array, fps: float, speech: NDArray[np.bool_] | None = None
) -> BodyStats:
    """The figures for one take; ``speech`` (F,) restricts the hand-raised share."""
    roles = joint_roles(skeleton)
    positions, world = forward_kinematics(skeleton.parents, translations, rotations)
    frame = body_frame(positions, roles)
    hands = frame.hands
    height = hands[..., 1]
    raised: NDArray[np.bool_] = np.asarray((height > RAISED_HEIGHT).any(axis=1))
    if speech is not None and speech.any():
        raised = raised[speech[: len(raised)]]
    upper_vec = positions[:, [roles["lower_l"], roles["lower_r"]]] - positions[:, [roles["upper_l"], roles["upper_r"]]]
    fore_vec = positions[:, [roles["hand_l"], roles["hand_r"]]] - positions[:, [roles["lower_l"], roles["lower_r"]]]
    flexion = _angle_deg(upper_vec, fore_vec)
    spread = np.sqrt(np.sum((hands - hands.mean(axis=0)) ** 2, axis=-1).mean(axis=0)).mean()
    velocity = np.diff(hands, axis=0) * fps  # (F-1, 2, 3)
    speed = np.linalg.norm(velocity, axis=-1)
    fast = speed > MOVING_ARM_PER_S
    alone = (fast[:, 0] & (speed[:, 1] < speed[:, 0] / 3)) | (fast[:, 1] & (speed[:, 0] < speed[:, 1] / 3))
    flat = hands.reshape(len(hands), -1)
    variance = np.sort(np.linalg.eigvalsh(np.cov(flat.T)))[::-1] if len(flat) > 2 else np.ones(1)
    share = np.cumsum(variance) / max(variance.sum(), 1e-12)
    head_rel = quat_multiply(quat_conjugate(world[:, roles["chest"]]), world[:, roles["head"]])
    median_rel = _median_rotation(head_rel)
    head_angle = np.degrees(_relative_angle_rad(np.broadcast_to(median_rel, head_rel.shape), head_rel))
    chest = world[:, roles["chest"]]
    chest_speed = np.degrees(_relative_angle_rad(chest[:-1], chest[1:])) * fps
    hips = positions[:, roles["hips"]][:, [0, 2]]
    elbow_local = rotations[:, [roles["lower_l"], roles["lower_r"]]]
    elbow_velocity = quat_to_axis_angle(quat_multiply(quat_conjugate(elbow_local[:-1]), elbow_local[1:])) * fps
    elbow_accel = np.linalg.norm(np.diff(elbow_velocity, axis=0), axis=-1) * fps  # (F-2, 2)
    hand_accel = np.linalg.norm(np.diff(velocity, axis=0), axis=-1).mean(axis=1) * fps
    jerk = _jerk(hands, fps)
    step = max(1, round(fps / JERK_COMPARED_AT_FPS))
    return BodyStats(
        hand_raised_share=float(raised.mean()) if raised.size else float("nan"),
        elbow_flexion_deg=float(flexion.mean()),
        hand_spread=float(spread),
        left_right_height_r=_correlation(height[:, 0], height[:, 1]),
        one_hand_alone_share=float(alone.mean()) if alone.size else float("nan"),
        hand_pcs_90=int(np.searchsorted(share, 0.9) + 1),
        head_vs_chest_p95_deg=float(np.percentile(head_angle, 95)),
        chest_speed_deg_s=float(chest_speed.mean()) if chest_speed.size else 0.0,
        hip_sway_cm=float(np.sqrt(hips.var(axis=0).sum())),
        zero_elbow_accel_share=float((elbow_accel < ZERO_ACCEL_RAD_S2).mean()) if elbow_accel.size else float("nan"),
        phase_lock=phase_lock(hand_accel),
        hand_speed=float(speed.mean()) if speed.size else 0.0,
        hand_jerk=float(jerk),
        foot_slide_cm_s=_foot_slide(positions, [roles["toe_l"], roles["toe_r"]], fps),
        hand_jerk_at_15_fps=_jerk(hands[::step], fps / step),
    )


def _jerk(hands: Array, fps: float) -> float:
    """Mean |third difference| of the hands' places (arm lengths/s^3)."""
    return float(np.linalg.norm(np.diff(hands, n=3, axis=0), axis=-1).mean() * fps**3) if len(hands) > 3 else 0.0


def _median_rotation(quats: Array) -> Array:
    """A robust centre of a set of rotations: the normalised mean after aligning signs."""
    reference = quats[len(quats) // 2]
    aligned = np.where((quats @ reference)[:, None] < 0, -quats, quats)
    centre = np.median(aligned, axis=0)
    return centre / max(float(np.linalg.norm(centre)), 1e-12)


def _foot_slide(positions: Array, toes: list[int], fps: float) -> float:
    toe = positions[:, toes]
    on_ground = toe[1:, :, 1] < toe[..., 1].min(axis=0) + FOOT_CONTACT_CM
    horizontal = np.linalg.norm(np.diff(toe[..., [0, 2]], axis=0), axis=-1) * fps
    return float(np.median(horizontal[on_ground])) if on_ground.any() else 0.0


def hand_heights(skeleton: Skeleton, translations: Array, rotations: Array) -> Array:
    """(F, 2) the hands' heights in arm lengths below the shoulders: for comparing runs."""
    positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
    return body_frame(positions, joint_roles(skeleton)).hands[..., 1]


def pair_correlation(first: Array, second: Array) -> float:
    """Mean over both hands of the Pearson r of two runs' hand heights (F, 2)."""
    frames = min(len(first), len(second))
    values = [_correlation(first[:frames, h], second[:frames, h]) for h in range(2)]
    return float(np.nanmean(values)) if not all(np.isnan(values)) else float("nan")


def mean_stats(rows: list[BodyStats]) -> dict[str, float]:
    dicts = [r.as_dict() for r in rows]
    return {k: round(float(np.nanmean([d[k] for d in dicts])), 4) for k in dicts[0]}


def bvh_body_stats(path: Any, target_fps: float = 30.0, fps: float | None = None) -> dict[str, float]:
    """The figures of a BVH file, decimated to ``target_fps`` (whole ratios) so capture at
    120 fps compares with served motion at 30. ``fps`` overrides the header's frame time
    (the BEAT reference holds 957 frames at 15 fps under a header of 7669 at 120: the
    cache it comes from decimated the frames and kept the header)."""
    from gesturestream.models.motion.bvh import read_bvh

    motion = read_bvh(path, short_ok=True)
    rate = fps or motion.fps
    step = max(1, round(rate / target_fps))
    translations = motion.local_translations()[::step]
    rotations = motion.local_rotations()[::step]
    return body_stats(motion.skeleton, translations, rotations, rate / step).as_dict()


# (column, key, the bar as text) for the markdown table.
TABLE_COLUMNS = (
    ("hand raised", "hand_raised_share", ">= 0.35"),
    ("elbow deg", "elbow_flexion_deg", ">= 50"),
    ("spread", "hand_spread", ">= 0.3"),
    ("L-R r", "left_right_height_r", "<= 0.6"),
    ("one hand", "one_hand_alone_share", ">= 0.15"),
    ("PCs 90%", "hand_pcs_90", ""),
    ("head deg p95", "head_vs_chest_p95_deg", ">= 8"),
    ("chest deg/s", "chest_speed_deg_s", ">= 8"),
    ("hip sway cm", "hip_sway_cm", ">= 2"),
    ("zero accel", "zero_elbow_accel_share", "<= 0.2"),
    ("phase lock", "phase_lock", "<= 1.3"),
    ("jerk at 15 fps", "hand_jerk_at_15_fps", "0.5-2x ref"),
    ("speakers r", "speakers_hand_height_r", "<= 0.7"),
    ("seeds r", "seeds_hand_height_r", "<= 0.9"),
)


def body_table(rows: dict[str, dict[str, float]]) -> str:
    """Markdown: one row per (name -> figures), the bars in the second line."""
    head = "| run | " + " | ".join(c for c, _, _ in TABLE_COLUMNS) + " |"
    bars = "| bar | " + " | ".join(b for _, _, b in TABLE_COLUMNS) + " |"
    lines = [head, "|---|" + "---|" * len(TABLE_COLUMNS), bars]
    for name, row in rows.items():
        cells = [f"{row[key]:.2f}" if key in row else "-" for _, key, _ in TABLE_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
