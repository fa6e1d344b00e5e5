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

from models.bvh import BvhError, read_bvh
from models.rotations import FloatArray, slerp
from models.skeleton import Skeleton

log = logging.getLogger(__name__)

BUNDLED_CLIP_DIR = Path(__file__).parent / "clips"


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


def nominal_fps(frame_time_s: float) -> float:
    """BVH prints 1/30 s as 0.0333333; take the whole rate it means, so pacing and
    frame counts use exactly 30 fps and not 30.00003."""
    fps = 1.0 / frame_time_s
    return float(round(fps)) if abs(fps - round(fps)) < 1e-3 else fps


def smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@dataclass
class _Layer:
    """A clip playing from a frame, or (clip None) a held pose."""

    clip: Clip | None
    frame: int
    held_translations: FloatArray
    held_rotations: FloatArray

    def pose(self) -> tuple[FloatArray, FloatArray]:
        if self.clip is None:
            return self.held_translations, self.held_rotations
        index = min(self.frame, self.clip.frame_count - 1)
        return self.clip.translations[index], self.clip.rotations[index]


class ClipPlayer:
    """Per-session clip playback; ``next_pose()`` advances one frame.

    ``play`` cross-fades from the pose showing now (mid-blend included) to the new clip
    over ``blend_s``, Slerp per joint with a smoothstep weight. A clip that ends blends
    back to the rest pose (or, looping, into its own start) over the same time, so
    there is never a pop.
    """

    def __init__(self, library: ClipLibrary, default_blend_s: float = 0.3) -> None:
        self.library = library
        self.default_blend_s = default_blend_s
        self._current = self._rest_layer()
        self._previous: _Layer | None = None
        self._loop = False
        self._blend_s = default_blend_s
        self._blend_frames = 0
        self._blend_elapsed = 0

    def _rest_layer(self) -> _Layer:
        return _Layer(None, 0, self.library.rest_translations, self.library.rest_rotations)

    @property
    def playing(self) -> str | None:
        """Name of the clip now playing, None when holding the rest pose."""
        return self._current.clip.name if self._current.clip is not None else None

    @property
    def looping(self) -> bool:
        return self._loop and self._current.clip is not None

    @property
    def settled(self) -> bool:
        """Nothing plays and no blend is in progress."""
        return self._current.clip is None and self._previous is None

    def play(self, name: str, loop: bool = False, blend_s: float | None = None) -> None:
        clip = self.library.clips.get(name)
        if clip is None:
            raise UnknownClip(name)
        self._loop = loop
        self._blend_s = self.default_blend_s if blend_s is None else blend_s
        self._start_blend(_Layer(clip, 0, clip.translations[0], clip.rotations[0]))

    def _start_blend(self, layer: _Layer) -> None:
        translations, rotations = self._blended_pose()
        # Freeze what shows now, so a blend started mid-blend does not jump.
        self._previous = _Layer(None, 0, translations.copy(), rotations.copy())
        self._current = layer
        self._blend_frames = max(1, round(self._blend_s * self.library.fps))
        self._blend_elapsed = 0

    def _blended_pose(self) -> tuple[FloatArray, FloatArray]:
        translations, rotations = self._current.pose()
        if self._previous is None:
            return translations, rotations
        weight = smoothstep(self._blend_elapsed / self._blend_frames)
        from_translations, from_rotations = self._previous.pose()
        return (
            from_translations + weight * (translations - from_translations),
            slerp(from_rotations, rotations, np.full(rotations.shape[0], weight)),
        )

    def next_pose(self) -> tuple[FloatArray, FloatArray]:
        pose = self._blended_pose()
        self._advance()
        return pose

    def _advance(self) -> None:
        if self._previous is not None:
            self._blend_elapsed += 1
            if self._blend_elapsed >= self._blend_frames:
                self._previous = None
        clip = self._current.clip
        if clip is None:
            return
        self._current.frame += 1
        if self._current.frame >= clip.frame_count:
            self._current.frame = clip.frame_count - 1
            if self._loop:
                self._start_blend(_Layer(clip, 0, clip.translations[0], clip.rotations[0]))
            else:
                self._start_blend(self._rest_layer())
