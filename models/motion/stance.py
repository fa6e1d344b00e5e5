"""Stance: the feet planted and the weight shifting, a layer on a generator's frames.

Two things a viewer sees in the speech decoder's legs (issue 28): its feet slide (0.5
cm/s median on the ground; its corpus 0.04, a standing person none) and its hips barely
sway (1.6 cm on the dev readers; a person standing to talk moves the weight from one
leg to the other every few seconds). Both are mended here, after the decoder:

- **Weight shifts.** The hips move along the body's left-right axis to the other leg
  every few seconds, each move a minimum-jerk transfer over ``shift_s``. How far and how
  often is the speaker's habit (drawn from the speaker id: speakers differ), when is the
  session's seed's; the offset is a function of the frame index alone, so a session's
  frames are the same under any chunking.
- **Planted feet.** Each foot stays where it landed: its ankle on its anchor (world
  position) and the foot's world rotation kept, the leg solved by two-bone IK with the
  knee toward the toes; where a shift asks more than the leg's reach the hips come down
  by what it lacks. A foot the generator lifts (``lift_cm`` above where it stood) or
  carries ``release_cm`` from its anchor is stepping: it follows the generator until it
  is down and slower than ``land_cm_s``, then plants there; the correction fades in and
  out over ``blend_frames`` so nothing pops.

Many sessions' frames in one call (``plant_rows``, row-wise: a row's numbers are those
it gets alone); one session's state between calls (``Stance``). numpy only. The layer
is part of a model as shipped: a model whose metadata has ``stance`` gets it
(tools/export_onnx.py ``--stance``), others serve their legs as decoded.
"""

from __future__ import annotations

import itertools
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import (
    FloatArray,
    cross3,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_rotate,
)

UP = np.array([0.0, 1.0, 0.0])  # the project's frames are y-up (models/motion/conventions.py)
LEG_REACH = 0.995  # of a leg's length: the knee never locks straight
LEG_NAMES = (("UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L"), ("UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R"))


@dataclass(frozen=True)
class StanceConfig:
    shift_cm: tuple[float, float] = (3.0, 6.0)  # a shift's distance from the centre: the speakers' range
    hold_s: tuple[float, float] = (2.0, 5.0)  # time on one leg between shifts: the speakers' range of means
    shift_s: float = 0.9  # one transfer's duration
    lift_cm: float = 3.0  # a foot this far above where it stood is stepping
    release_cm: float = 10.0  # ... or this far from its anchor
    land_cm_s: float = 10.0  # a stepping foot plants again when down and slower than this
    blend_frames: int = 6
    head_follow: float = 0.5  # the head moves this share of the hips' shift (the spine leans back over them)

    def __post_init__(self) -> None:
        if not 0.0 <= self.shift_cm[0] <= self.shift_cm[1] or not 0.0 < self.hold_s[0] <= self.hold_s[1]:
            raise ValueError("stance: shift_cm and hold_s are (low, high) with 0 <= low <= high (hold_s above 0)")
        if self.shift_s <= 0 or self.lift_cm <= 0 or self.release_cm <= 0 or self.land_cm_s <= 0 or self.blend_frames < 1:
            raise ValueError("stance: shift_s, lift_cm, release_cm, land_cm_s must be positive, blend_frames >= 1")

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "shift_cm": list(self.shift_cm), "hold_s": list(self.hold_s)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> StanceConfig:
        return cls(**{**data, "shift_cm": tuple(data["shift_cm"]), "hold_s": tuple(data["hold_s"])})


@dataclass(frozen=True)
class LegRig:
    """The joints the layer reads and writes, and the frames' static translations."""

    chain: tuple[int, ...]  # the root down to the hips, root first
    upper: tuple[int, int]  # (left, right) hip joints
    lower: tuple[int, int]  # knees
    foot: tuple[int, int]  # ankles
    toes: tuple[int, int]
    spine: int  # the hips' child that is not a leg: it leans
    head_offset: FloatArray  # (3,) the head from the spine's joint at rest, in the hips' frame
    translations: FloatArray  # (J, 3) every joint's local translation but the hips'

    @classmethod
    def of(cls, names: tuple[str, ...], parents: tuple[int, ...], hips: int, translations: FloatArray) -> LegRig:
        missing = [n for leg in LEG_NAMES for n in leg if n not in names]
        if missing:
            raise ValueError(f"stance: the skeleton has no {missing}")
        index = [[names.index(n) for n in leg] for leg in LEG_NAMES]
        chain = [hips]
        while parents[chain[0]] >= 0:
            chain.insert(0, parents[chain[0]])
        for leg in index:
            if parents[leg[0]] != hips or parents[leg[1]] != leg[0] or parents[leg[2]] != leg[1] or parents[leg[3]] != leg[2]:
                raise ValueError("stance: each leg must hang from the hips as hip, knee, ankle, toes")
        if "Head" not in names:
            raise ValueError("stance: the skeleton has no Head")
        path = [names.index("Head")]
        while parents[path[-1]] not in (hips, -1):
            path.append(parents[path[-1]])
        if parents[path[-1]] != hips:
            raise ValueError("stance: the Head does not hang from the hips")
        translations = np.asarray(translations, np.float64).copy()
        left, right = index
        return cls(tuple(chain), (left[0], right[0]), (left[1], right[1]), (left[2], right[2]), (left[3], right[3]),
                   path[-1], translations[path[:-1]].sum(axis=0), translations)  # fmt: skip


class WeightShift:
    """One session's weight shifts: the hips' offset (cm, + toward the right leg) per frame."""

    def __init__(self, config: StanceConfig, fps: float, speaker: int | None, seed: int) -> None:
        self.config, self.fps = config, fps
        self.set_speaker(speaker, seed)
        self._shift_frames = max(1, round(config.shift_s * fps))
        self._rng = np.random.default_rng([seed, 0x57A2CE])
        self._side = 1.0 if self._rng.random() < 0.5 else -1.0
        # Moves as (first frame, from cm, to cm); the session starts centred.
        self._starts: list[int] = [0]
        self._from: list[float] = [0.0]
        self._to: list[float] = [0.0]

    def set_speaker(self, speaker: int | None, seed: int) -> None:
        """The speaker's habit (the seed's for a session without one): how far and how
        often; moves already drawn stand."""
        config = self.config
        habit = np.random.default_rng([0x57A2CE, speaker if speaker is not None else seed]).uniform(size=2)
        self._distance_cm = config.shift_cm[0] + float(habit[0]) * (config.shift_cm[1] - config.shift_cm[0])
        self._hold_frames = self.fps * (config.hold_s[0] + float(habit[1]) * (config.hold_s[1] - config.hold_s[0]))

    def offsets_cm(self, first: int, count: int) -> FloatArray:
        """The offsets of frames ``first .. first + count - 1``."""
        while self._starts[-1] <= first + count:
            hold = round(self._hold_frames * self._rng.uniform(0.6, 1.4))
            self._starts.append(self._starts[-1] + self._shift_frames + hold)
            self._from.append(self._to[-1])
            self._to.append(self._side * self._distance_cm * self._rng.uniform(0.6, 1.0))
            self._side = -self._side
        # A few frames a call: plain floats cost less than a dozen numpy calls.
        starts, offsets, move = self._starts, [], 0
        for frame in range(first, first + count):
            while move + 1 < len(starts) and starts[move + 1] <= frame:
                move += 1
            t = min(1.0, (frame - starts[move]) / self._shift_frames)
            eased = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)  # minimum jerk
            offsets.append(self._from[move] + (self._to[move] - self._from[move]) * eased)
        del starts[:move], self._from[:move], self._to[:move]  # moves before ``first`` are not read again
        return np.array(offsets)


@dataclass(frozen=True)
class Feet:
    """Where each foot stands (left, right) and how planted it is."""

    anchor: FloatArray  # (2, 3) world ankle positions
    anchor_rotation: FloatArray  # (2, 4) world foot rotations there
    ground_cm: FloatArray  # (2,) each ankle's height where it first stood
    planted: NDArray[np.bool_]  # (2,)
    weight: FloatArray  # (2,) 1: on the anchor, 0: as generated
    last_ankle: FloatArray  # (2, 3) the generated ankle of the frame before
    steady: bool = True  # both planted at weight 1: the usual case, checked for many sessions at once


@dataclass(frozen=True)
class StanceRow:
    """One session's next frames: their weight-shift offsets and where the feet stand."""

    offsets_cm: FloatArray  # (frames,)
    feet: Feet | None  # None: the session's first frame plants them


class Stance:
    """One session's stance: its weight shifts and its feet between calls."""

    def __init__(self, config: StanceConfig, fps: float, speaker: int | None, seed: int) -> None:
        self.config = config
        self.fps = fps
        self._shift = WeightShift(config, fps, speaker, seed)
        self._feet: Feet | None = None
        self.frames_done = 0

    def set_speaker(self, speaker: int | None, seed: int) -> None:
        self._shift.set_speaker(speaker, seed)

    def row(self, count: int, gains: FloatArray | float = 1.0) -> StanceRow:
        """The next ``count`` frames' shifts, scaled by the session's motion gain (one per
        frame, or one for all: gain 0 stands still, as it holds the mean pose)."""
        return StanceRow(self._shift.offsets_cm(self.frames_done, count) * gains, self._feet)

    def advance(self, count: int, feet: Feet) -> None:
        self._feet = feet
        self.frames_done += count

    def apply(self, rig: LegRig, roots: FloatArray, rotations: FloatArray, gain: float = 1.0) -> tuple[FloatArray, FloatArray]:
        """This session's next frames alone: roots (n, 3), rotations (n, J, 4), changed copies."""
        if not len(roots):
            return roots, rotations
        row = self.row(len(roots), gain)
        [(out_roots, out_rotations, feet)] = plant_rows(rig, self.config, [row], [roots], [rotations], self.fps)
        self.advance(len(roots), feet)
        return out_roots, out_rotations


def _leg_forward_kinematics(
    rig: LegRig, roots: FloatArray, rotations: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """For frames (N): the hips' parent's world rotation (N, 4), the hips' world rotation
    (N, 4), and per leg (N, 2, ...) the world positions of hip, knee, ankle (N, 2, 3, 3)
    with the world rotations of thigh, shin, foot (N, 2, 3, 4)."""
    count = len(roots)
    hips, top = rig.chain[-1], rig.chain[0]
    position = roots if top == hips else np.broadcast_to(rig.translations[top], (count, 3))
    parent_rotation, rotation = np.broadcast_to([0.0, 0.0, 0.0, 1.0], (count, 4)), rotations[:, top]
    for joint in rig.chain[1:]:
        local = roots if joint == hips else rig.translations[joint]
        position = position + quat_rotate(rotation, np.broadcast_to(local, (count, 3)))
        parent_rotation, rotation = rotation, quat_multiply(rotation, rotations[:, joint])
    points, turns = np.empty((count, 2, 3, 3)), np.empty((count, 2, 3, 4))
    at, turn = np.broadcast_to(position[:, None], (count, 2, 3)), np.broadcast_to(rotation[:, None], (count, 2, 4))
    for level, joints in enumerate((rig.upper, rig.lower, rig.foot)):
        at = at + quat_rotate(turn, rig.translations[list(joints)])
        turn = quat_multiply(turn, rotations[:, list(joints)])
        points[:, :, level], turns[:, :, level] = at, turn
    return parent_rotation, rotation, points, turns


def _turn_between(current: FloatArray, wanted: FloatArray) -> FloatArray:
    """The smallest rotation (..., 4) taking direction ``current`` onto ``wanted`` (..., 3):
    the quaternion (a x b, |a||b| + a.b), normalised."""
    current = np.broadcast_to(current, wanted.shape)
    half = np.concatenate([cross3(current, wanted), np.zeros((*current.shape[:-1], 1))], axis=-1)
    half[..., 3] = np.sqrt(np.sum(current * current, -1) * np.sum(wanted * wanted, -1)) + np.sum(current * wanted, -1)
    return quat_normalize(half)


def _swing(rotation: FloatArray, current: FloatArray, wanted: FloatArray) -> FloatArray:
    """``rotation`` (..., 4) turned by the smallest rotation taking ``current`` onto ``wanted``."""
    return quat_multiply(_turn_between(current, wanted), rotation)


def _first_feet(ankles: FloatArray, foot_turns: FloatArray) -> Feet:
    """Both feet planted where a session's first frame puts them (ankles (2, 3))."""
    return Feet(ankles.copy(), foot_turns.copy(), ankles[:, 1].copy(), np.ones(2, bool), np.ones(2), ankles.copy())


def _steady_rows(config: StanceConfig, feet: list[Feet], spans: NDArray[np.intp], ankles: FloatArray) -> NDArray[np.bool_]:
    """Per row: its feet steady and every frame's ankles low and near their anchors, so
    its anchors stand unchanged (one check for all rows)."""
    counts = np.diff(spans)
    anchor = np.repeat(np.stack([f.anchor for f in feet]), counts, axis=0)  # (N, 2, 3)
    ground = np.repeat(np.stack([f.ground_cm for f in feet]), counts, axis=0)
    away = (ankles - anchor)[..., ::2]  # x and z
    ok = (ankles[..., 1] - ground < config.lift_cm) & (np.sum(away * away, -1) < config.release_cm**2)
    return np.logical_and.reduceat(ok.all(axis=1), spans[:-1]) & np.array([f.steady for f in feet])


def _feet_walk(
    config: StanceConfig, feet: Feet, ankles: FloatArray, foot_turns: FloatArray, fps: float
) -> tuple[FloatArray, FloatArray, FloatArray, Feet]:
    """One session's frames (n) frame by frame, a foot stepping or landing: each foot's
    anchor (n, 2, 3), anchor rotation (n, 2, 4) and weight (n, 2)."""
    count = len(ankles)
    anchor, anchor_turn = feet.anchor.copy(), feet.anchor_rotation.copy()
    planted, weight, last = feet.planted.copy(), feet.weight.copy(), feet.last_ankle
    anchors, turns, weights = np.empty((count, 2, 3)), np.empty((count, 2, 4)), np.empty((count, 2))
    step = 1.0 / config.blend_frames
    for f in range(count):
        ankle = ankles[f]
        height = ankle[:, 1] - feet.ground_cm
        away = np.linalg.norm((ankle - anchor)[:, [0, 2]], axis=-1)
        speed = np.linalg.norm((ankle - last)[:, [0, 2]], axis=-1) * fps
        lands = ~planted & (height < 0.5 * config.lift_cm) & (speed < config.land_cm_s)
        anchor[lands], anchor_turn[lands] = ankle[lands], foot_turns[f][lands]
        anchor[lands, 1] = feet.ground_cm[lands]  # on the floor it first stood on, not hovering
        planted = (planted & (height < config.lift_cm) & (away < config.release_cm)) | lands
        weight = np.clip(weight + np.where(planted, step, -step), 0.0, 1.0)
        anchors[f], turns[f], weights[f], last = anchor, anchor_turn, weight, ankle
    steady = bool(planted.all() and (weight == 1.0).all())
    after = Feet(anchor, anchor_turn, feet.ground_cm, planted, weight, ankles[-1].copy(), steady)
    return anchors, turns, weights, after


def _feet_targets(
    config: StanceConfig, rows: list[StanceRow], spans: NDArray[np.intp], shown: FloatArray, foot_turns: FloatArray, fps: float
) -> tuple[FloatArray, FloatArray, FloatArray, list[Feet]]:
    """Every row's anchors (N, 2, 3), anchor rotations (N, 2, 4), weights (N, 2, 1) and
    feet after its frames: steady rows in one pass, a stepping one frame by frame."""
    feet = [
        row.feet if row.feet is not None else _first_feet(shown[a], foot_turns[a]) for row, a in zip(rows, spans, strict=False)
    ]
    steady = _steady_rows(config, feet, spans, shown)
    counts = np.diff(spans)
    anchors = np.repeat(np.stack([f.anchor for f in feet]), counts, axis=0)
    turns = np.repeat(np.stack([f.anchor_rotation for f in feet]), counts, axis=0)
    weights = np.ones((len(shown), 2, 1))
    after = []
    for r, (a, b) in enumerate(itertools.pairwise(spans)):
        if steady[r]:
            f = feet[r]
            after.append(Feet(f.anchor, f.anchor_rotation, f.ground_cm, f.planted, f.weight, shown[b - 1].copy()))
            continue
        anchors[a:b], turns[a:b], weight, state = _feet_walk(config, feet[r], shown[a:b], foot_turns[a:b], fps)
        weights[a:b, :, 0] = weight
        after.append(state)
    return anchors, turns, weights, after


def plant_rows(
    rig: LegRig, config: StanceConfig, rows: list[StanceRow], roots: list[FloatArray], rotations: list[FloatArray],
    fps: float = 30.0,
) -> list[tuple[FloatArray, FloatArray, Feet]]:  # fmt: skip
    """Each row's frames (roots (n, 3), rotations (n, J, 4)) with its weight shifts and
    its feet planted: new roots and rotations (copies) and where the feet stand after."""
    spans = np.cumsum([0, *(len(r) for r in roots)])
    root, turn = np.concatenate(roots), np.concatenate(rotations)
    parent_turn, hips_turn, points, turns = _leg_forward_kinematics(rig, root, turn)
    lateral = quat_rotate(hips_turn, rig.translations[rig.upper[1]] - rig.translations[rig.upper[0]])
    lateral[:, 1] = 0.0
    lateral /= np.maximum(np.linalg.norm(lateral, axis=-1, keepdims=True), 1e-9)
    shift = np.concatenate([row.offsets_cm for row in rows])[:, None] * lateral  # (N, 3) world
    shown = points[:, :, 2] + shift[:, None]  # the generated ankles where the shift puts them
    anchors, kept, weight, states = _feet_targets(config, rows, spans, shown, turns[:, :, 2], fps)
    target = weight * anchors + (1.0 - weight) * shown
    move, thigh_turn, shin_turn = _solve_legs(rig, points, turns, turn, shift, target)
    # The foot's world rotation: its anchor's, faded with the weight (sign-aligned lerp).
    generated = turns[:, :, 2]
    kept = np.where(np.sum(generated * kept, -1, keepdims=True) < 0, -kept, kept)
    foot_turn = quat_normalize(weight * kept + (1.0 - weight) * generated)
    # Each leg joint's local rotation, parent^-1 * world, for the three in one call.
    parents = np.stack([np.broadcast_to(hips_turn[:, None], thigh_turn.shape), thigh_turn, shin_turn], axis=2)
    local = quat_multiply(quat_conjugate(parents), np.stack([thigh_turn, shin_turn, foot_turn], axis=2))
    out_turn = turn.copy()
    out_turn[:, list(rig.upper)], out_turn[:, list(rig.lower)], out_turn[:, list(rig.foot)] = (
        local[:, :, 0],
        local[:, :, 1],
        local[:, :, 2],
    )
    # The spine leans back over the shifted hips so the head moves only head_follow of it
    # (the lean in the hips' frame: the head's rest offset against the shift there).
    back = (1.0 - config.head_follow) * quat_rotate(quat_conjugate(hips_turn), shift)
    out_turn[:, rig.spine] = quat_multiply(_turn_between(rig.head_offset, rig.head_offset - back), turn[:, rig.spine])
    out_root = root + quat_rotate(quat_conjugate(parent_turn), move)
    return [(out_root[a:b], out_turn[a:b], feet) for a, b, feet in zip(spans[:-1], spans[1:], states, strict=True)]


def _solve_legs(
    rig: LegRig, points: FloatArray, turns: FloatArray, turn: FloatArray, shift: FloatArray, target: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The hips' move (N, 3: the shift, and down where a leg cannot reach) and each leg's
    thigh and shin world rotations (N, 2, 4) that put its ankle on ``target`` (N, 2, 3):
    two-bone IK, the knee toward the toes (the foot's forward, level)."""
    thigh = np.linalg.norm(rig.translations[list(rig.lower)], axis=-1)
    shin = np.linalg.norm(rig.translations[list(rig.foot)], axis=-1)
    longest = LEG_REACH * (thigh + shin)
    gap = points[:, :, 0] + shift[:, None] - target
    horizontal = np.linalg.norm(gap[..., [0, 2]], axis=-1)
    drop = np.max(gap[..., 1] - np.sqrt(np.maximum(longest**2 - horizontal**2, 0.0)), axis=1)
    move = shift - np.maximum(drop, 0.0)[:, None] * UP
    hip = points[:, :, 0] + move[:, None]
    reach = target - hip
    distance = np.linalg.norm(reach, axis=-1, keepdims=True)
    direction = reach / np.maximum(distance, 1e-9)
    distance = np.clip(distance, np.abs(thigh - shin)[:, None] + 1e-3, longest[:, None])
    pole = quat_rotate(turns[:, :, 2], rig.translations[list(rig.toes)])
    pole[..., 1] = 0.0
    pole = pole - np.sum(pole * direction, -1, keepdims=True) * direction
    pole /= np.maximum(np.linalg.norm(pole, axis=-1, keepdims=True), 1e-9)
    cos_hip = (thigh[:, None] ** 2 + distance**2 - shin[:, None] ** 2) / (2.0 * thigh[:, None] * distance)
    knee = hip + thigh[:, None] * (cos_hip * direction + np.sqrt(np.clip(1.0 - cos_hip**2, 0.0, 1.0)) * pole)
    thigh_turn = _swing(turns[:, :, 0], points[:, :, 1] - points[:, :, 0], knee - hip)  # the thigh as generated: hip to knee
    shin_turn = quat_multiply(thigh_turn, turn[:, list(rig.lower)])
    shin_turn = _swing(shin_turn, quat_rotate(shin_turn, rig.translations[list(rig.foot)]), hip + distance * direction - knee)
    return move, thigh_turn, shin_turn
