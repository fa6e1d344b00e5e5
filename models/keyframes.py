"""Keyframes to frames: the thesis's inference scheme (4.3) decodes one pose every
``interval`` frames and fills the frames between with Slerp for rotations and linear
interpolation for the root translation.

Streaming and exact: keyframe ``k`` sits on frame ``k * interval``. ``push(key)`` returns
the frames after the previous keyframe up to and including this one (the first push:
the keyframe alone), so a keyframe's own frame leaves as soon as it is decoded;
``finish(total)`` returns the rest up to ``total`` frames, holding the last keyframe, so
a session always yields exactly ``total`` frames whatever the number of keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.rotations import FloatArray, slerp


@dataclass(frozen=True)
class Keyframe:
    root_translation: FloatArray  # (3,)
    rotations: FloatArray  # (J, 4) xyzw


class KeyframeInterpolator:
    def __init__(self, interval: int) -> None:
        if interval < 1:
            raise ValueError("interval must be >= 1")
        self.interval = interval
        self._previous: Keyframe | None = None
        self._frames_out = 0

    @property
    def frames_out(self) -> int:
        return self._frames_out

    def push(self, key: Keyframe) -> tuple[FloatArray, FloatArray]:
        """Frames ``(previous key, this key]``: root (n, 3) and rotations (n, J, 4)."""
        previous, self._previous = self._previous, key
        if previous is None:
            self._frames_out += 1
            return key.root_translation[None].copy(), key.rotations[None].copy()
        t = np.arange(1, self.interval + 1) / self.interval
        root = previous.root_translation[None] + t[:, None] * (key.root_translation - previous.root_translation)[None]
        joints = key.rotations.shape[0]
        rotations = slerp(
            np.broadcast_to(previous.rotations, (self.interval, joints, 4)),
            np.broadcast_to(key.rotations, (self.interval, joints, 4)),
            np.repeat(t[:, None], joints, axis=1),
        )
        # The keyframe's own frame is the keyframe exactly (Slerp at t = 1 may give -q).
        root[-1], rotations[-1] = key.root_translation, key.rotations
        self._frames_out += self.interval
        return root, rotations

    def finish(self, total_frames: int) -> tuple[FloatArray, FloatArray]:
        """The frames from the last keyframe to ``total_frames``, holding it."""
        if self._previous is None:
            raise RuntimeError("finish before any keyframe")
        count = max(0, total_frames - self._frames_out)
        joints = self._previous.rotations.shape[0]
        self._frames_out += count
        return (
            np.broadcast_to(self._previous.root_translation, (count, 3)).copy(),
            np.broadcast_to(self._previous.rotations, (count, joints, 4)).copy(),
        )
