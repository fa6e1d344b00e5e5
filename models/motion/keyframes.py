"""Keyframes to frames: the thesis's inference scheme (4.3) decodes one pose every
``interval`` frames and fills the frames between.

The curve between keyframes is a cubic Hermite on the rotation group, C1 at every
keyframe and causal: the segment from key k to key k+1 is ``q(t) = q_k exp(v(t))``
with ``v`` the Hermite curve in q_k's tangent space from 0 to ``d = log(q_k^-1 q_k+1)``,
its tangent at each end the step that arrived there (``log(q_k-1^-1 q_k)`` at k, ``d``
at k+1; ``_tangents`` says why not a longer stencil). So it needs no keyframe after k+1
(no look-ahead beyond what Slerp needs), the velocity at a keyframe is the same on both
sides (exactly: at t = 1, ``v = d`` and ``v' = d`` commute), and where the steps repeat
(constant angular velocity) it *is* Slerp. Slerp alone (the thesis's) gives constant
velocity between keyframes and a velocity jump on each: a hand speed that changes only
on the keyframe grid (issue 28: phase lock 4.4, 80 % of frames with zero elbow
acceleration). The root translation takes the same Hermite in R^3. A keyframe with no
key before it takes its own step as the incoming tangent (the segment is Slerp).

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
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import (
    FloatArray,
    axis_angle_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
    quat_to_axis_angle,
)


@dataclass(frozen=True)
class Keyframe:
    root_translation: FloatArray  # (3,)
    rotations: FloatArray  # (J, 4) xyzw


class KeyframeInterpolator:
    def __init__(self, interval: int) -> None:
        if interval < 1:
            raise ValueError("interval must be >= 1")
        self.interval = interval
        self._earlier: list[Keyframe] = []  # the last keys framed, oldest first (2 at most)
        self._frames_out = 0

    @property
    def frames_out(self) -> int:
        return self._frames_out

    @property
    def previous(self) -> Keyframe | None:
        return self._earlier[-1] if self._earlier else None

    @property
    def earlier(self) -> list[Keyframe]:
        """The last keys framed, oldest first: the next segment's tangents come from them."""
        return list(self._earlier)

    def push(self, key: Keyframe) -> tuple[FloatArray, FloatArray]:
        """Frames ``(previous key, this key]``: root (n, 3) and rotations (n, J, 4)."""
        root, rotations = interpolate_keyframes([self._earlier], [key], self.interval)[0]
        self.advance(key, len(root))
        return root, rotations

    def advance(self, key: Keyframe, frames: int) -> None:
        """Account for keyframes framed outside (``interpolate_keyframes`` from this
        interpolator's previous key): ``key`` is now the last, ``frames`` were made."""
        self._earlier = [*self._earlier[-1:], key]
        self._frames_out += frames

    def finish(self, total_frames: int) -> tuple[FloatArray, FloatArray]:
        """The frames from the last keyframe to ``total_frames``, holding it."""
        last = self.previous
        if last is None:
            raise RuntimeError("finish before any keyframe")
        count = max(0, total_frames - self._frames_out)
        joints = last.rotations.shape[0]
        self._frames_out += count
        return (
            np.broadcast_to(last.root_translation, (count, 3)).copy(),
            np.broadcast_to(last.rotations, (count, joints, 4)).copy(),
        )


def interpolate_keyframes(
    earlier: Sequence[Sequence[Keyframe]], keys: Sequence[Keyframe], interval: int
) -> list[tuple[FloatArray, FloatArray]]:
    """For each row, the frames ``(previous key, key]`` (the key alone where it has no
    earlier keys); ``earlier``: the row's keys before it, oldest first, the last two
    used (the tangent). One vectorised pass over all rows, however many sessions and
    keyframes they come from (per-call numpy overhead, not arithmetic, is the cost of
    one row). Every row's result is the same as alone: all of it is row-wise."""
    results = [(key.root_translation[None].copy(), key.rotations[None].copy()) for key in keys]
    moving = [(i, list(e)[-2:], k) for i, (e, k) in enumerate(zip(earlier, keys, strict=True)) if len(e)]
    if not moving:
        return results
    t = np.arange(1, interval + 1) / interval
    h_start = (t**3 - 2 * t**2 + t)[None, :, None]  # Hermite h10: the start tangent's weight
    h_step = (-(t**3) + 2 * t**2)[None, :, None]  # h01 + h11: the end point and end tangent
    # Each row's chain k-1, k (the previous key), k+1 (the new one); a missing k-1 is
    # padded with k (its step is zero, and _tangents falls back to the new step).
    chains = [[*([e[0]] * (2 - len(e))), *e, k] for _, e, k in moving]
    depth = np.array([len(e) for _, e, _ in moving])
    roots = np.stack([[key.root_translation for key in chain] for chain in chains])  # (R, 3, 3)
    rots = np.stack([[key.rotations for key in chain] for chain in chains])  # (R, 3, J, 4)
    root_steps = np.diff(roots, axis=1)  # (R, 2, 3): into k, into k+1
    rot_steps = quat_to_axis_angle(quat_multiply(quat_conjugate(rots[:, :-1]), rots[:, 1:]))  # (R, 2, J, 3)
    # The end point and its tangent are the same step: one basis weighs both.
    root_in, root_step = _tangents(root_steps, depth)
    rot_in, rot_step = _tangents(rot_steps, depth)
    out_roots = roots[:, 1, None] + h_start * root_in[:, None] + h_step * root_step[:, None]
    offsets = h_start[..., None] * rot_in[:, None] + h_step[..., None] * rot_step[:, None]  # (R, n, J, 3)
    out_rots = quat_normalize(quat_multiply(rots[:, 1, None], axis_angle_to_quat(offsets)))
    for row, (index, _, key) in enumerate(moving):
        # The keyframe's own frame is the keyframe exactly (exp(log) may round).
        out_roots[row, -1], out_rots[row, -1] = key.root_translation, key.rotations
        results[index] = (out_roots[row], out_rots[row])
    return results


def _tangents(steps: FloatArray, depth: NDArray[np.int_]) -> tuple[FloatArray, FloatArray]:
    """Steps (R, 2, ...) into k and into k+1 -> the tangent at k (the step that arrived
    there; the new step where k is the first key, which makes the segment Slerp) and at
    k+1 (the new step). The end slope of a parabola through three keys (second order)
    follows real capture more closely, decimated to keyframes every 5 frames (phase lock
    1.16-1.52 against 1.26-1.66, six Bandai takes), but amplifies the model's
    keyframe-to-keyframe jitter (hand jerk 381 against 310 arm lengths/s^3 on the dev
    set, phase lock 1.68 both): the step is the tangent."""
    step_in, step_new = steps[:, 0], steps[:, 1]
    first = (depth < 2).reshape((-1,) + (1,) * (steps.ndim - 2))
    return np.where(first, step_new, step_in), step_new
