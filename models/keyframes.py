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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from gesturestream.models.rotations import FloatArray, slerp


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

    @property
    def previous(self) -> Keyframe | None:
        return self._previous

    def push(self, key: Keyframe) -> tuple[FloatArray, FloatArray]:
        """Frames ``(previous key, this key]``: root (n, 3) and rotations (n, J, 4)."""
        root, rotations = interpolate_keyframes([self._previous], [key], self.interval)[0]
        self.advance(key, len(root))
        return root, rotations

    def advance(self, key: Keyframe, frames: int) -> None:
        """Account for keyframes framed outside (``interpolate_keyframes`` from this
        interpolator's previous key): ``key`` is now the last, ``frames`` were made."""
        self._previous = key
        self._frames_out += frames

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


def interpolate_keyframes(
    previous: Sequence[Keyframe | None], keys: Sequence[Keyframe], interval: int
) -> list[tuple[FloatArray, FloatArray]]:
    """For each pair, the frames ``(previous, key]`` (the key alone where previous is
    None): one vectorised Slerp over all pairs, however many sessions and keyframes they
    come from (per-call numpy overhead, not arithmetic, is the cost of one pair). Every
    pair's result is the same as alone: all of it is row-wise."""
    results = [(key.root_translation[None].copy(), key.rotations[None].copy()) for key in keys]
    moving = [(i, p, k) for i, (p, k) in enumerate(zip(previous, keys, strict=True)) if p is not None]
    if not moving:
        return results
    joints = moving[0][2].rotations.shape[0]
    t = np.arange(1, interval + 1) / interval
    previous_roots = np.stack([p.root_translation for _, p, _ in moving])[:, None]
    key_roots = np.stack([k.root_translation for _, _, k in moving])[:, None]
    roots = previous_roots + t[None, :, None] * (key_roots - previous_roots)
    shape = (len(moving), interval, joints, 4)
    rotations = slerp(
        np.broadcast_to(np.stack([p.rotations for _, p, _ in moving])[:, None], shape),
        np.broadcast_to(np.stack([k.rotations for _, _, k in moving])[:, None], shape),
        np.broadcast_to(t[None, :, None], shape[:3]),
    )
    for row, (index, _, key) in enumerate(moving):
        # The keyframe's own frame is the keyframe exactly (Slerp at t = 1 may give -q).
        roots[row, -1], rotations[row, -1] = key.root_translation, key.rotations
        results[index] = (roots[row], rotations[row])
    return results
