"""Does the motion follow the voice? The real-speech check of ``gesturestream evaluate``.

Measure (per clip, 30 fps, forward kinematics of the served skeleton):

- hand speed: the mean over both hand joints of |dx/dt|, cm/s;
- audio RMS per motion frame: a window of two hops (hop = rate / fps), centred;
- speech frames: RMS above 10 % of its 95th percentile; silence frames: runs of at
  least 0.5 s below it, trimmed 0.2 s at both ends;
- hand speed in speech and in silence and their ratio; the Pearson correlation of
  hand speed with RMS at the best lag within +-0.5 s; the same two with the audio rolled
  by 20 s (the control: motion that does not follow the voice scores alike); jerk, the
  mean |d3x/dt3| of the hands (cm/s^3).

On real motion capture with its own audio (ZeroEGGS take 067) this gives ratio 0.40,
correlation 0.54; with the audio shifted by 20 s, 1.15 and 0.03 (issue 12's figures).

``real_speech_check`` runs the exported model through the streaming pipeline on a
folder of audio files (WAV or anything librosa reads; word timings from ``<stem>.tsv``
beside a file, when there), with and without words, averaged over speakers and seeds.
numpy only (no torch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

Array = NDArray[np.float64]
HAND_JOINT_PAIRS = (("Hand_L", "Hand_R"), ("b_l_wrist", "b_r_wrist"))
SPEECH_THRESHOLD = 0.10  # of the RMS's 95th percentile
MIN_SILENCE_S = 0.5
SILENCE_TRIM_S = 0.2
MAX_LAG_S = 0.5
CONTROL_SHIFT_S = 20.0
AUDIO_SUFFIXES = (".wav", ".ogg", ".flac", ".mp3")


@dataclass(frozen=True)
class Coupling:
    speech_hand_speed_cm_s: float
    silence_hand_speed_cm_s: float
    silence_to_speech_ratio: float
    correlation: float  # at the best lag
    best_lag_s: float
    control_ratio: float  # audio rolled by CONTROL_SHIFT_S
    control_correlation: float
    hand_jerk_cm_s3: float
    speech_s: float
    silence_s: float


def hand_joints(names: tuple[str, ...] | list[str]) -> list[int]:
    for left, right in HAND_JOINT_PAIRS:
        if left in names and right in names:
            return [list(names).index(left), list(names).index(right)]
    raise ValueError(f"no hand joints among {list(names)[:10]}...: expected one of {HAND_JOINT_PAIRS}")


def hand_speed(positions: Array, fps: float, hands: list[int]) -> Array:
    """(F,) mean over the hands of |dx/dt| (cm/s), frame f from f-1 to f (frame 0: frame 1's)."""
    velocity = np.linalg.norm(np.diff(positions[:, hands], axis=0), axis=-1).mean(axis=1) * fps
    return np.concatenate([velocity[:1], velocity]) if len(velocity) else np.zeros(len(positions))


def hand_jerk(positions: Array, fps: float, hands: list[int]) -> float:
    if len(positions) < 4:
        return 0.0
    third = np.diff(positions[:, hands], n=3, axis=0) * fps**3
    return float(np.linalg.norm(third, axis=-1).mean())


def frame_rms(samples: NDArray[np.floating], rate: int, frames: int, fps: float) -> Array:
    """RMS of a two-hop window centred on each motion frame's centre."""
    hop = rate / fps
    audio = np.asarray(samples, dtype=np.float64)
    rms = np.zeros(frames)
    for f in range(frames):
        centre = (f + 0.5) * hop
        lo, hi = max(0, round(centre - hop)), min(len(audio), round(centre + hop))
        if hi > lo:
            rms[f] = math.sqrt(float(np.mean(audio[lo:hi] ** 2)))
    return rms


def speech_and_silence(rms: Array, fps: float) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    speech = rms > SPEECH_THRESHOLD * np.percentile(rms, 95)
    silence = np.zeros_like(speech)
    run_start = None
    trim = round(SILENCE_TRIM_S * fps)
    for f, is_speech in enumerate([*speech.tolist(), True]):
        if not is_speech and run_start is None:
            run_start = f
        elif is_speech and run_start is not None:
            if f - run_start >= MIN_SILENCE_S * fps and f - trim > run_start + trim:
                silence[run_start + trim : f - trim] = True
            run_start = None
    return speech, silence


def _ratio(speed: Array, speech: NDArray[np.bool_], silence: NDArray[np.bool_]) -> tuple[float, float, float]:
    in_speech = float(speed[speech].mean()) if speech.any() else float("nan")
    in_silence = float(speed[silence].mean()) if silence.any() else float("nan")
    return in_speech, in_silence, in_silence / in_speech if in_speech > 0 else float("nan")


def _best_correlation(speed: Array, rms: Array, fps: float) -> tuple[float, float]:
    """Pearson r of speed(t + lag) with rms(t), the best over |lag| <= MAX_LAG_S."""
    best, best_lag = -math.inf, 0.0
    max_lag = round(MAX_LAG_S * fps)
    for lag in range(-max_lag, max_lag + 1):
        if lag >= 0:
            a, b = speed[lag:], rms[: len(rms) - lag]
        else:
            a, b = speed[: len(speed) + lag], rms[-lag:]
        if len(a) < 3 or a.std() == 0 or b.std() == 0:
            continue
        r = float(np.corrcoef(a, b)[0, 1])
        if r > best:
            best, best_lag = r, lag / fps
    return (best if best > -math.inf else float("nan")), best_lag


def coupling(positions: Array, samples: NDArray[np.floating], rate: int, fps: float, hands: list[int]) -> Coupling:
    """The measure for one clip: motion ``positions`` (F, J, 3) in cm against its audio."""
    speed = hand_speed(positions, fps, hands)
    rms = frame_rms(samples, rate, len(positions), fps)
    speech, silence = speech_and_silence(rms, fps)
    in_speech, in_silence, ratio = _ratio(speed, speech, silence)
    correlation, lag = _best_correlation(speed, rms, fps)
    shift = round(CONTROL_SHIFT_S * fps) % max(1, len(rms))
    rolled = np.roll(rms, shift)
    rolled_speech, rolled_silence = speech_and_silence(rolled, fps)
    control_ratio = _ratio(speed, rolled_speech, rolled_silence)[2]
    control_correlation, _ = _best_correlation(speed, rolled, fps)
    return Coupling(
        speech_hand_speed_cm_s=in_speech,
        silence_hand_speed_cm_s=in_silence,
        silence_to_speech_ratio=ratio,
        correlation=correlation,
        best_lag_s=lag,
        control_ratio=control_ratio,
        control_correlation=control_correlation,
        hand_jerk_cm_s3=hand_jerk(positions, fps, hands),
        speech_s=float(speech.sum() / fps),
        silence_s=float(silence.sum() / fps),
    )


def mean_coupling(rows: list[Coupling]) -> dict[str, float]:
    """Field-wise mean (NaN-free rows only per field), rounded for reports."""
    out: dict[str, float] = {}
    for name in Coupling.__dataclass_fields__:
        values = np.array([getattr(row, name) for row in rows], dtype=np.float64)
        values = values[np.isfinite(values)]
        out[name] = round(float(values.mean()), 4) if values.size else float("nan")
    return out


# ------------------------------------------------------------------ the check on a folder


def load_audio(path: Path, rate: int = 16_000) -> NDArray[np.float32]:
    from gesturestream.models.dataset.genea import read_audio

    return read_audio(path, rate)


def join_with_noise_floor(clips: list[NDArray[np.float32]], rate: int, seed: int = 0) -> tuple[NDArray[np.float32], list[float]]:
    """Clips joined by 1.5-2.5 s of their own noise floor (each clip's quietest 50 ms
    windows, tiled), not digital zeros: read speech has few pauses of its own. Also
    each clip's start in the result (s), to move its word timings with it."""
    rng = np.random.default_rng(seed)
    window = int(0.05 * rate)
    parts: list[NDArray[np.float32]] = []
    starts: list[float] = []
    for clip in clips:
        windows = clip[: len(clip) // window * window].reshape(-1, window)
        loudness = np.sqrt((windows.astype(np.float64) ** 2).mean(axis=1))
        quiet = windows[np.argsort(loudness)[: max(1, len(windows) // 20)]]
        gap = int(rng.uniform(1.5, 2.5) * rate)
        floor = np.concatenate([quiet[i % len(quiet)] for i in range(gap // window + 1)])[:gap]
        parts.append(floor.astype(np.float32))
        starts.append(sum(len(p) for p in parts) / rate)
        parts.append(clip)
    parts.append(parts[0])
    return np.concatenate(parts), starts


def read_words_beside(path: Path) -> list[Any] | None:
    from gesturestream.models.dataset.genea import read_words

    tsv = path.with_suffix(".tsv")
    return list(read_words(tsv)) if tsv.exists() else None


def real_speech_check(
    model: Any,
    word_vectors: Any,
    folder: Path,
    speakers: range = range(8),
    seeds: range = range(3),
    join: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """The measure for every clip of ``folder`` (or for all of them joined by their noise
    floor, ``join``), audio only and, where a ``<stem>.tsv`` is beside it, with words;
    each averaged over ``speakers`` x ``seeds``."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in AUDIO_SUFFIXES)
    if not files:
        raise ValueError(f"no audio files ({', '.join(AUDIO_SUFFIXES)}) in {folder}")
    rate = model.audio_config.sample_rate_hz
    clips = [(p.stem, load_audio(p, rate), read_words_beside(p)) for p in files]
    if join:
        clips = [_joined_clip(clips, rate)]
    report: dict[str, Any] = {
        "folder": str(folder),
        "files": [p.name for p in files],
        "joined": join,
        "speakers": list(speakers),
        "seeds": list(seeds),
        "clips": {},
    }
    runs = sum(len(speakers) * len(seeds) * (2 if words else 1) for _, _, words in clips)
    bar = tqdm(total=runs, desc="real speech", unit="run", disable=not progress)
    for name, samples, words in clips:
        entry: dict[str, Any] = {"seconds": round(len(samples) / rate, 2)}
        for label, timed in (("audio_only", ()), ("with_words", words)):
            if timed is not None:
                entry[label] = _clip_figures(model, word_vectors, samples, rate, timed, speakers, seeds, bar)
        report["clips"][name] = entry
    bar.close()
    for label in ("audio_only", "with_words"):
        means: list[dict[str, float]] = [entry[label] for entry in report["clips"].values() if label in entry]
        if means:
            report[label] = {k: round(float(np.nanmean([m[k] for m in means])), 4) for k in means[0]}
    return report


def _joined_clip(
    clips: list[tuple[str, NDArray[np.float32], list[Any] | None]], rate: int
) -> tuple[str, NDArray[np.float32], list[Any] | None]:
    """Every clip one after another, joined by their noise floor; their words moved with
    them where every clip has words."""
    joined, starts = join_with_noise_floor([c for _, c, _ in clips], rate)
    words = None
    if all(w is not None for _, _, w in clips):
        words = [
            replace(w, start_s=w.start_s + t, end_s=w.end_s + t)
            for (_, _, clip_words), t in zip(clips, starts, strict=True)
            for w in clip_words or ()
        ]
    return "joined", joined, words


def _clip_figures(
    model: Any, word_vectors: Any, samples: NDArray[np.float32], rate: int, timed: Any, speakers: range, seeds: range, bar: Any
) -> dict[str, float]:
    """One clip's coupling, body and people figures, each averaged over speakers x seeds."""
    from gesturestream.models.motion.skeleton import forward_kinematics
    from gesturestream.models.speech.pipeline import generate_offline
    from gesturestream.training.body_stats import body_stats, hand_heights, mean_stats

    skeleton = model.layout.skeleton
    hands = hand_joints(skeleton.names)
    rows, bodies, heights = [], [], {}
    for speaker in speakers:
        for seed in seeds:
            frames = generate_offline(model, word_vectors, samples, rate, timed, speaker=speaker, seed=seed)
            translations = np.stack([f.translations for f in frames])
            rotations = np.stack([f.rotations for f in frames])
            positions, _ = forward_kinematics(skeleton.parents, translations, rotations)
            rows.append(coupling(positions, samples, rate, model.fps, hands))
            speech, _ = speech_and_silence(frame_rms(samples, rate, len(frames), model.fps), model.fps)
            bodies.append(body_stats(skeleton, translations, rotations, model.fps, speech))
            heights[speaker, seed] = hand_heights(skeleton, translations, rotations)
            bar.update()
    return {**mean_coupling(rows), **mean_stats(bodies), **people_correlations(heights)}


def people_correlations(heights: dict[tuple[int, int], Array]) -> dict[str, float]:
    """Hand-height r between runs on the same audio: different speakers (same seed) and
    different seeds (same speaker), each the mean over pairs; nan where there is no pair."""
    from itertools import combinations

    from gesturestream.training.body_stats import pair_correlation

    speaker_pairs = [pair_correlation(heights[a], heights[b]) for a, b in combinations(heights, 2) if a[1] == b[1]]
    seed_pairs = [pair_correlation(heights[a], heights[b]) for a, b in combinations(heights, 2) if a[0] == b[0]]
    return {
        "speakers_hand_height_r": round(float(np.nanmean(speaker_pairs)), 4) if speaker_pairs else float("nan"),
        "seeds_hand_height_r": round(float(np.nanmean(seed_pairs)), 4) if seed_pairs else float("nan"),
    }


def real_speech_table(report: dict[str, Any]) -> str:
    """The check's figures as a markdown table (one row per clip and input)."""
    columns = [
        ("speech cm/s", "speech_hand_speed_cm_s"),
        ("silence cm/s", "silence_hand_speed_cm_s"),
        ("silence/speech", "silence_to_speech_ratio"),
        ("r (lag s)", "correlation"),
        ("control ratio", "control_ratio"),
        ("control r", "control_correlation"),
        ("jerk cm/s^3", "hand_jerk_cm_s3"),
    ]
    lines = ["| clip | input | " + " | ".join(c for c, _ in columns) + " |", "|---|---|" + "---|" * len(columns)]
    for name, entry in report["clips"].items():
        for label in ("audio_only", "with_words"):
            if label not in entry:
                continue
            row = entry[label]
            cells = []
            for _title, key in columns:
                value = row[key]
                cells.append(f"{value:.2f} ({row['best_lag_s']:+.2f})" if key == "correlation" else f"{value:.2f}")
            lines.append(f"| {name} | {label.replace('_', ' ')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
