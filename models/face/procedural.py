"""What the voice does not say but a face does, made procedurally per session from its
seed: blinks, eye saccades, brows on pitch accents (models/face/model.py puts them on the
network's mouth)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.arkit import CURVE_INDEX

Float64Array = NDArray[np.float64]
SPEECH_BELOW_PEAK = -3.0  # rows louder than this below the running peak count as speech


class Procedural:
    """What the voice does not say but a face does: blinks (about 15 a minute, half of
    them at the start of a pause after speech, none within 1.5 s of the last), eye
    saccades while speaking (a new gaze every 0.4-2 s, small angles), brows raised on
    pitch accents (F0 above its running mean while voiced)."""

    BLINK_SHAPE = (0.5, 1.0, 1.0, 0.7, 0.35, 0.1)  # per frame: ~200 ms, fast close, slower open

    def __init__(self, rng: np.random.Generator, fps: float) -> None:
        self.rng = rng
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
        value, frame after frame (this session's own random draws, in order)."""
        blinks, gazes, brows = [], [], []
        for below_peak, log_f0 in zip(below_peaks, log_f0s, strict=True):
            speaking = below_peak > SPEECH_BELOW_PEAK
            self._quiet_frames = 0 if speaking else self._quiet_frames + 1
            blinks.append(self._blink())
            gazes.append(self._saccade(speaking))
            brows.append(self._brows(log_f0))
        return blinks, gazes, brows

    def _blink(self) -> float:
        """This frame's blink value; NaN: not blinking (the shapes' value stays)."""
        self._since_blink += 1
        if self._blink_frame < 0 and self._since_blink > 1.5 * self.fps:
            # A pause just began after speech: blink more often there (phrase ends).
            rate_per_s = 1.2 if self._quiet_frames == 3 else 0.17
            if self.rng.random() < rate_per_s / self.fps or self._since_blink > 6 * self.fps:
                self._blink_frame = 0
        if self._blink_frame < 0:
            return float("nan")
        value = self.BLINK_SHAPE[self._blink_frame]
        self._blink_frame += 1
        if self._blink_frame == len(self.BLINK_SHAPE):
            self._blink_frame, self._since_blink = -1, 0
        return value

    def _saccade(self, speaking: bool) -> tuple[float, float]:
        self._next_saccade -= 1
        if self._next_saccade <= 0:
            spread = (0.25, 0.15) if speaking else (0.12, 0.08)
            target = self.rng.normal(0.0, spread) * (self.rng.random() > 0.3)
            self._gaze_target = (float(target[0]), float(target[1]))
            self._next_saccade = int(self.rng.integers(int(0.4 * self.fps), int(2 * self.fps)))
        # A saccade lands in ~2 frames.
        yaw = self._gaze[0] + 0.7 * (self._gaze_target[0] - self._gaze[0])
        pitch = self._gaze[1] + 0.7 * (self._gaze_target[1] - self._gaze[1])
        self._gaze = (yaw, pitch)
        return min(1.0, max(-1.0, yaw)), min(1.0, max(-1.0, pitch))

    def _brows(self, log_f0: float) -> float:
        target = 0.0
        if log_f0 > 0:
            self._pitch_mean = log_f0 if self._pitch_mean == 0 else self._pitch_mean + 0.02 * (log_f0 - self._pitch_mean)
            target = min(0.6, max(0.0, 4.0 * (log_f0 - self._pitch_mean - 0.05)))
        self._brow += (0.5 if target > self._brow else 0.12) * (target - self._brow)
        return self._brow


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
