"""Gestures with a vocabulary, two hands and a living trunk: the corpus's speech layer.

The previous layer (tools/corpus/prosody.py) lifted both arms toward one pose and added
loudness bumps: a model trained on it stood in an A-pose with both hands flicking
together (issue 28: a hand raised 0.07 % of the time, left-right hand-height r 0.99,
head frozen). What a talking person does instead, and what this layer composes, per take:

- **phrases**: runs of speech (the voice's loudness, ``prosody.frame_loudness``) joined
  across gaps shorter than ``JOIN_GAP_S``; each phrase is cut into gesture *units* of
  a speaker's own length;
- **a unit**: one pose of the vocabulary (``POSES``: palm up in front, point, hand to
  chest, spread, low beat, raise) held in gesture space by the right hand, the left or
  both (the speaker's handedness), entered with a preparation and left with a
  retraction (Hann-smoothed steps, ``PREPARATION_S``), its strokes on the loud syllables
  (``prosody.beat_weights``: a louder syllable, a larger stroke) along the pose's own
  stroke direction, and a slow drift while it holds;
- **the choice** of hand and pose is the speaker's habit (weights per speaker) and the
  phrase onset's loudness (a loud onset takes both hands and the open poses), so what
  the model must guess from the audio is as small as the corpus can make it;
- **hands** reach their targets by two-bone IK (``solve_arm``): the elbow on the circle
  the upper arm and forearm allow, toward a pole down and out; the arm's local
  rotations are the smallest swings of the composed pose's bones (their twist kept);
- **head and trunk**: nods on the strokes, slow turns and tilts of the head, the chest
  leaning into the gesturing side and forward on loud phrases, all also in pauses
  (slower): a body that keeps living;
- **speakers** differ in handedness, gesture height and width, tempo, amplitude, pose
  preferences and head activity (``speaker_habits``: seeded by the speaker id).

The hips and legs stay on the capture's idle (the feet stay planted); lexical gestures
keep their own arms (the layer fades out over their windows). Positions are in the
body frame of training/body_stats.py: origin mid-shoulder, x toward the right shoulder,
y up, z forward, in arm lengths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.humanoid import rotation_between
from gesturestream.models.rotations import matrix_to_quat, quat_conjugate, quat_multiply, quat_rotate, slerp
from gesturestream.models.skeleton import Skeleton, forward_kinematics
from gesturestream.tools.corpus.prosody import _hann_smooth, beat_weights, follow

Array = NDArray[np.float64]

SPEECH_LEVEL = 0.15  # slow loudness follower above this: speaking
JOIN_GAP_S = 0.45  # pauses shorter than this do not end a phrase
MIN_PHRASE_S = 0.4
PREPARATION_S = 0.6  # Hann smoothing width of a unit's entry and exit
RETRACTION_S = 0.8
LEXICAL_FADE_FRAMES = 15
DRIFT_ARM = 0.025  # slow wander of a held hand, arm lengths
STROKE_GAIN = 0.8  # strokes against the vocabulary's directions (hand speed follows the voice)

# name -> (right hand's place, stroke direction), body frame, arm lengths. The left hand
# mirrors x. Places read off talking capture (BEAT's: the hands spend most of the time
# between the navel and the chest, a forearm's length in front).
POSES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "palm_up_front": ((0.30, -0.55, 0.45), (0.0, -0.24, 0.10)),
    "point": ((0.22, -0.22, 0.72), (0.0, -0.12, 0.14)),
    "chest": ((-0.02, -0.38, 0.26), (0.04, -0.06, 0.12)),
    "spread": ((0.72, -0.52, 0.30), (0.18, -0.10, 0.0)),
    "low_beat": ((0.28, -0.68, 0.36), (0.0, -0.22, 0.08)),
    "raise": ((0.40, -0.08, 0.50), (0.0, 0.16, 0.08)),
}
OPEN_POSES = ("palm_up_front", "spread", "raise")


@dataclass(frozen=True)
class Habits:
    dominant: str  # "R" or "L"
    hands_p: tuple[float, float, float]  # dominant, other, both
    pose_weights: tuple[float, ...]  # over POSES
    height: float  # added to every place's y
    width: float  # scales every place's x
    unit_s: float  # mean unit length
    stroke_gain: float
    head_gain: float
    lean_gain: float


def speaker_habits(speaker: int) -> Habits:
    rng = np.random.default_rng([speaker, 28])
    dominant = "L" if speaker % 3 == 2 else "R"
    own, both = rng.uniform(0.4, 0.6), rng.uniform(0.2, 0.35)
    weights = rng.dirichlet(np.full(len(POSES), 0.9))
    return Habits(
        dominant=dominant,
        hands_p=(own, max(0.0, 1 - own - both), both),
        pose_weights=tuple(float(w) for w in weights),
        height=float(rng.uniform(-0.12, 0.15)),
        width=float(rng.uniform(0.85, 1.15)),
        unit_s=float(rng.uniform(1.3, 2.6)),
        stroke_gain=float(rng.uniform(0.7, 1.3)),
        head_gain=float(rng.uniform(0.7, 1.4)),
        lean_gain=float(rng.uniform(0.6, 1.4)),
    )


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
    origin = (positions[:, right.upper] + positions[:, left.upper]) / 2
    across = positions[:, right.upper] - positions[:, left.upper]
    across[:, 1] = 0.0
    across /= np.maximum(np.linalg.norm(across, axis=-1, keepdims=True), 1e-9)
    up = np.broadcast_to(np.array([0.0, 1.0, 0.0]), across.shape)
    axes = np.stack([across, up, np.cross(up, across)], axis=1)  # x right, y up, z forward
    offsets = rig.skeleton.offsets
    arm_cm = float(np.linalg.norm(offsets[right.lower]) + np.linalg.norm(offsets[right.hand]))
    return origin, axes, arm_cm


def solve_arm(rig: Rig, arm: Arm, translations: Array, rotations: Array, targets_world: Array, axes: Array) -> Array:
    """Local rotations (F, 2, 4) of the upper arm and elbow that put the hand on
    ``targets_world`` (F, 3) (clamped to the arm's reach), the elbow toward a pole down,
    out and back; each the smallest swing of the given pose's bone."""
    offsets = rig.skeleton.offsets
    upper_len, fore_len = float(np.linalg.norm(offsets[arm.lower])), float(np.linalg.norm(offsets[arm.hand]))
    positions, world = forward_kinematics(rig.skeleton.parents, translations, rotations)
    shoulder = positions[:, arm.upper]
    reach = targets_world - shoulder
    distance = np.linalg.norm(reach, axis=-1, keepdims=True)
    direction = reach / np.maximum(distance, 1e-9)
    distance = np.clip(distance, abs(upper_len - fore_len) + 1e-3, 0.995 * (upper_len + fore_len))
    cos_shoulder = (upper_len**2 + distance**2 - fore_len**2) / (2 * upper_len * distance)
    pole = -axes[:, 1] + 0.6 * arm.side * axes[:, 0] - 0.3 * axes[:, 2]
    pole = pole - np.sum(pole * direction, axis=-1, keepdims=True) * direction
    pole /= np.maximum(np.linalg.norm(pole, axis=-1, keepdims=True), 1e-9)
    sin_shoulder = np.sqrt(np.clip(1 - cos_shoulder**2, 0.0, 1.0))
    elbow = shoulder + upper_len * (cos_shoulder * direction + sin_shoulder * pole)
    hand = shoulder + distance * direction
    parent_world = world[:, rig.skeleton.parents[arm.upper]]
    upper_world = _swing(world[:, arm.upper], offsets[arm.lower], elbow - shoulder)
    upper_local = quat_multiply(quat_conjugate(parent_world), upper_world)
    lower_world = _swing(quat_multiply(upper_world, rotations[:, arm.lower]), offsets[arm.hand], hand - elbow)
    lower_local = quat_multiply(quat_conjugate(upper_world), lower_world)
    return np.stack([upper_local, lower_local], axis=1)


def _swing(world_rotation: Array, bone_offset: Array, wanted: Array) -> Array:
    """``world_rotation`` (F, 4) turned by the smallest rotation that takes its bone
    (local ``bone_offset``) onto the direction ``wanted`` (F, 3)."""
    current = quat_rotate(world_rotation, np.broadcast_to(bone_offset, wanted.shape))
    turn = np.stack([matrix_to_quat(rotation_between(c, w)) for c, w in zip(current, wanted, strict=True)])
    return quat_multiply(turn, world_rotation)


def phrases(loudness: Array, fps: float) -> list[tuple[int, int]]:
    """(start, stop) frames of speech runs, joined across short pauses."""
    speaking = follow(loudness, 0.05, 0.15, fps) > SPEECH_LEVEL
    runs: list[list[int]] = []
    start = None
    for index, value in enumerate([*speaking.tolist(), False]):
        if value and start is None:
            start = index
        elif not value and start is not None:
            if runs and start - runs[-1][1] < JOIN_GAP_S * fps:
                runs[-1][1] = index
            else:
                runs.append([start, index])
            start = None
    return [(a, b) for a, b in runs if b - a >= MIN_PHRASE_S * fps]


@dataclass
class Plan:
    """Per hand (index 0 right, 1 left) the target place (F, 3) and the layer's weight (F,)."""

    places: Array  # (2, F, 3)
    weights: Array  # (2, F)
    strokes: Array  # (F,) the stroke train (0..1), for the head's nods


def plan_gestures(loudness: Array, habits: Habits, fps: float, rng: np.random.Generator) -> Plan:
    frames = len(loudness)
    places = np.zeros((2, frames, 3))
    weights = np.zeros((2, frames))
    stroke_offsets = np.zeros((2, frames, 3))
    beats, _ = beat_weights(loudness, fps)
    names = list(POSES)
    order = ("R", "L") if habits.dominant == "R" else ("L", "R")
    last_place = [np.array(POSES["low_beat"][0]) * [1, 1, 1], np.array(POSES["low_beat"][0]) * [-1, 1, 1]]
    for start, stop in phrases(loudness, fps):
        cursor = start
        while cursor < stop:
            length = int(np.clip(rng.normal(habits.unit_s, 0.4 * habits.unit_s), 0.8, 4.0) * fps)
            end = min(stop, cursor + length)
            if stop - end < 0.6 * fps:
                end = stop  # no stub unit at a phrase's end
            onset_loud = float(loudness[cursor : cursor + 8].max()) if end > cursor else 0.0
            hands_p = np.array(habits.hands_p)
            pose_p = np.array(habits.pose_weights)
            if onset_loud > 0.8:  # a loud onset opens up: both hands, open poses
                hands_p = hands_p * [0.6, 0.6, 2.0]
                pose_p = pose_p * [2.0 if n in OPEN_POSES else 1.0 for n in names]
            choice = rng.choice(3, p=hands_p / hands_p.sum())
            sides = [order[0]] if choice == 0 else [order[1]] if choice == 1 else list(order)
            pose = names[int(rng.choice(len(names), p=pose_p / pose_p.sum()))]
            place, stroke = (np.array(v) for v in POSES[pose])
            for side in sides:
                hand = 0 if side == "R" else 1
                mirror = np.array([1.0 if side == "R" else -1.0, 1.0, 1.0])
                jitter = rng.normal(0, 0.05, 3)
                target = (place + jitter) * mirror * [habits.width, 1, 1] + [0, habits.height, 0]
                places[hand, cursor:end] = target
                weights[hand, cursor:end] = 1.0
                gain = habits.stroke_gain * (1.0 if side == order[0] else 0.7)
                stroke_offsets[hand, cursor:end] = stroke * mirror * gain
                last_place[hand] = target
            cursor = end
        # Between phrases the hands keep their last place while the weight retracts.
    for hand in range(2):
        active = weights[hand] > 0
        # Where a hand is not gesturing, its place is the last one it had (the weight
        # takes it home), so the smoothing below never drags it through the body.
        held = places[hand].copy()
        last = last_place[hand]
        for f in range(frames):
            if active[f]:
                last = held[f]
            else:
                held[f] = last
        places[hand] = held
    prep, retract = _odd(PREPARATION_S * fps), _odd(RETRACTION_S * fps)
    drift = _drift(frames, fps, rng)
    for hand in range(2):
        weights[hand] = np.clip(_hann_smooth(weights[hand], retract), 0.0, 1.0)
        places[hand] = _smooth_rows(places[hand], prep)
        strokes = _smooth_rows(stroke_offsets[hand], prep) * (beats * weights[hand])[:, None]
        places[hand] += drift[hand] + STROKE_GAIN * strokes
    return Plan(places, weights, np.clip(beats, 0.0, 1.0))


def _smooth_rows(values: Array, width: int) -> Array:
    return np.stack([_hann_smooth(values[:, axis], width) for axis in range(values.shape[1])], axis=1)


def _odd(frames: float) -> int:
    """A Hann width that keeps the length (``_hann_smooth`` pads width // 2 each side)."""
    return round(frames) // 2 * 2 + 1


def _drift(frames: int, fps: float, rng: np.random.Generator) -> Array:
    """(2, F, 3) slow smooth wander: a few sines per axis, 0.1-0.5 Hz."""
    t = np.arange(frames) / fps
    out = np.zeros((2, frames, 3))
    for hand in range(2):
        for axis in range(3):
            for _ in range(3):
                frequency, phase = rng.uniform(0.1, 0.5), rng.uniform(0, 2 * np.pi)
                out[hand, :, axis] += DRIFT_ARM / 3 * np.sin(2 * np.pi * frequency * t + phase)
    return out


def _turns(frames: int, fps: float, rng: np.random.Generator, amplitude_deg: float, band_hz: tuple[float, float]) -> Array:
    """(F,) a smooth random angle (radians): sines in the band, RMS about ``amplitude_deg``."""
    t = np.arange(frames) / fps
    angle = np.zeros(frames)
    for _ in range(4):
        frequency, phase = rng.uniform(*band_hz), rng.uniform(0, 2 * np.pi)
        angle += np.sin(2 * np.pi * frequency * t + phase)
    return np.radians(amplitude_deg) * angle / np.sqrt(2.0)


def _axis_turn(axis: Array, angle: Array) -> Array:
    half = angle[:, None] / 2
    return np.concatenate([np.sin(half) * axis, np.cos(half)], axis=1)


def apply_gestures(
    skeleton: Skeleton,
    translations: Array,
    rotations: Array,
    loudness: Array,
    habits: Habits,
    lexical_windows: list[tuple[int, int]],
    fps: float,
    rng: np.random.Generator,
) -> Array:
    """``rotations`` (F, J, 4) with the layer on: arms by the plan, head and trunk alive."""
    rig = Rig.of(skeleton)
    frames = len(rotations)
    plan = plan_gestures(loudness, habits, fps, rng)
    free = np.ones(frames)
    for start, stop in lexical_windows:
        free[start:stop] = 0.0
    free = np.clip(_hann_smooth(free, LEXICAL_FADE_FRAMES), 0.0, 1.0)
    out = _trunk(rig, rotations, loudness, plan, habits, fps, rng)
    positions, _ = forward_kinematics(skeleton.parents, translations, out)
    origin, axes, arm_cm = body_axes(positions, rig)
    for hand, side in enumerate(("R", "L")):
        arm = rig.arms[side]
        weight = plan.weights[hand] * free
        if not (weight > 1e-4).any():
            continue
        targets = origin + arm_cm * np.einsum("fi,fij->fj", plan.places[hand], axes)
        solved = solve_arm(rig, arm, translations, out, targets, axes)
        joints = [arm.upper, arm.lower]
        out[:, joints] = slerp(out[:, joints], solved, np.repeat(weight[:, None], 2, axis=1))
    return out


def _trunk(
    rig: Rig, rotations: Array, loudness: Array, plan: Plan, habits: Habits, fps: float, rng: np.random.Generator
) -> Array:
    """Head: nods on strokes, slow turns and tilts; chest: leans into the gesturing side and
    forward with the voice. Local offsets about the character's axes (Bandai: y up, z
    forward; the joints' rest frames are the world's)."""
    frames = len(rotations)
    out = rotations.copy()
    speaking = follow(loudness, 0.2, 0.8, fps)
    lively = 0.5 + 0.5 * speaking  # slower, smaller in pauses, never still
    x, y, z = np.eye(3)
    nod = np.radians(7.0) * habits.head_gain * _hann_smooth(plan.strokes, 5)
    head_yaw = _turns(frames, fps, rng, 9.0 * habits.head_gain, (0.08, 0.35)) * lively
    head_pitch = _turns(frames, fps, rng, 4.0 * habits.head_gain, (0.1, 0.5)) * lively + nod
    head_roll = _turns(frames, fps, rng, 3.5 * habits.head_gain, (0.08, 0.3))
    side = plan.weights[0] - plan.weights[1]  # > 0: the right hand gestures
    chest_roll = np.radians(3.0) * habits.lean_gain * _hann_smooth(side, 15) + _turns(frames, fps, rng, 1.5, (0.1, 0.3))
    chest_pitch = np.radians(4.0) * habits.lean_gain * speaking + _turns(frames, fps, rng, 1.5, (0.1, 0.4))
    chest_yaw = _turns(frames, fps, rng, 6.0 * habits.lean_gain, (0.1, 0.4)) * lively
    head_turn = quat_multiply(quat_multiply(_axis_turn(y, head_yaw), _axis_turn(x, head_pitch)), _axis_turn(z, head_roll))
    chest_turn = quat_multiply(quat_multiply(_axis_turn(y, chest_yaw), _axis_turn(x, chest_pitch)), _axis_turn(z, -chest_roll))
    out[:, rig.head] = _turn_in_world(rotations, rig, rig.head, head_turn)
    out[:, rig.chest] = _turn_in_world(rotations, rig, rig.chest, chest_turn)
    return out


def _turn_in_world(rotations: Array, rig: Rig, joint: int, turn: Array) -> Array:
    """The joint's local rotation turned by ``turn`` (F, 4), given about the character's
    axes (the hips' world frame), so a nod is a nod whatever the pose above it."""
    parents = rig.skeleton.parents
    _, world = forward_kinematics(parents, np.broadcast_to(rig.skeleton.offsets, (*rotations.shape[:2], 3)), rotations)
    facing, parent = world[:, rig.hips], world[:, parents[joint]]
    turn_world = quat_multiply(quat_multiply(facing, turn), quat_conjugate(facing))
    return quat_multiply(quat_multiply(quat_multiply(quat_conjugate(parent), turn_world), parent), rotations[:, joint])
