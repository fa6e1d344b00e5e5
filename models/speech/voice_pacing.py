"""Voice pacing: the arms move as fast as the voice lets them (one session's state).

A decoder trained on synthetic voices keeps gesturing through a real voice's pauses and
its soft syllables (issue 28: hand speed in pauses 0.72 of speech, loudness r 0.11 on
real readers). Pacing keeps the decoder's poses and changes when the arms reach them:
each frame, each arm joint goes a share ``k`` of the way from where it is to the
model's rotation (a moving average of the unit quaternions, normalised: the first-order
low-pass of a rotation), with

    k = min_follow + (1 - min_follow) * level ** follow_power

where ``level`` is the voice's loudness ``lookahead_frames`` ahead over its recent
peak (0 in silence, 1 at the loudest syllable so far; the peak falls
``level_fall_per_s`` nepers a second, so a quieter speaker reaches 1 again), averaged
over ``smoothing_frames`` centred frames. Loud syllables let the arms through at once
(a stroke lands on the stress), soft ones slow them, a pause nearly holds them; the
next onset catches up. The speaker's off hand (left for even speaker ids, right for odd;
the seed's parity for a session without one) follows with ``follow_power *
offhand_power_factor``: it moves on the loudest syllables only, so one hand often moves
alone. A step turns a joint by at most ``max_step_deg`` (the share is cut to it,
measured from where the joint is at the start of the frames paced together): the
catch-up on the first loud syllable after a pause is a stroke, not a jump.

The loudness is the audio features' own log energy (``AudioFeatureConfig``: the RMS of
each 60 Hz analysis window), which exists ``lookahead_frames + smoothing_frames // 2``
frames ahead before any frame is made (the model's look-ahead is longer: checked when
the model loads): no added latency, and every number depends only on the audio before
it, so a session's frames are identical under any chunking (tested).

Cost: per session the loudness bookkeeping and each frame's share (Python); the moving
average itself runs for every session of a runner's ``KEYFRAMES`` phase at once
(``pace_rows``; instruction counts in docs/BENCHMARKS.md).

Off for a model whose metadata has no ``voice_pacing`` (tools/export_onnx.py
``--voice-pacing``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.rotations import quat_normalize

Float64Array = NDArray[np.float64]
START_PEAK_RMS = 1e-4  # a level below speech at any sensible gain, -80 dBFS


@dataclass(frozen=True)
class VoicePacingConfig:
    joints: tuple[str, ...]  # the paced joints (the arms: shoulders to hands)
    min_follow: float = 0.02  # k in silence: a time constant of 1.6 s at 30 fps
    follow_power: float = 2.0
    offhand_power_factor: float = 2.0
    lookahead_frames: int = 3
    smoothing_frames: int = 3
    level_fall_per_s: float = 0.5
    max_step_deg: float = 8.0  # per frame and joint: a catch-up after a pause is a stroke, not a jump

    def __post_init__(self) -> None:
        if not 0.0 < self.min_follow <= 1.0:
            raise ValueError("voice pacing: min_follow must be in (0, 1]")
        if self.follow_power <= 0 or self.offhand_power_factor <= 0:
            raise ValueError("voice pacing: powers must be positive")
        if not 0.0 < self.max_step_deg <= 180.0:
            raise ValueError("voice pacing: max_step_deg must be in (0, 180]")
        if self.lookahead_frames < 0 or self.smoothing_frames < 1 or self.smoothing_frames % 2 == 0:
            raise ValueError("voice pacing: lookahead_frames >= 0, smoothing_frames odd and >= 1")

    @property
    def reach_frames(self) -> int:
        """How many frames after a frame its loudness must exist."""
        return self.lookahead_frames + self.smoothing_frames // 2

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "joints": list(self.joints)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> VoicePacingConfig:
        return cls(**{**data, "joints": tuple(data["joints"])})


ARM_JOINT_WORDS = ("Shoulder", "UpperArm", "LowerArm", "Hand")


def arm_joints(names: list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """The bundled skeleton's arm joints, shoulders to hands (fingers stay as made)."""
    found = tuple(n for n in names if any(n.startswith(w + "_") for w in ARM_JOINT_WORDS))
    if not found:
        raise ValueError(f"voice pacing: no arm joints ({', '.join(ARM_JOINT_WORDS)}_L/_R) among {list(names)[:8]}...")
    return found


class VoicePacing:
    """One session's pacing: the loudness it has heard and where each paced joint is."""

    def __init__(
        self, config: VoicePacingConfig, joint_names: tuple[str, ...], fps: float, audio_frames_per_motion_frame: int
    ) -> None:
        self.config = config
        names = list(joint_names)
        missing = [j for j in config.joints if j not in names]
        if missing:
            raise ValueError(f"voice pacing: joints {missing} not in the model's skeleton")
        self._joints = np.array([names.index(j) for j in config.joints])
        self._left = np.array([j.endswith("_L") for j in config.joints])
        self._per_frame = audio_frames_per_motion_frame
        self._peak_fall = math.exp(-config.level_fall_per_s / fps)
        self._energy_tail = np.zeros(0)  # mean squares of audio frames not yet a motion frame's
        self._loudness: list[float] = []  # RMS per motion frame, from ``_first_loudness``
        self._first_loudness = 0
        self._levels: list[float] = []  # level per motion frame (before smoothing), from ``_first_level``
        self._first_level = 0
        self._shares: list[tuple[float, float]] = []  # (main, off hand) per frame, from ``frames_paced``
        self._peak = START_PEAK_RMS
        self._average: Float64Array | None = None  # (paced joints, 4): where they are, unnormalised
        # Unit quaternions a rotation theta apart are 2 sin(theta / 4) apart (the chord).
        self._max_chord = 2.0 * math.sin(math.radians(config.max_step_deg) / 4.0)
        self.set_speaker(None, 0)
        self.frames_paced = 0

    def set_speaker(self, speaker: int | None, seed: int) -> None:
        """The off hand: the left for an even speaker id (right-handed), else the right."""
        offhand_is_left = (speaker if speaker is not None else seed) % 2 == 0
        self._offhand_column = (self._left == offhand_is_left).astype(np.intp)

    def push_log_energy(self, log_rms: NDArray[np.floating]) -> None:
        """The features' log-energy column, one value per audio frame, in order."""
        per, cfg = self._per_frame, self.config
        energy = np.concatenate([self._energy_tail, np.exp(2.0 * np.asarray(log_rms, np.float64))])
        whole = len(energy) // per * per
        self._loudness.extend(np.sqrt(energy[:whole].reshape(-1, per).mean(axis=1)).tolist())
        self._energy_tail = energy[whole:]
        # Levels for every frame whose look-ahead loudness exists (the peak runs in order).
        loudness_end = self._first_loudness + len(self._loudness)
        while self._first_level + len(self._levels) + cfg.lookahead_frames < loudness_end:
            ahead = self._loudness[self._first_level + len(self._levels) + cfg.lookahead_frames - self._first_loudness]
            self._peak = max(ahead, self._peak * self._peak_fall)
            self._levels.append(ahead / self._peak)
        # Shares for every frame whose smoothing window is known.
        half, levels_end = cfg.smoothing_frames // 2, self._first_level + len(self._levels)
        while self.frames_ready() + half < levels_end:
            frame = self.frames_ready()
            window = self._levels[max(0, frame - half) - self._first_level : frame + half + 1 - self._first_level]
            level = min(1.0, sum(window) / len(window))
            main = cfg.min_follow + (1.0 - cfg.min_follow) * level**cfg.follow_power
            off = cfg.min_follow + (1.0 - cfg.min_follow) * level ** (cfg.follow_power * cfg.offhand_power_factor)
            self._shares.append((main, off))
        self._forget()

    def frames_ready(self) -> int:
        """Frames whose share (their level with its smoothing window) is known."""
        return self.frames_paced + len(self._shares)

    def row(self, count: int) -> PacingRow:
        """The next ``count`` frames' shares, and where the joints are: what ``pace_rows``
        needs for them (a runner's ``KEYFRAMES`` phase paces many sessions at once)."""
        if self.frames_ready() < self.frames_paced + count:
            raise RuntimeError(
                f"voice pacing: frame {self.frames_paced + count - 1} before its loudness (known to {self.frames_ready() - 1})"
            )
        follow = np.array(self._shares[:count]).reshape(count, 2)
        return PacingRow(follow[:, self._offhand_column], self._average, self._joints, self._max_chord)

    def advance(self, count: int, average: Float64Array) -> None:
        """``count`` frames paced (``pace_rows`` gave ``average``)."""
        self._average = average
        self.frames_paced += count
        del self._shares[:count]

    def pace(self, rotations: Float64Array) -> Float64Array:
        """The next ``len(rotations)`` frames' rotations (n, J, 4) xyzw, paced (a copy)."""
        out = np.array(rotations, dtype=np.float64)
        if not len(out):
            return out
        row = self.row(len(out))
        [(paced, average)] = pace_rows([row], [out[:, self._joints]])
        out[:, self._joints] = paced
        self.advance(len(out), average)
        return out

    def _forget(self) -> None:
        """Drop levels and loudness no share still to come reads."""
        drop = max(0, self.frames_ready() - self.config.smoothing_frames // 2 - self._first_level)
        del self._levels[:drop]
        self._first_level += drop
        unread = self._first_level + len(self._levels) + self.config.lookahead_frames - self._first_loudness
        drop = max(0, min(len(self._loudness), unread))
        del self._loudness[:drop]
        self._first_loudness += drop


@dataclass(frozen=True)
class PacingRow:
    """One session's next frames to pace."""

    shares: Float64Array  # (frames, paced joints): the share of the way each frame goes
    average: Float64Array | None  # (paced joints, 4): where the joints are (None: at the first frame)
    joints: NDArray[np.intp]  # the paced joints' indices in a frame's rotations
    max_chord: float  # the longest step, in quaternion space


def _dot(a: Float64Array, b: Float64Array) -> Float64Array:
    # length 4: a plain loop, the same numbers for any other axes (np.sum's own reduction,
    # without its wrapper: this runs a few times a frame on a few dozen joints)
    return np.add.reduce(a * b, axis=-1)


def pace_rows(rows: list[PacingRow], targets: list[Float64Array]) -> list[tuple[Float64Array, Float64Array]]:
    """Each row's frames paced: ``targets[r]`` the model's rotations of its paced joints
    (F_r, P, 4); returns each row's paced unit quaternions (F_r, P, 4) and its new
    average. All rows in one vectorised pass, frame by frame (per-call numpy overhead,
    not arithmetic, is the cost of a frame); row-wise, so a row's numbers are those it
    gets alone. The moving average is kept unnormalised, so a step is a straight line in
    quaternion space, cut to ``max_chord``; q and -q being the same rotation, each
    target takes the sign of the one before it (the first: of where the joint is)."""
    if not rows:
        return []
    frames = max(len(t) for t in targets)
    count, joints = len(rows), targets[0].shape[1]
    target = np.zeros((count, frames, joints, 4))
    share = np.zeros((count, frames, joints))  # padding: a share of 0 leaves the average as it is
    average = np.empty((count, joints, 4))
    for r, (row, rotations) in enumerate(zip(rows, targets, strict=True)):
        if len(row.shares) != len(rotations):
            raise RuntimeError(f"voice pacing: {len(row.shares)} shares for {len(rotations)} frames")
        target[r, : len(rotations)] = rotations
        share[r, : len(rotations)] = row.shares
        average[r] = rotations[0] if row.average is None else row.average
    before = np.concatenate([average[:, None], target[:, :-1]], axis=1)
    target *= np.cumprod(np.where(_dot(target, before) < 0.0, -1.0, 1.0), axis=1)[..., None]
    limit = np.array([row.max_chord for row in rows])[:, None]
    paced = np.empty_like(target)
    for f in range(frames):
        step = share[:, f, :, None] * (target[:, f] - average)
        chord = np.sqrt(_dot(step, step) / _dot(average, average))  # against the average's length (under 1)
        over = chord > limit
        if over.any():  # a catch-up after a pause: cut the step to the limit
            step *= np.where(over, limit / np.maximum(chord, 1e-30), 1.0)[..., None]
        average = average + step
        paced[:, f] = average
    paced = quat_normalize(paced)
    return [(paced[r, : len(t)], average[r].copy()) for r, t in enumerate(targets)]
