"""Co-speech motion composed from real capture (Bandai Namco), for the demo corpus.

Per speaker a motion style (the capture's own styles). The timeline of a take:
- idle in silence and between gestures: low-motion stretches of the style's takes
  (standing, breathing, weight shifts), played forward and backward so they never end
  and never freeze;
- lexical gestures on trigger words (models/dataset/gesture_words.TRIGGERS), the clip's
  stroke (peak hand speed) placed on the word's onset;
- beat gestures (an excerpt around a stroke, at reduced amplitude) on stressed
  syllables at utterance onsets and every few seconds of running speech.

A gesture cross-fades with the idle stream that keeps running under it (Slerp per
joint, smoothstep weight in over the first ``BLEND_S`` and out over the last), so pose
and velocity stay continuous. Gestures drive the upper body only; hips and legs stay on
the idle stream, so blend points cannot make the feet slide.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.bvh import BvhMotion, read_bvh
from gesturestream.models.motion.clips import smoothstep
from gesturestream.models.motion.rotations import quat_conjugate, quat_multiply, quat_rotate, slerp
from gesturestream.models.motion.skeleton import Skeleton, forward_kinematics

FPS = 30.0
BLEND_S = 0.3
BEAT_GAIN = 0.55  # beats are smaller versions of a gesture
UPRIGHT_MAX_TILT_DEG = 25.0  # idle stretches: the bottom of a bow is not standing
FILE_PATTERN = re.compile(r"dataset-(\d)_([a-z-]+)_([a-z-]+)_(\d+)")

# Gesture kind -> capture contents that express it, in order of preference.
KIND_CONTENTS: dict[str, tuple[str, ...]] = {
    "greeting": ("wave-right-hand", "wave-both-hands", "bye"),
    "farewell": ("byebye", "bye", "wave-left-hand"),
    "deictic": ("guide",),
    "thanks": ("bow",),
    "self": ("raise-up-right-hand", "raise-up-left-hand"),
    "call": ("call", "raise-up-both-hands"),
    "respond": ("respond", "raise-up-right-hand"),
    "beat": ("raise-up-right-hand", "raise-up-left-hand", "guide", "respond"),
}


@dataclass(frozen=True)
class Segment:
    """A piece of capture: local translations (F, J, 3) and rotations (F, J, 4)."""

    translations: NDArray[np.float64]
    rotations: NDArray[np.float64]
    stroke: int = 0  # frame of peak hand speed
    source: str = ""

    @property
    def frames(self) -> int:
        return int(self.rotations.shape[0])


@dataclass
class StyleLibrary:
    skeleton: Skeleton
    gestures: dict[str, list[Segment]]  # content -> gesture parts (onset..offset)
    idle: list[Segment]  # low-motion stretches

    def for_kind(self, kind: str, rng: np.random.Generator) -> Segment | None:
        for content in KIND_CONTENTS[kind]:
            if self.gestures.get(content):
                options = self.gestures[content]
                return options[int(rng.integers(len(options)))]
        return None


def _hands(skeleton: Skeleton) -> list[int]:
    return [i for i, n in enumerate(skeleton.names) if n.lower().startswith("hand")]


def _speed(positions: NDArray[np.float64]) -> NDArray[np.float64]:
    """Largest per-frame displacement over the given joints, (F,), first frame repeated."""
    speed = np.linalg.norm(np.diff(positions, axis=0), axis=-1).max(axis=1)
    return np.concatenate([speed[:1], speed])


def hands_below_hips(skeleton: Skeleton, positions: NDArray[np.float64]) -> NDArray[np.bool_]:
    hips = 1 if skeleton.joint_count > 1 and skeleton.parents[1] == 0 else 0
    return np.all(positions[:, _hands(skeleton), 1] < positions[:, hips : hips + 1, 1] - 5.0, axis=1)


def upright(skeleton: Skeleton, positions: NDArray[np.float64]) -> NDArray[np.bool_]:
    """Frames whose hips-to-head line is within ``UPRIGHT_MAX_TILT_DEG`` of vertical."""
    hips = 1 if skeleton.joint_count > 1 and skeleton.parents[1] == 0 else 0
    head = next((j for j, n in enumerate(skeleton.names) if n.lower() == "head"), skeleton.joint_count - 1)
    line = positions[:, head] - positions[:, hips]
    cosine = line[:, 1] / np.maximum(np.linalg.norm(line, axis=-1), 1e-9)
    return cosine > np.cos(np.radians(UPRIGHT_MAX_TILT_DEG))


def _smooth(values: NDArray[np.float64], width: int = 5) -> NDArray[np.float64]:
    kernel = np.ones(width) / width
    return np.convolve(np.pad(values, width // 2, mode="edge"), kernel, mode="valid")


def load_style(motion_dir: Path, d1_style: str, d2_style: str) -> StyleLibrary:
    """Gesture parts and idle stretches of one style; contents missing in that style come
    from ``normal`` (the only style some contents were captured in)."""
    files: dict[str, list[Path]] = {}
    for path in sorted(Path(motion_dir).rglob("*.bvh")):
        match = FILE_PATTERN.fullmatch(path.stem)
        if not match:
            continue
        dataset, content, style = match.group(1), match.group(2), match.group(3)
        wanted = d1_style if dataset == "1" else d2_style
        if style == wanted or style == "normal":
            files.setdefault(content, []).append(path)
    skeleton: Skeleton | None = None
    gestures: dict[str, list[Segment]] = {}
    idle: list[Segment] = []
    for content, paths in sorted(files.items()):
        styled = [p for p in paths if p.stem.split("_")[2] != "normal"] or paths
        for path in styled[:4]:
            motion = read_bvh(path)
            skeleton = skeleton or motion.skeleton
            translations, rotations = motion.local_translations(), motion.local_rotations()
            positions, _ = forward_kinematics(motion.skeleton.parents, translations, rotations)
            speed = _smooth(_speed(positions[:, _hands(motion.skeleton)]))
            active = np.flatnonzero(speed > 0.2 * speed.max())
            # Pre- and post-roll longer than the blend, so the cross-fades happen while the
            # hands are slow where the take allows (many takes start mid-motion).
            roll = round(BLEND_S * FPS) + 2
            if active.size:
                onset, offset = max(0, int(active[0]) - roll), min(motion.frame_count, int(active[-1]) + roll)
                stroke = int(np.argmax(speed[onset:offset]))
                gestures.setdefault(content, []).append(
                    Segment(translations[onset:offset], rotations[onset:offset], stroke, path.stem)
                )
            calm = _smooth(_speed(positions)) < 0.35
            # Idle means standing upright with the hands down, not holding a gesture
            # (or the bottom of a bow) still.
            calm &= hands_below_hips(motion.skeleton, positions) & upright(motion.skeleton, positions)
            for start, stop in _runs(calm, minimum=15):
                idle.append(Segment(translations[start:stop], rotations[start:stop], 0, f"{path.stem}@{start}"))
    if skeleton is None or not idle:
        raise FileNotFoundError(f"{motion_dir}: no usable Bandai Namco takes for styles {d1_style}/{d2_style}")
    return StyleLibrary(skeleton, gestures, idle)


def _runs(mask: NDArray[np.bool_], minimum: int) -> list[tuple[int, int]]:
    runs, start = [], None
    for index, value in enumerate([*mask.tolist(), False]):
        if value and start is None:
            start = index
        elif not value and start is not None:
            if index - start >= minimum:
                runs.append((start, index))
            start = None
    return runs


@dataclass(frozen=True)
class GestureEvent:
    kind: str
    stroke_frame: int  # where the stroke lands in the take
    cue: str = ""  # the trigger word that asked for it ("" for questions and beats)
    # Where the gesture begins instead, if set: it starts there and its stroke lands
    # where its own timing puts it (``placed`` reports that stroke frame).
    begin_frame: int | None = None
    cue_s: float | None = None  # the trigger word's onset, for lexical gestures


@dataclass
class CompositionReport:
    gestures: dict[str, int]
    used: list[Segment] = field(default_factory=list)  # the capture the take drew on
    fades: list[tuple[int, int, int, int]] = field(default_factory=list)  # (in start, in end, out start, out end)
    placed: list[GestureEvent] = field(default_factory=list)  # the events that got a gesture
    max_blend_step_cm: float = 0.0  # largest per-frame joint displacement in blend windows
    capture_step_max_cm: float = 0.0  # the largest within the capture segments used
    max_blend_jerk_cm: float = 0.0  # largest change of per-frame displacement in blend windows
    capture_jerk_max_cm: float = 0.0  # the largest within the capture segments used
    foot_slide_cm_s: float = 0.0  # toe horizontal speed in contact, at blend points (median)
    capture_foot_slide_cm_s: float = 0.0  # the same measure away from blend points


class Composer:
    """Builds one take's motion.

    The lower body (root translation, hips, legs) always comes from the idle stream, so
    the feet stay planted; gestures replace the upper body (the child of the hips that
    leads to the head, and everything below it). The spine's local rotation is
    re-expressed against the idle hips so the upper body keeps the gesture's own global
    orientation (a bow still bows)."""

    def __init__(self, library: StyleLibrary, rng: np.random.Generator) -> None:
        self.library = library
        self.rng = rng
        skeleton = library.skeleton
        self.root = 1 if skeleton.joint_count > 1 and skeleton.parents[1] == 0 else 0
        self.blend_frames = round(BLEND_S * FPS)
        children = [j for j, p in enumerate(skeleton.parents) if p == self.root]
        head = next((j for j, n in enumerate(skeleton.names) if n.lower() == "head"), skeleton.joint_count - 1)
        self.spine = next(c for c in children if _is_ancestor(skeleton.parents, c, head))
        self.upper = [j for j in range(skeleton.joint_count) if _is_ancestor(skeleton.parents, self.spine, j)]

    def _fade_frames(
        self,
        idle_translation: NDArray[np.float64],
        idle_rotation: NDArray[np.float64],
        gesture: NDArray[np.float64],
        fastest_cm: float,
    ) -> int:
        """Frames for a smoothstep fade between the idle pose and a gesture pose: the
        smoothstep's peak rate (1.5 / frames) times the largest joint gap must stay
        within ``fastest_cm``, the fastest step of the gesture's own capture."""
        skeleton = self.library.skeleton
        mixed = idle_rotation.copy()
        mixed[self.upper] = gesture[self.upper]
        both = forward_kinematics(skeleton.parents, np.stack([idle_translation] * 2), np.stack([idle_rotation, mixed]))[0]
        gap_cm = float(np.linalg.norm(both[1] - both[0], axis=-1).max())
        return int(np.clip(np.ceil(1.5 * gap_cm / fastest_cm), self.blend_frames, 3 * self.blend_frames))

    def _idle_stream(self, frames: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """One calm stretch of capture, played forward and backward (a ping-pong): it
        never ends, never freezes, and has no seams."""
        long_pieces = [p for p in self.library.idle if p.frames >= 30] or self.library.idle
        piece = long_pieces[int(self.rng.integers(len(long_pieces)))]
        order = (
            np.concatenate([np.arange(piece.frames), np.arange(piece.frames - 2, 0, -1)])
            if piece.frames > 2
            else np.arange(piece.frames)
        )
        start = int(self.rng.integers(len(order)))
        index = order[(start + np.arange(frames)) % len(order)]
        translations, rotations = piece.translations[index].copy(), piece.rotations[index].copy()
        translations[:, self.root, [0, 2]] -= translations[0, self.root, [0, 2]]  # stand at the origin
        return translations, rotations

    def compose(
        self, frames: int, events: Sequence[GestureEvent]
    ) -> tuple[NDArray[np.float64], NDArray[np.float64], CompositionReport]:
        idle_t, idle_r = self._idle_stream(frames)
        out_t, out_r = idle_t.copy(), idle_r.copy()
        upper = self.upper
        counts: dict[str, int] = {}
        used: list[Segment] = []
        fades: list[tuple[int, int, int, int]] = []
        placed: list[GestureEvent] = []
        busy_until = 0
        for event in sorted(events, key=lambda e: e.stroke_frame):
            segment = self.library.for_kind(event.kind, self.rng)
            if segment is None:
                continue
            if event.kind == "beat":  # an excerpt around the stroke
                start, stop = max(0, segment.stroke - 16), min(segment.frames, segment.stroke + 16)
                segment = Segment(
                    segment.translations[start:stop], segment.rotations[start:stop], segment.stroke - start, segment.source
                )
            begin = event.stroke_frame - segment.stroke if event.begin_frame is None else event.begin_frame
            if begin < busy_until + 2 or begin < 1 or begin + segment.frames + 3 * self.blend_frames >= frames:
                continue
            # Fades last at least BLEND_S, longer when the poses are far apart, so the
            # sweep is no faster than the capture itself moves.
            own = forward_kinematics(self.library.skeleton.parents, segment.translations, segment.rotations)[0]
            fastest_cm = max(float(_speed(own).max()), 1.0)
            fade_in = self._fade_frames(idle_t[begin], idle_r[begin], segment.rotations[0], fastest_cm)
            fade_out = self._fade_frames(idle_t[begin], idle_r[begin], segment.rotations[-1], fastest_cm)
            # Ease the gesture in and out of its own motion too: played slowly at first
            # and at the end (many capture takes start mid-motion), at full speed between.
            gesture, warped_stroke, fade_in, fade_out = _eased(segment, fade_in, fade_out)
            begin = event.stroke_frame - warped_stroke if event.begin_frame is None else event.begin_frame
            end = begin + len(gesture)
            if begin < busy_until + 2 or begin < 1 or end + self.blend_frames >= frames:
                continue
            # Keep the gesture's upper-body orientation on top of the idle hips, turned
            # about the vertical so the gesture faces where the character faces.
            hips_idle = idle_r[begin:end, self.root]
            turn = _yaw_quat(_heading(hips_idle[0]) - _heading(gesture[0, self.root]))
            hips_gesture = quat_multiply(np.broadcast_to(turn, (len(gesture), 4)), gesture[:, self.root])
            gesture[:, self.spine] = quat_multiply(quat_multiply(quat_conjugate(hips_idle), hips_gesture), gesture[:, self.spine])
            # Cross-fade with the idle stream under it: smoothstep weights keep pose and
            # velocity continuous.
            weight = np.ones(len(gesture))
            weight[:fade_in] = smoothstep((np.arange(fade_in) + 1) / (fade_in + 1))
            if fade_out:
                weight[len(gesture) - fade_out :] = np.minimum(
                    weight[len(gesture) - fade_out :], smoothstep((np.arange(fade_out) + 1) / (fade_out + 1))[::-1]
                )
            fades.append((begin, begin + fade_in, end - fade_out, end))
            if event.kind == "beat":
                weight *= BEAT_GAIN  # smaller: part of the way from the idle pose
            weights = np.repeat(weight[:, None], len(upper), axis=1)
            out_r[begin:end, upper] = slerp(idle_r[begin:end][:, upper], gesture[:, upper], weights)
            counts[event.kind] = counts.get(event.kind, 0) + 1
            used.append(segment)
            placed.append(replace(event, stroke_frame=begin + warped_stroke))
            busy_until = end + 2
        return out_t, out_r, CompositionReport(counts, used, fades, placed)


def _eased(segment: Segment, fade_in: int, fade_out: int) -> tuple[NDArray[np.float64], int, int, int]:
    """The segment's rotations re-timed: the playback rate rises from 0 to 1 over the
    first ``fade_in`` output frames and falls back to 0 over the last ``fade_out`` (both
    smoothstep), full speed between. Returns the rotations (F', J, 4), the output frame
    of the stroke, and the fades (shortened if the segment is too short for them)."""
    last = segment.frames - 1
    while True:
        ramp_in = smoothstep((np.arange(fade_in) + 1) / (fade_in + 1))
        ramp_out = smoothstep((np.arange(fade_out) + 1) / (fade_out + 1))[::-1]
        middle = last - ramp_in.sum() - ramp_out.sum()
        if middle >= 0 or (fade_in <= 1 and fade_out <= 1):
            break
        fade_in, fade_out = max(1, fade_in - 1), max(1, fade_out - 1)
    steps = np.concatenate([[0.0], ramp_in, np.ones(int(np.floor(max(middle, 0.0)))), ramp_out])
    times = np.minimum(np.cumsum(steps), last)
    if times[-1] < last:
        times = np.append(times, last)
    low = np.floor(times).astype(int)
    high = np.minimum(low + 1, last)
    fraction = times - low
    joints = segment.rotations.shape[1]
    rotations = slerp(segment.rotations[low], segment.rotations[high], np.repeat(fraction[:, None], joints, axis=1))
    stroke = int(np.searchsorted(times, segment.stroke))
    return rotations, min(stroke, len(times) - 1), fade_in, min(fade_out, len(times) - fade_in)


def _heading(rotation: NDArray[np.float64]) -> float:
    """Angle about the vertical (Y) of a horizontal axis carried by ``rotation``."""
    for axis in ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)):
        direction = quat_rotate(rotation, np.array(axis))
        if np.hypot(direction[0], direction[2]) > 0.3:
            return float(np.arctan2(direction[0], direction[2]))
    return 0.0


def _yaw_quat(angle: float) -> NDArray[np.float64]:
    return np.array([0.0, np.sin(angle / 2), 0.0, np.cos(angle / 2)])


def _is_ancestor(parents: tuple[int, ...], ancestor: int, joint: int) -> bool:
    while joint >= 0:
        if joint == ancestor:
            return True
        joint = parents[joint]
    return False


def measure_blends(
    skeleton: Skeleton, translations: NDArray[np.float64], rotations: NDArray[np.float64], report: CompositionReport, root: int
) -> None:
    """Fill the report's discontinuity figures: the largest joint step in the frames
    around blend points against the capture's own 99th percentile step, and toe sliding
    (horizontal toe speed while the toe is on the ground) at and away from blend points."""
    positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
    velocity = np.diff(positions, axis=0)
    steps = np.linalg.norm(velocity, axis=-1).max(axis=1)
    jerk = np.concatenate([[0.0], np.linalg.norm(np.diff(velocity, axis=0), axis=-1).max(axis=1)])
    near = np.zeros(len(steps), dtype=bool)
    for fade_in_start, fade_in_end, fade_out_start, fade_out_end in report.fades:
        near[max(0, fade_in_start - 2) : fade_in_end + 2] = True
        near[max(0, fade_out_start - 2) : fade_out_end + 2] = True
    report.max_blend_step_cm = float(steps[near].max()) if near.any() else 0.0
    report.max_blend_jerk_cm = float(jerk[near].max()) if near.any() else 0.0
    for segment in report.used:  # the same measures on the raw capture
        raw, _ = forward_kinematics(skeleton.parents, segment.translations, segment.rotations)
        raw_velocity = np.diff(raw, axis=0)
        report.capture_step_max_cm = max(report.capture_step_max_cm, float(np.linalg.norm(raw_velocity, axis=-1).max()))
        if len(raw_velocity) > 1:
            raw_jerk = float(np.linalg.norm(np.diff(raw_velocity, axis=0), axis=-1).max())
            report.capture_jerk_max_cm = max(report.capture_jerk_max_cm, raw_jerk)
    toes = [i for i, n in enumerate(skeleton.names) if n.lower().startswith("toe")]
    if not toes:
        return
    toe = positions[:, toes]
    height = toe[..., 1]
    on_ground = height[1:] < height.min(axis=0) + 2.0
    horizontal = np.linalg.norm(np.diff(toe[..., [0, 2]], axis=0), axis=-1) * FPS
    at_blends = horizontal[near[:, None].repeat(len(toes), 1) & on_ground]
    elsewhere = horizontal[~near[:, None].repeat(len(toes), 1) & on_ground]
    report.foot_slide_cm_s = float(np.median(at_blends)) if at_blends.size else 0.0
    report.capture_foot_slide_cm_s = float(np.median(elsewhere)) if elsewhere.size else 0.0


def to_bvh(skeleton: Skeleton, translations: NDArray[np.float64], rotations: NDArray[np.float64], root: int) -> BvhMotion:
    fixed = np.broadcast_to(skeleton.offsets, translations.shape).copy()
    fixed[:, root] = translations[:, root]
    return BvhMotion.from_transforms(skeleton, 1.0 / FPS, fixed, rotations)
