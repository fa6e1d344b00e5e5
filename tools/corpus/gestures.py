"""Gestures with a vocabulary, two hands and a living trunk: the corpus's speech layer.

The previous layer (tools/corpus/prosody.py) lifted both arms toward one pose and added
loudness bumps: a model trained on it stood in an A-pose with both hands flicking
together (issue 28: a hand raised 0.07 % of the time, left-right hand-height r 0.99,
head frozen). What a talking person does instead, and what this layer composes, per take:

- **phrases**: runs of speech (the voice's loudness, ``prosody.frame_loudness``) joined
  across gaps shorter than ``JOIN_GAP_S``; each phrase is cut into gesture *units* of
  a speaker's own length;
- **a unit**: one pose of the vocabulary (``POSES``: palm up in front, point, hand to
  chest, spread, low beat, raise) held in gesture space by the speaker's dominant hand,
  or by both where the unit's onset is loud, entered and left with Hann-smoothed steps
  (``PREPARATION_S``), its strokes on the loud syllables (``prosody.beat_weights``: a
  louder syllable, a larger stroke) along the pose's own stroke direction, and a slow
  drift while it holds;
- **the choice** of pose follows the speaker's own cycle of three from the phrase's
  start (``Habits.pose_cycle``: the voice's last pause and the unit before say which
  comes next); the second hand joins, and an open pose is taken, where the unit's onset
  is loud (within the look-ahead, ``Habits.both_hands_loudness``). Trainings on random
  draws, then on a cycle counted from the take's start, learnt only the mean pose
  (docs/results/experiments/README.md, sessions 16-17): what the model must guess is
  kept small;
- **rest**: a hand that does not gesture is at a rest place (``PAUSE_REST`` hanging
  relaxed in pauses, ``SPEECH_REST`` waiting in front of the hip within a phrase), and
  the shoulders and wrists hold the take's average: the capture's own arm motion, most
  of the previous corpus's arm variance and predicted by no voice, is gone;
- **hands** reach their targets by two-bone IK (``solve_arm``): the elbow on the circle
  the upper arm and forearm allow, toward a pole down and out; the arm's local
  rotations are the smallest swings of the composed pose's bones (their twist kept);
- **head and trunk**: nods on the strokes, the head turning to one side with a
  phrase's 1st, 3rd ... unit and to the other with the rest, the chest following,
  turning and leaning into the gesturing side, forward on loud phrases and dipping on
  the strokes, a little wander also in
  pauses, all about the body frame's axes; the weight shifting foot to foot every
  second unit of a phrase: a body that keeps living;
- **speakers** differ in handedness, gesture height and width, tempo, amplitude, pose
  preferences and head activity (``speaker_habits``: seeded by the speaker id).

The legs stay on the capture's idle but for the weight shift: the hips sway from foot to
foot (``shift_weight``, a speaker's own amount) with the legs re-solved by IK onto the
feet's captured places, so the feet stay planted; lexical gestures keep their own arms
(the layer fades out over their windows). Positions are in the body frame of
training/body_stats.py: origin mid-shoulder, x toward the right shoulder,
y up, z forward, in arm lengths.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import (
    axis_angle_to_quat,
    quat_conjugate,
    quat_multiply,
    slerp,
)
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics
from gesturestream.tools.corpus.ik import Arm, Rig, body_axes, shift_weight, solve_arm, solve_two_bone
from gesturestream.tools.corpus.prosody import _hann_smooth, beat_weights, follow

Array = NDArray[np.float64]
__all__ = ["Arm", "Rig", "apply_gestures", "body_axes", "shift_weight", "solve_arm", "solve_two_bone", "speaker_habits"]

SPEECH_LEVEL = 0.15  # slow loudness follower above this: speaking
JOIN_GAP_S = 0.45  # pauses shorter than this do not end a phrase
MIN_PHRASE_S = 0.4
PREPARATION_S = 0.6  # Hann smoothing width of a unit's entry and exit
OPEN_POSE_LOUDNESS = 0.9  # a unit's onset louder than this takes an open pose
# Rest places (right hand; the left mirrors x): hanging relaxed in pauses, waiting in
# front of the hip in a phrase while the other hand gestures.
PAUSE_REST = (0.18, -0.85, 0.22)
SPEECH_REST = (0.20, -0.70, 0.30)
LEXICAL_FADE_FRAMES = 15
DRIFT_ARM = 0.025  # slow wander of a held hand, arm lengths
STROKE_SMOOTHING = 7  # frames (Hann) over the beat train
STROKE_GAIN = 1.1  # strokes against the vocabulary's directions (hand speed follows the voice)

# name -> (right hand's place, stroke direction), body frame, arm lengths. The left hand
# mirrors x. Places read off talking capture (BEAT's: the hands spend most of the time
# between the navel and the chest, a forearm's length in front).
POSES: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "palm_up_front": ((0.30, -0.47, 0.45), (0.0, -0.24, 0.10)),
    "point": ((0.22, -0.18, 0.72), (0.0, -0.12, 0.14)),
    "chest": ((-0.02, -0.32, 0.26), (0.04, -0.06, 0.12)),
    "spread": ((0.70, -0.54, 0.32), (0.18, -0.10, 0.0)),
    "low_beat": ((0.28, -0.58, 0.36), (0.0, -0.22, 0.08)),
    "raise": ((0.40, -0.08, 0.50), (0.0, 0.16, 0.08)),
}
OPEN_POSES = ("palm_up_front", "spread", "raise")


@dataclass(frozen=True)
class Habits:
    dominant: str  # "R" or "L"
    pose_weights: tuple[float, ...]  # over POSES
    height: float  # added to every place's y
    width: float  # scales every place's x
    unit_s: float  # mean unit length
    stroke_gain: float
    head_gain: float
    lean_gain: float
    sway_cm: float  # how far the hips go toward the standing foot
    both_hands_loudness: float  # a unit whose onset is louder than this takes both hands
    pose_cycle: tuple[str, ...]  # per unit in turn (a loud onset takes the first open pose instead)
    head_turn_deg: float  # toward one side per phrase, the other the next


def speaker_habits(speaker: int) -> Habits:
    rng = np.random.default_rng([speaker, 28])
    dominant = "L" if speaker % 3 == 2 else "R"
    weights = rng.dirichlet(np.full(len(POSES), 0.9))
    return Habits(
        dominant=dominant,
        pose_weights=tuple(float(w) for w in weights),
        height=float(rng.uniform(-0.12, 0.10)),
        width=float(rng.uniform(0.85, 1.15)),
        unit_s=float(rng.uniform(1.3, 2.6)),
        stroke_gain=float(rng.uniform(0.7, 1.3)),
        head_gain=float(rng.uniform(0.7, 1.4)),
        lean_gain=float(rng.uniform(0.6, 1.4)),
        sway_cm=float(rng.uniform(2.0, 4.0)),
        both_hands_loudness=float(rng.uniform(0.82, 0.94)),
        pose_cycle=tuple(str(p) for p in rng.choice(list(POSES), size=3, replace=False, p=weights)),
        head_turn_deg=float(rng.uniform(6.0, 12.0)),
    )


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
    """Per hand (index 0 right, 1 left) the target place (F, 3) and how far it gestures (F,)."""

    places: Array  # (2, F, 3)
    weights: Array  # (2, F): 1 in a gesture unit, 0 at rest (smoothed)
    strokes: Array  # (F,) the stroke train (0..1), for the head's nods
    units: list[tuple[int, int]]  # (start, stop) frames of each gesture unit
    unit_in_phrase: list[int]  # each unit's place in its phrase (0: the phrase's first)


def rest_place(side: str, habits: Habits, speaking: bool) -> Array:
    """A hand at rest: hanging relaxed a little forward in pauses; in a phrase the hand
    that is not gesturing waits higher, in front of the hip."""
    place = np.array(SPEECH_REST if speaking else PAUSE_REST)
    mirror = np.array([1.0 if side == "R" else -1.0, 1.0, 1.0])
    return place * mirror * [habits.width, 1, 1]


def plan_gestures(loudness: Array, habits: Habits, fps: float, rng: np.random.Generator) -> Plan:
    frames = len(loudness)
    beats, _ = beat_weights(loudness, fps)
    order = ("R", "L") if habits.dominant == "R" else ("L", "R")
    # Every frame has a place for both hands: the rest places unless a unit says otherwise.
    # The arms never fall back on the capture's own arm motion, which no voice predicts
    # (session 17: most of the corpus's arm variance was the capture's, in pauses too).
    places = np.stack([np.tile(rest_place(side, habits, False), (frames, 1)) for side in ("R", "L")])
    weights = np.zeros((2, frames))
    stroke_offsets = np.zeros((2, frames, 3))
    units: list[tuple[int, int]] = []
    unit_in_phrase: list[int] = []
    for start, stop in phrases(loudness, fps):
        for hand, side in enumerate(("R", "L")):
            places[hand, start:stop] = rest_place(side, habits, True)
        cursor = start
        unit = 0  # the cycle starts again with every phrase: a pause says where it is
        while cursor < stop:
            # What the model must guess is kept small: a unit's length and pose follow the
            # speaker's own cycle from the phrase's start (the voice's last pause and the
            # decoder's own last unit say which comes next); the second hand joins where
            # the onset is loud (within the look-ahead), not by a fresh draw.
            end = min(stop, cursor + round(habits.unit_s * fps))
            if stop - end < 0.6 * fps:
                end = stop  # no stub unit at a phrase's end
            onset_loud = float(loudness[cursor : cursor + 8].max()) if end > cursor else 0.0
            pose = habits.pose_cycle[unit % len(habits.pose_cycle)]
            both = onset_loud > habits.both_hands_loudness
            if onset_loud > OPEN_POSE_LOUDNESS:  # a loud onset opens up: an open pose
                pose = next((p for p in habits.pose_cycle if p in OPEN_POSES), "spread")
            units.append((cursor, end))
            unit_in_phrase.append(unit)
            unit += 1
            sides = list(order) if both else [order[0]]
            place, stroke = (np.array(v) for v in POSES[pose])
            for side in sides:
                hand = 0 if side == "R" else 1
                mirror = np.array([1.0 if side == "R" else -1.0, 1.0, 1.0])
                jitter = rng.normal(0, 0.02, 3)
                places[hand, cursor:end] = (place + jitter) * mirror * [habits.width, 1, 1] + [0, habits.height, 0]
                weights[hand, cursor:end] = 1.0
                gain = habits.stroke_gain * (1.0 if side == order[0] else 0.7)
                stroke_offsets[hand, cursor:end] = stroke * mirror * gain
            cursor = end
    prep = _odd(PREPARATION_S * fps)
    drift = _drift(frames, fps, rng)
    for hand in range(2):
        weights[hand] = np.clip(_hann_smooth(weights[hand], prep), 0.0, 1.0)
        places[hand] = _smooth_rows(places[hand], prep)
        # The beat train widened a little: larger strokes, no more abrupt than the capture's.
        strokes = _smooth_rows(stroke_offsets[hand], prep) * _hann_smooth(beats * weights[hand], STROKE_SMOOTHING)[:, None]
        places[hand] += drift[hand] + STROKE_GAIN * strokes
    return Plan(places, weights, np.clip(beats, 0.0, 1.0), units, unit_in_phrase)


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


def _alternating(frames: int, starts: list[tuple[int, bool]], amplitude: float, smooth_frames: int) -> Array:
    """(F,) from each (start frame, positive) on, +amplitude or -amplitude, held until the
    next start, Hann-smoothed: a turn or a weight shift that changes side by the unit's
    place in its phrase (predictable from the voice's last pause), never a step."""
    signal = np.zeros(frames)
    level = 0.0
    cursor = 0
    for start, positive in starts:
        signal[cursor:start] = level
        level = amplitude if positive else -amplitude
        cursor = start
    signal[cursor:] = level
    return _hann_smooth(signal, _odd(smooth_frames))


def _wander(frames: int, fps: float, rng: np.random.Generator, rms: float, band_hz: tuple[float, float]) -> Array:
    """(F,) a smooth random signal: four sines in the band, RMS about ``rms``."""
    t = np.arange(frames) / fps
    signal = np.zeros(frames)
    for _ in range(4):
        frequency, phase = rng.uniform(*band_hz), rng.uniform(0, 2 * np.pi)
        signal += np.sin(2 * np.pi * frequency * t + phase)
    return rms * signal / np.sqrt(2.0)


def _turns(frames: int, fps: float, rng: np.random.Generator, amplitude_deg: float, band_hz: tuple[float, float]) -> Array:
    """(F,) a smooth random angle (radians), RMS about ``amplitude_deg``."""
    return _wander(frames, fps, rng, float(np.radians(amplitude_deg)), band_hz)


def apply_gestures(
    skeleton: Skeleton,
    translations: Array,
    rotations: Array,
    loudness: Array,
    habits: Habits,
    lexical_windows: list[tuple[int, int]],
    fps: float,
    rng: np.random.Generator,
) -> tuple[Array, Array]:
    """``translations`` and ``rotations`` (F, J, 4) with the layer on: the weight shifting
    from foot to foot (feet planted), arms by the plan, head and trunk alive."""
    rig = Rig.of(skeleton)
    frames = len(rotations)
    plan = plan_gestures(loudness, habits, fps, rng)
    free = np.ones(frames)
    for start, stop in lexical_windows:
        free[start:stop] = 0.0
    free = np.clip(_hann_smooth(free, LEXICAL_FADE_FRAMES), 0.0, 1.0)
    positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
    axes = body_axes(positions, rig)[1]
    # The weight goes to one foot as a phrase begins, to the other after its second unit
    # and in the pause after it (slowly): the voice says when; a little sway on top.
    shifts: list[tuple[int, bool]] = []
    for index, ((start, stop), place) in enumerate(zip(plan.units, plan.unit_in_phrase, strict=True)):
        if place % 2 == 0:
            shifts.append((start, place % 4 == 0))
        if index + 1 == len(plan.units) or plan.unit_in_phrase[index + 1] == 0:  # the phrase ends
            shifts.append((stop, False))
    lateral = _alternating(frames, shifts, habits.sway_cm, round(1.5 * fps))
    lateral += _wander(frames, fps, rng, 0.15 * habits.sway_cm, (0.06, 0.25))
    forward = _wander(frames, fps, rng, 0.15 * habits.sway_cm, (0.05, 0.25))
    translations, rotations = shift_weight(
        skeleton, translations, rotations, lateral[:, None] * axes[:, 0] + forward[:, None] * axes[:, 2]
    )
    out = _trunk(rig, rotations, loudness, plan, habits, fps, rng)
    names = list(skeleton.names)
    for side in ("R", "L"):
        # The shoulder and wrist held at the take's own average: their captured wobble is
        # variance no voice predicts (the arms' places below are the gestures').
        for joint in (names.index(f"Shoulder_{side}"), rig.arms[side].hand):
            held = np.broadcast_to(_mean_rotation(out[:, joint]), (frames, 4))
            out[:, joint] = slerp(out[:, joint], held, free)
    # The body frame of the held shoulders: the arms are solved from where they now are.
    positions, _ = forward_kinematics(skeleton.parents, translations, out)
    origin, axes, arm_cm = body_axes(positions, rig)
    for hand, side in enumerate(("R", "L")):
        arm = rig.arms[side]
        targets = origin + arm_cm * np.einsum("fi,fij->fj", plan.places[hand], axes)
        solved = solve_arm(rig, arm, translations, out, targets, axes)
        joints = [arm.upper, arm.lower]
        out[:, joints] = slerp(out[:, joints], solved, np.repeat(free[:, None], 2, axis=1))
    return translations, out


def _mean_rotation(quats: Array) -> Array:
    """(4,) the normalised mean of (F, 4) rotations, signs aligned to the first."""
    aligned = np.where((quats @ quats[0])[:, None] < 0, -quats, quats)
    mean = aligned.mean(axis=0)
    return mean / max(float(np.linalg.norm(mean)), 1e-12)


def _trunk(
    rig: Rig, rotations: Array, loudness: Array, plan: Plan, habits: Habits, fps: float, rng: np.random.Generator
) -> Array:
    """Head: nods on strokes, slow turns and tilts; chest: leans into the gesturing side and
    forward with the voice. Turns about the body frame's axes (across, up, forward), so a
    nod is a nod whatever the skeleton's bone axes."""
    frames = len(rotations)
    out = rotations.copy()
    speaking = follow(loudness, 0.2, 0.8, fps)
    lively = 0.5 + 0.5 * speaking  # slower, smaller in pauses, never still
    nod = np.radians(9.0) * habits.head_gain * _hann_smooth(plan.strokes, 5)
    chest_beat = np.radians(2.5) * habits.lean_gain * _hann_smooth(plan.strokes, 7)
    # The head turns to one side with a phrase's 1st, 3rd ... gesture unit, to the other with the rest.
    turn_starts = [(start, place % 2 == 0) for (start, _), place in zip(plan.units, plan.unit_in_phrase, strict=True)]
    turn_by_unit = _alternating(frames, turn_starts, float(np.radians(habits.head_turn_deg)), round(0.8 * fps))
    head_yaw = turn_by_unit + _turns(frames, fps, rng, 1.5 * habits.head_gain, (0.1, 0.4)) * lively
    head_pitch = _turns(frames, fps, rng, 1.5 * habits.head_gain, (0.1, 0.5)) * lively + nod
    head_roll = 0.3 * turn_by_unit + _turns(frames, fps, rng, 1.0 * habits.head_gain, (0.08, 0.3))
    side = plan.weights[0] - plan.weights[1]  # > 0: the right hand gestures
    chest_roll = np.radians(3.0) * habits.lean_gain * _hann_smooth(side, 15) + _turns(frames, fps, rng, 1.0, (0.1, 0.3))
    chest_pitch = np.radians(4.0) * habits.lean_gain * speaking + chest_beat + _turns(frames, fps, rng, 1.0, (0.1, 0.4))
    toward_side = np.radians(5.0) * _hann_smooth(side, 15)
    chest_yaw = 0.4 * habits.lean_gain * turn_by_unit + toward_side + _turns(frames, fps, rng, 1.0, (0.1, 0.4)) * lively
    positions, _ = forward_kinematics(
        rig.skeleton.parents, np.broadcast_to(rig.skeleton.offsets, (*rotations.shape[:2], 3)), rotations
    )
    axes = body_axes(positions, rig)[1]
    across, up, forward = axes[:, 0], axes[:, 1], axes[:, 2]
    # Pitch forward is a turn about -across (x right, y up, z forward: +x turns the face up).
    head_turn = _world_turn([(up, head_yaw), (-across, head_pitch), (forward, head_roll)])
    chest_turn = _world_turn([(up, chest_yaw), (-across, chest_pitch), (forward, chest_roll)])
    out[:, rig.head] = _turn_in_world(rotations, rig, rig.head, head_turn)
    out[:, rig.chest] = _turn_in_world(rotations, rig, rig.chest, chest_turn)
    return out


def _world_turn(turns: list[tuple[Array, Array]]) -> Array:
    """(F, 4): the product of turns about per-frame world axes (F, 3) by angles (F,)."""
    result = np.broadcast_to(np.array([0.0, 0.0, 0.0, 1.0]), (len(turns[0][1]), 4)).copy()
    for axis, angle in turns:
        result = quat_multiply(result, axis_angle_to_quat(axis * angle[:, None]))
    return result


def _turn_in_world(rotations: Array, rig: Rig, joint: int, turn: Array) -> Array:
    """The joint's local rotation with its world rotation turned by ``turn`` (F, 4, world
    axes) about the joint itself."""
    parents = rig.skeleton.parents
    _, world = forward_kinematics(parents, np.broadcast_to(rig.skeleton.offsets, (*rotations.shape[:2], 3)), rotations)
    parent = world[:, parents[joint]]
    return quat_multiply(quat_multiply(quat_multiply(quat_conjugate(parent), turn), parent), rotations[:, joint])
