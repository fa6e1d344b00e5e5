"""The clip source: a shared library of BVH clips and a per-session player.

The library is loaded once and never mutated; each session owns a ``ClipPlayer``,
whose state (what plays, where, what it blends from) is explicit on the player.
Poses are ``(translations (J, 3), rotations (J, 4) xyzw)`` in authored units.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gesturestream.models.motion.bvh import BvhError, nominal_fps, read_bvh
from gesturestream.models.motion.rotations import FloatArray, quat_conjugate, quat_identity, quat_multiply, slerp
from gesturestream.models.motion.skeleton import Skeleton

log = logging.getLogger(__name__)

BUNDLED_CLIP_DIR = Path(__file__).parents[1] / "clips"


class UnknownClip(KeyError):
    pass


@dataclass(frozen=True)
class Clip:
    name: str
    translations: FloatArray  # (F, J, 3)
    rotations: FloatArray  # (F, J, 4)

    @property
    def frame_count(self) -> int:
        return int(self.rotations.shape[0])


@dataclass(frozen=True)
class ClipLibrary:
    skeleton: Skeleton
    fps: float
    clips: dict[str, Clip]
    rest_translations: FloatArray  # (J, 3)
    rest_rotations: FloatArray  # (J, 4)

    @classmethod
    def load(cls, directory: Path = BUNDLED_CLIP_DIR, rest_clip: str | None = None) -> ClipLibrary:
        """Every ``*.bvh`` under ``directory``; all must share one skeleton and frame rate.

        The rest pose is the first frame of ``rest_clip`` (default: the first clip by
        name): a real standing pose, since a zero-rotation pose of a rig whose bone axes
        are not world-aligned is not a human pose at all.
        """
        paths = sorted(Path(directory).glob("*.bvh"))
        if not paths:
            raise FileNotFoundError(f"no .bvh clips in {directory}")
        skeleton: Skeleton | None = None
        frame_time_s = 0.0
        clips: dict[str, Clip] = {}
        for path in paths:
            try:
                motion = read_bvh(path)
            except (BvhError, UnicodeDecodeError) as error:
                raise BvhError(f"{path}: {error}") from error
            if skeleton is None:
                skeleton, frame_time_s = motion.skeleton, motion.frame_time_s
            elif not skeleton.same_topology(motion.skeleton):
                raise BvhError(f"{path}: skeleton differs from {paths[0].name}; one library holds one skeleton")
            elif abs(motion.frame_time_s - frame_time_s) > 1e-6:
                raise BvhError(f"{path}: frame time {motion.frame_time_s} differs from {frame_time_s}")
            if motion.frame_count == 0:
                raise BvhError(f"{path}: no frames")
            clips[path.stem] = Clip(path.stem, motion.local_translations(), motion.local_rotations())
        assert skeleton is not None
        rest_name = rest_clip or paths[0].stem
        if rest_name not in clips:
            raise UnknownClip(rest_name)
        rest = clips[rest_name]
        log.info(
            "clip library: %d clips from %s, %d joints, %.3g fps", len(clips), directory, skeleton.joint_count, 1 / frame_time_s
        )
        return cls(skeleton, nominal_fps(frame_time_s), clips, rest.translations[0].copy(), rest.rotations[0].copy())

    def describe_clips(self) -> tuple[dict[str, object], ...]:
        return tuple(
            {"name": name, "frames": clip.frame_count, "duration_s": round(clip.frame_count / self.fps, 6)}
            for name, clip in sorted(self.clips.items())
        )


def smoothstep(x: FloatArray | float) -> FloatArray:
    """3x^2 - 2x^3 on [0, 1], clamped outside; scalars or arrays."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


class ClipPlayer:
    """Per-session clip playback; ``next_pose()`` advances one frame.

    Transitions use offset blending: at a change, the difference between the pose shown
    now and the new motion's first pose becomes a per-joint offset (a rotation, Slerp'd
    to identity, and a translation, faded linearly) that decays over ``blend_s`` with a
    smoothstep, while the new motion plays with its own velocity. So the pose never
    jumps and the motion never freezes; a loop whose ends nearly meet wraps seamlessly.
    ``play`` starts a clip now; a one-shot clip ends by blending into the rest pose,
    and a looping clip into its own start.
    """

    def __init__(self, library: ClipLibrary, default_blend_s: float = 0.3) -> None:
        self.library = library
        self.default_blend_s = default_blend_s
        self._clip: Clip | None = None  # None: the rest pose
        self._frame = 0
        self._loop = False
        self._blend_s = default_blend_s
        self._offset: tuple[FloatArray, FloatArray] | None = None  # (translations, rotations)
        self._blend_frames = 1
        self._blend_elapsed = 0

    @property
    def playing(self) -> str | None:
        """Name of the clip now playing, None when holding the rest pose."""
        return self._clip.name if self._clip is not None else None

    @property
    def looping(self) -> bool:
        return self._loop and self._clip is not None

    @property
    def settled(self) -> bool:
        """Nothing plays and no blend is in progress."""
        return self._clip is None and self._offset is None

    def play(self, name: str, loop: bool = False, blend_s: float | None = None) -> None:
        clip = self.library.clips.get(name)
        if clip is None:
            raise UnknownClip(name)
        self._loop = loop
        self._blend_s = self.default_blend_s if blend_s is None else blend_s
        self._transition(clip)

    def _base_pose(self) -> tuple[FloatArray, FloatArray]:
        if self._clip is None:
            return self.library.rest_translations, self.library.rest_rotations
        return self._clip.translations[self._frame], self._clip.rotations[self._frame]

    def _shown_pose(self) -> tuple[FloatArray, FloatArray]:
        translations, rotations = self._base_pose()
        if self._offset is None:
            return translations, rotations
        remaining = 1.0 - smoothstep(self._blend_elapsed / self._blend_frames)
        offset_translations, offset_rotations = self._offset
        joint_count = rotations.shape[0]
        decayed = slerp(quat_identity((joint_count,)), offset_rotations, np.full(joint_count, remaining))
        return translations + remaining * offset_translations, quat_multiply(decayed, rotations)

    def _transition(self, clip: Clip | None) -> None:
        shown_translations, shown_rotations = self._shown_pose()
        self._clip, self._frame = clip, 0
        start_translations, start_rotations = self._base_pose()
        self._offset = (
            shown_translations - start_translations,
            quat_multiply(shown_rotations, quat_conjugate(start_rotations)),
        )
        self._blend_frames = max(1, round(self._blend_s * self.library.fps))
        self._blend_elapsed = 0

    def next_pose(self) -> tuple[FloatArray, FloatArray]:
        pose = self._shown_pose()
        self._advance()
        return pose

    def _advance(self) -> None:
        if self._offset is not None:
            self._blend_elapsed += 1
            if self._blend_elapsed >= self._blend_frames:
                self._offset = None
        if self._clip is None:
            return
        self._frame += 1
        if self._frame >= self._clip.frame_count:
            self._frame = self._clip.frame_count - 1
            self._transition(self._clip if self._loop else None)
