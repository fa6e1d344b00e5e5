"""What the voice does not say but a face does, made procedurally per session from its
seed: blinks, eye saccades, brows on pitch accents (models/face/model.py puts them on the
network's mouth)."""

from __future__ import annotations

import random

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.arkit import CURVE_INDEX

Float64Array = NDArray[np.float64]
SPEECH_BELOW_PEAK = -3.0  # rows louder than this below the running peak count as speech
NOT_BLINKING = float("nan")  # a frame's blink value while the eyes are not blinking


class Procedural:
    """What the voice does not say but a face does: blinks (about 15 a minute, half of
    them at the start of a pause after speech, none within 1.5 s of the last), eye
    saccades while speaking (a new gaze every 0.4-2 s, small angles), brows raised on
    pitch accents (F0 above its running mean while voiced)."""

    BLINK_SHAPE = (0.5, 1.0, 1.0, 0.7, 0.35, 0.1)  # per frame: ~200 ms, fast close, slower open

    def __init__(self, rng: np.random.Generator, fps: float) -> None:
        self.rng = rng
        # The blink's chance is drawn nearly every frame: Python's generator (seeded from
        # the session's) costs a third of a numpy scalar draw (1.2 k against 4.0 k
        # instructions a call).
        self._blink_random = random.Random(int(rng.integers(2**63)))
        self.fps = fps
        self._since_blink = int(rng.integers(0, int(2 * fps)))
        self._blink_frame = -1  # index into BLINK_SHAPE while blinking
        self._quiet_frames = 0
        self._gaze = (0.0, 0.0)  # yaw, pitch in the curves' units (-1 .. 1 of the look shapes)
        self._gaze_target = (0.0, 0.0)
        self._next_saccade = int(rng.integers(int(0.4 * fps), int(2 * fps)))
        self._pitch_mean = 0.0
        self._brow = 0.0

    def draw(self, below_peaks: list[float], log_f0s: list[float]) -> tuple[list[float], list[tuple[float, float]], list[float]]:
        """The next frames' blink values (NaN: not blinking), gaze (yaw, pitch) and brow
        value, frame after frame (this session's own random draws, in order). One loop
        with the state in locals: per frame it is Python, and its calls were most of it."""
        blinks: list[float] = []
        gazes: list[tuple[float, float]] = []
        brows: list[float] = []
        rng, blink_random, fps, shape = self.rng, self._blink_random.random, self.fps, self.BLINK_SHAPE
        since_blink, blink_frame, quiet = self._since_blink, self._blink_frame, self._quiet_frames
        gaze_yaw, gaze_pitch = self._gaze
        target_yaw, target_pitch = self._gaze_target
        next_saccade, pitch_mean, brow = self._next_saccade, self._pitch_mean, self._brow
        blink_after, blink_by = 1.5 * fps, 6 * fps
        for below_peak, log_f0 in zip(below_peaks, log_f0s, strict=True):
            speaking = below_peak > SPEECH_BELOW_PEAK
            quiet = 0 if speaking else quiet + 1
            # Blinks: about 15 a minute, more often as a pause begins after speech
            # (phrase ends), none within 1.5 s of the last, one at least every 6 s.
            since_blink += 1
            if blink_frame < 0 and since_blink > blink_after:
                rate_per_s = 1.2 if quiet == 3 else 0.17
                if blink_random() < rate_per_s / fps or since_blink > blink_by:
                    blink_frame = 0
            if blink_frame < 0:
                blinks.append(NOT_BLINKING)
            else:
                blinks.append(shape[blink_frame])
                blink_frame += 1
                if blink_frame == len(shape):
                    blink_frame, since_blink = -1, 0
            # Saccades: a new gaze every 0.4-2 s, wider while speaking; one lands in ~2 frames.
            next_saccade -= 1
            if next_saccade <= 0:
                spread = (0.25, 0.15) if speaking else (0.12, 0.08)
                target = rng.normal(0.0, spread) * (rng.random() > 0.3)
                target_yaw, target_pitch = float(target[0]), float(target[1])
                next_saccade = int(rng.integers(int(0.4 * fps), int(2 * fps)))
            gaze_yaw += 0.7 * (target_yaw - gaze_yaw)
            gaze_pitch += 0.7 * (target_pitch - gaze_pitch)
            gazes.append((min(1.0, max(-1.0, gaze_yaw)), min(1.0, max(-1.0, gaze_pitch))))
            # Brows: raised on pitch accents (F0 above its running mean while voiced).
            brow_target = 0.0
            if log_f0 > 0:
                pitch_mean = log_f0 if pitch_mean == 0 else pitch_mean + 0.02 * (log_f0 - pitch_mean)
                brow_target = min(0.6, max(0.0, 4.0 * (log_f0 - pitch_mean - 0.05)))
            brow += (0.5 if brow_target > brow else 0.12) * (brow_target - brow)
            brows.append(brow)
        self._since_blink, self._blink_frame, self._quiet_frames = since_blink, blink_frame, quiet
        self._gaze, self._gaze_target = (gaze_yaw, gaze_pitch), (target_yaw, target_pitch)
        self._next_saccade, self._pitch_mean, self._brow = next_saccade, pitch_mean, brow
        return blinks, gazes, brows


def write_procedural(curves: Float64Array, draws: list[tuple[list[float], list[tuple[float, float]], list[float]]]) -> None:
    """``draws`` (each session's ``Procedural.draw``, in the order of its rows of
    ``curves``) written into ``curves``: one numpy pass for every session of a pass."""
    blink = np.array([value for blinks, _, _ in draws for value in blinks])
    has_blink = ~np.isnan(blink)
    for name in ("EyeBlinkLeft", "EyeBlinkRight"):
        curves[has_blink, CURVE_INDEX[name]] = blink[has_blink]
    yaw, pitch = np.array([gaze for _, gazes, _ in draws for gaze in gazes]).reshape(-1, 2).T
    # Looking to the subject's left: left eye out, right eye in (ARKit's sides).
    for names, values in (
        (("EyeLookOutLeft", "EyeLookInRight"), np.maximum(yaw, 0.0)),
        (("EyeLookInLeft", "EyeLookOutRight"), np.maximum(-yaw, 0.0)),
        (("EyeLookUpLeft", "EyeLookUpRight"), np.maximum(pitch, 0.0)),
        (("EyeLookDownLeft", "EyeLookDownRight"), np.maximum(-pitch, 0.0)),
        (("LeftEyeYaw", "RightEyeYaw"), 0.52 * yaw),  # radians, as the app sends; 1.0 of the shapes ~ 30 degrees
        (("LeftEyePitch", "RightEyePitch"), -0.52 * pitch),
    ):
        for name in names:
            curves[:, CURVE_INDEX[name]] = values
    brow = np.array([value for _, _, brows in draws for value in brows])
    curves[:, CURVE_INDEX["BrowInnerUp"]] = brow
    curves[:, CURVE_INDEX["BrowOuterUpLeft"]] = curves[:, CURVE_INDEX["BrowOuterUpRight"]] = 0.7 * brow
