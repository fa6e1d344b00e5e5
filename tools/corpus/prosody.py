"""Beats that follow the voice: an arm layer driven by the take's own audio.

Conversational capture moves with the voice: the hands rise into the space in front of
the body while a phrase is spoken, beat on its loud syllables and settle in the pauses
(issue 12: ZeroEGGS take 067 gives hand speed in pauses / in speech 0.40 and a hand
speed / loudness correlation of 0.54). Beat gestures placed every few seconds on
stressed syllables (the previous corpus) do not: 0.49 and 0.20, and a model trained on
them learns neither. Here, per take:

- loudness per motion frame: the RMS of a two-hop window in dB, mapped to 0..1 over the
  30 dB below the take's 95th percentile;
- a hold weight: that loudness through a slow follower (attack ``HOLD_ATTACK_S``,
  release ``HOLD_RELEASE_S``): the arms lift toward a "gesture space" pose while a
  phrase goes on and return in the pauses;
- beats: every local maximum of a fast follower above ``BEAT_THRESHOLD``, at least
  ``BEAT_MIN_GAP_S`` apart, adds a sin^2 bump of ``BEAT_DURATION_S`` whose height is the
  peak's loudness (louder syllable, larger beat); the sum is smoothed over
  ``SMOOTHING_FRAMES`` (Hann);
- the arms (shoulder, upper arm, lower arm, hand) slerp from the composed pose toward
  the gesture-space pose by that weight, the right arm fully and the left by
  ``LEFT_ARM_SHARE``; lexical gestures keep their own arms (the layer fades out over
  their windows).

The gesture-space pose is capture, not made up: the frame of the style's raise-a-hand
take where the rising hand passes 15 cm below the chest. Everything is a deterministic
function of the audio, so a model that hears the audio can learn it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import slerp
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics

Array = NDArray[np.float64]

LOUDNESS_RANGE_DB = 30.0
HOLD_ATTACK_S = 0.25
HOLD_RELEASE_S = 0.6
HOLD_GAIN = 0.3
BEAT_ATTACK_S = 0.02
BEAT_RELEASE_S = 0.08
BEAT_THRESHOLD = 0.35
BEAT_MIN_GAP_S = 0.3
BEAT_DURATION_S = 0.45
BEAT_GAIN = 0.45
LEFT_ARM_SHARE = 0.6
GESTURE_FADE_FRAMES = 15  # the layer's fade around a lexical gesture's window
SMOOTHING_FRAMES = 5  # Hann window over the weight (0.17 s)
ARM_JOINTS = ("Shoulder", "UpperArm", "LowerArm", "Hand")
SPACE_BELOW_CHEST_CM = 15.0


def frame_loudness(audio: NDArray[np.floating], rate_hz: int, frames: int, fps: float) -> Array:
    """(frames,) 0..1: each frame's RMS (two hops, centred: the real-speech check's own
    ``frame_rms``) in dB over the take's top 30 dB."""
    from gesturestream.training.voice_coupling import frame_rms

    level_db = 20 * np.log10(np.maximum(frame_rms(audio, rate_hz, frames, fps), 1e-5))
    top_db = np.percentile(level_db, 95) if frames else 0.0
    return np.clip((level_db - (top_db - LOUDNESS_RANGE_DB)) / LOUDNESS_RANGE_DB, 0.0, 1.0)


def follow(values: Array, attack_s: float, release_s: float, fps: float) -> Array:
    """One-pole envelope follower: rises with ``attack_s``, falls with ``release_s``."""
    attack, release = 1 - np.exp(-1 / (attack_s * fps)), 1 - np.exp(-1 / (release_s * fps))
    out, level = np.zeros_like(values), 0.0
    for index, value in enumerate(values):
        level += (attack if value > level else release) * (value - level)
        out[index] = level
    return out


def beat_weights(loudness: Array, fps: float) -> tuple[Array, list[int]]:
    """The beats' bump train (0..1) and the frames of their peaks."""
    fast = follow(loudness, BEAT_ATTACK_S, BEAT_RELEASE_S, fps)
    frames = len(fast)
    half = BEAT_DURATION_S * fps / 2
    weights, peaks, last = np.zeros(frames), [], -np.inf
    for i in range(1, frames - 1):
        is_peak = fast[i] >= fast[i - 1] and fast[i] > fast[i + 1] and fast[i] > BEAT_THRESHOLD
        if is_peak and i - last >= BEAT_MIN_GAP_S * fps:
            span = np.arange(max(0, int(np.ceil(i - half))), min(frames, int(np.floor(i + half)) + 1))
            # Summed, not the larger of two: a maximum of overlapping bumps has kinks.
            weights[span] += fast[i] * np.sin(np.pi * (span - i + half) / (2 * half)) ** 2
            peaks.append(i)
            last = i
    return weights, peaks


def gesture_space_pose(
    skeleton: Skeleton, raise_takes: dict[str, tuple[Array, Array, int]]
) -> dict[str, tuple[list[int], Array]]:
    """Per side ("L", "R"): the arm joints and their local rotations (4, 4) at the frame
    where the raising hand passes ``SPACE_BELOW_CHEST_CM`` below the chest.
    ``raise_takes``: side -> (translations, rotations, stroke frame) of a raise-a-hand
    gesture; a side without one is left out."""
    names = list(skeleton.names)
    poses: dict[str, tuple[list[int], Array]] = {}
    for side, (translations, rotations, stroke) in raise_takes.items():
        positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
        height = positions[: stroke + 1, names.index(f"Hand_{side}"), 1] - positions[: stroke + 1, names.index("Chest"), 1]
        high_enough = height > -SPACE_BELOW_CHEST_CM
        frame = int(np.argmax(high_enough)) if high_enough.any() else stroke
        joints = [names.index(f"{joint}_{side}") for joint in ARM_JOINTS]
        poses[side] = (joints, rotations[frame, joints].copy())
    return poses


def layer_weight(loudness: Array, gesture_windows: list[tuple[int, int]], fps: float) -> Array:
    """(frames,) how far the arms go toward the gesture-space pose."""
    beats, _ = beat_weights(loudness, fps)
    weight = HOLD_GAIN * follow(loudness, HOLD_ATTACK_S, HOLD_RELEASE_S, fps) + BEAT_GAIN * beats
    free = np.ones(len(loudness))
    for start, stop in gesture_windows:
        free[start:stop] = 0.0
    # Hann smoothing takes the corners off the followers' attacks and the gate's edges,
    # so the hands change speed no more abruptly than the capture does
    # (tests/tools/test_prosody_beats.py).
    return np.clip(_hann_smooth(weight, SMOOTHING_FRAMES) * _hann_smooth(free, GESTURE_FADE_FRAMES), 0.0, 1.0)


def _hann_smooth(values: Array, width: int) -> Array:
    kernel = np.hanning(width + 2)[1:-1]
    return np.convolve(np.pad(values, width // 2, mode="edge"), kernel / kernel.sum(), mode="valid")


def apply_layer(rotations: Array, poses: dict[str, tuple[list[int], Array]], weight: Array) -> Array:
    """``rotations`` (F, J, 4) with the arms slerped toward ``poses`` by ``weight``."""
    out = rotations.copy()
    frames = len(rotations)
    for side, (joints, target) in poses.items():
        share = 1.0 if side == "R" else LEFT_ARM_SHARE
        weights = np.repeat((share * weight)[:, None], len(joints), axis=1)
        out[:, joints] = slerp(rotations[:, joints], np.broadcast_to(target, (frames, len(joints), 4)), weights)
    return out
