"""``gesturestream build-corpus OUT``: the demo corpus, in the GENEA 2022 layout.

Real motion capture (Bandai Namco, ``--motion``, CC BY-NC 4.0) composed onto synthetic
speech (Piper's CC0 joe voice and eSpeak NG voices): 8 speakers, each one voice and
one motion style. Deterministic for a seed. Prints (and writes to OUT/report.json)
minutes per speaker, gesture counts by kind, the silence ratio, blend-point figures
and a word-timing check (energy inside words against the gaps between them).
Besides the GENEA files, ``OUT/<split>/gestures/<name>.tsv`` lists the lexical
gestures placed (stroke time in s, kind, trigger word, and with ``--gesture-timing
start``, the default, the word's onset in s): not every trigger word gets one.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.motion.bvh import write_bvh
from gesturestream.tools.corpus.motion import FPS

TARGET_SAMPLE_RATE_HZ = 16_000
SELF_GESTURE_PROBABILITY = 0.4
DEFAULT_MOTION_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "bandai-namco"


@dataclass(frozen=True)
class SpeakerSpec:
    speaker_id: int
    d1_style: str  # Bandai Namco dataset-1 style
    d2_style: str  # dataset-2 style
    engine: str  # "piper" or "espeak"
    voice: str = ""
    rate: float = 1.0  # piper length_scale, or espeak words per minute
    pitch: int = 50


# eSpeak NG variants f2, f3 and f5 add unseeded noise (their output differs from run to
# run, measured); the variants below give the same samples every time.
SPEAKERS = (
    SpeakerSpec(0, "normal", "normal", "piper", rate=1.0),
    SpeakerSpec(1, "active", "active", "espeak", "en-us+m3", 185, 55),
    SpeakerSpec(2, "feminine", "feminine", "espeak", "en-gb-x-rp+f4", 170, 70),
    SpeakerSpec(3, "masculinity", "masculine", "piper", rate=0.9),
    SpeakerSpec(4, "old", "elderly", "espeak", "en-gb-scotland+m2", 135, 35),
    SpeakerSpec(5, "tired", "exhausted", "piper", rate=1.25),
    SpeakerSpec(6, "childish", "youthful", "espeak", "en-us+f4", 180, 80),
    SpeakerSpec(7, "proud", "masculine", "espeak", "en-us-nyc+m5", 160, 45),
)


BEAT_GAP_S = 2.5  # the bundled model's corpus: a beat at most every 2.5 s


def _speaker_voice(spec: SpeakerSpec) -> Any:
    from gesturestream.tools.corpus.speech import EspeakSpeaker, PiperSpeaker

    if spec.engine == "piper":
        return PiperSpeaker(length_scale=spec.rate)
    return EspeakSpeaker(spec.voice, int(spec.rate), spec.pitch)


def _resample(audio: np.ndarray, rate: int) -> np.ndarray:
    from gesturestream.models.speech.audio_features import import_librosa

    librosa = import_librosa("core.audio")
    if rate == TARGET_SAMPLE_RATE_HZ:
        return audio
    return librosa.resample(audio, orig_sr=rate, target_sr=TARGET_SAMPLE_RATE_HZ, res_type="soxr_hq").astype(np.float32)


@dataclass
class _Speech:
    """A take's speech as it is spoken, utterance by utterance: audio pieces, words,
    gesture events and the gaps between words (for the timing check)."""

    job: dict[str, Any]
    pieces: list[np.ndarray]
    cursor_s: float
    words: list[tuple[float, float, str]] = field(default_factory=list)
    events: list[Any] = field(default_factory=list)  # tools/corpus/motion.GestureEvent
    gaps: list[tuple[float, float]] = field(default_factory=list)
    speech_s: float = 0.0
    last_event_s: float = -10.0

    def add(self, utterance: Any, sentence: str, rng: np.random.Generator) -> None:
        """One utterance, its lexical (and, for ``--beats stressed``, beat) gestures, and
        the pause after it."""
        from gesturestream.tools.corpus.motion import GestureEvent

        audio = _resample(utterance.audio, utterance.sample_rate_hz)
        self.pieces.append(audio)
        cursor_s = self.cursor_s
        stressed = [cursor_s + s for s in utterance.stressed_s]
        lexical = self._lexical_events(utterance, rng)
        if sentence.rstrip().endswith("?") and stressed and stressed[-1] - self.last_event_s > 2.0:
            # A question: a raised hand on its last stressed syllable.
            self.events.append(GestureEvent("self", round(stressed[-1] * FPS)))
            self.last_event_s, lexical = stressed[-1], True
        if self.job["beats"] == "stressed":
            self._stressed_beats(stressed, lexical, cursor_s + utterance.words[0][0])
        self.speech_s += audio.size / TARGET_SAMPLE_RATE_HZ
        self.cursor_s += audio.size / TARGET_SAMPLE_RATE_HZ
        pause_s = rng.uniform(3.0, 5.0) if rng.random() < 0.15 else rng.uniform(0.3, 1.6)
        self.pieces.append(np.zeros(int(pause_s * TARGET_SAMPLE_RATE_HZ), np.float32))
        self.cursor_s += pause_s

    def _lexical_events(self, utterance: Any, rng: np.random.Generator) -> bool:
        """The utterance's words, and a gesture on each trigger word far enough from the
        one before; True if one was placed."""
        from gesturestream.models.dataset.gesture_words import TRIGGERS
        from gesturestream.tools.corpus.motion import GestureEvent

        cursor_s, lexical = self.cursor_s, False
        for index, (start, end, word) in enumerate(utterance.words):
            self.words.append((cursor_s + start, cursor_s + end, word))
            if index + 1 < len(utterance.words) and utterance.words[index + 1][0] - end > 0.05:
                self.gaps.append((cursor_s + end, cursor_s + utterance.words[index + 1][0]))
            kind = TRIGGERS.get(word.lower())
            if kind == "self" and rng.random() > SELF_GESTURE_PROBABILITY:
                kind = None  # "I" and "me" are everywhere; a raised hand on each would dominate
            if kind and cursor_s + start - self.last_event_s > 2.0:
                onset_s = cursor_s + start
                frame = round((onset_s + 0.05) * FPS)
                # "start": the gesture begins with its word; "stroke": its stroke lands on it.
                begins = self.job["gesture_timing"] == "start"
                self.events.append(
                    GestureEvent(
                        kind, frame, word.lower(), begin_frame=frame if begins else None, cue_s=onset_s if begins else None
                    )
                )
                self.last_event_s, lexical = onset_s, True
        return lexical

    def _stressed_beats(self, stressed: list[float], lexical: bool, first_word_s: float) -> None:
        """``--beats stressed``: a beat at an utterance's onset without a lexical gesture,
        and on stressed syllables at least ``beat_gap_s`` after the gesture before."""
        from gesturestream.tools.corpus.motion import GestureEvent

        if not lexical and self.cursor_s - self.last_event_s > 1.5:
            onset = stressed[0] if stressed else first_word_s
            self.events.append(GestureEvent("beat", round(onset * FPS)))
            self.last_event_s = onset
        for moment in stressed:
            if moment - self.last_event_s > self.job["beat_gap_s"]:
                self.events.append(GestureEvent("beat", round(moment * FPS)))
                self.last_event_s = moment


def _build_take(job: dict[str, Any]) -> dict[str, Any]:
    """One take: speech, words, events, motion; written to its split's folders."""
    from gesturestream.tools.corpus.motion import Composer, load_style, measure_blends

    spec: SpeakerSpec = job["spec"]
    rng = np.random.default_rng(job["seed"])
    voice = _speaker_voice(spec)
    library = load_style(Path(job["motion_dir"]), spec.d1_style, spec.d2_style)
    lead_in = np.zeros(int(rng.uniform(0.6, 1.5) * TARGET_SAMPLE_RATE_HZ), np.float32)
    speech = _Speech(job, [lead_in], lead_in.size / TARGET_SAMPLE_RATE_HZ)
    for sentence in job["sentences"]:
        if speech.cursor_s >= job["seconds"]:
            break
        if (utterance := voice.say(sentence)) is not None:
            speech.add(utterance, sentence, rng)
    audio = np.concatenate(speech.pieces)
    frames = math.floor(audio.size / TARGET_SAMPLE_RATE_HZ * FPS)
    audio = audio[: round(frames / FPS * TARGET_SAMPLE_RATE_HZ)]
    composer = Composer(library, rng)
    translations, rotations, report = composer.compose(frames, speech.events)
    # The blend check is about the cross-fades: measured before the voice layer, whose
    # own smoothness tests/tools/test_prosody_beats.py checks against the capture's.
    measure_blends(library.skeleton, translations, rotations, report, composer.root)
    if job["beats"] == "prosody":
        rotations = _prosody_beats(library, audio, rotations, report.fades, FPS)
    elif job["beats"] == "gestures":
        translations, rotations = _gesture_layer(library, audio, translations, rotations, report.fades, spec.speaker_id, rng)
    _write_take(job, audio, speech.words, frames, report, library.skeleton, translations, rotations, composer.root)
    return {
        "name": job["name"],
        "split": job["split"],
        "speaker": spec.speaker_id,
        "seconds": frames / FPS,
        "speech_s": speech.speech_s,
        "gestures": report.gestures,
        "max_blend_step_cm": report.max_blend_step_cm,
        "capture_step_max_cm": report.capture_step_max_cm,
        "max_blend_jerk_cm": report.max_blend_jerk_cm,
        "capture_jerk_max_cm": report.capture_jerk_max_cm,
        "foot_slide_cm_s": report.foot_slide_cm_s,
        "capture_foot_slide_cm_s": report.capture_foot_slide_cm_s,
        "timing_db": _word_timing_check(audio, speech.words, speech.gaps),
    }


def _write_take(
    job: dict[str, Any],
    audio: np.ndarray,
    words: list[tuple[float, float, str]],
    frames: int,
    report: Any,
    skeleton: Any,
    translations: np.ndarray,
    rotations: np.ndarray,
    root: int,
) -> None:
    """The take's WAV, word TSV, placed-gesture TSV and BVH, in its split's folders."""
    from gesturestream.tools.client.run import write_wav_pcm16
    from gesturestream.tools.corpus.motion import to_bvh

    directory = Path(job["out"]) / job["split"]
    name = job["name"]
    write_wav_pcm16(directory / "wav" / f"{name}.wav", audio, TARGET_SAMPLE_RATE_HZ)
    (directory / "tsv" / f"{name}.tsv").write_text("".join(f"{s:.3f}\t{e:.3f}\t{w}\n" for s, e, w in words if e <= frames / FPS))
    # The lexical gestures that were placed (a trigger word does not always get one):
    # what the evaluation's trigger-word check scores against.
    # With gestures that begin at their word, the stroke can land after later words: a
    # fourth column gives the trigger word's onset.
    placed_lexical = [e for e in report.placed if e.cue]
    (directory / "gestures" / f"{name}.tsv").write_text(
        "".join(
            f"{e.stroke_frame / FPS:.3f}\t{e.kind}\t{e.cue}" + (f"\t{e.cue_s:.3f}\n" if e.cue_s is not None else "\n")
            for e in placed_lexical
        )
    )
    write_bvh(directory / "bvh" / f"{name}.bvh", to_bvh(skeleton, translations, rotations, root))


def _prosody_beats(library: Any, audio: np.ndarray, rotations: np.ndarray, fades: list[Any], fps: float) -> np.ndarray:
    """The arms follow the take's own voice (tools/corpus/prosody.py)."""
    from gesturestream.tools.corpus import prosody

    raise_takes = {
        side: (segment.translations, segment.rotations, segment.stroke)
        for side, content in (("R", "raise-up-right-hand"), ("L", "raise-up-left-hand"))
        for segment in library.gestures.get(content, [])[:1]
    }
    poses = prosody.gesture_space_pose(library.skeleton, raise_takes)
    loudness = prosody.frame_loudness(audio, TARGET_SAMPLE_RATE_HZ, len(rotations), fps)
    weight = prosody.layer_weight(loudness, [(start, stop) for start, _, _, stop in fades], fps)
    return prosody.apply_layer(rotations, poses, weight)


def _gesture_layer(
    library: Any, audio: np.ndarray, translations: np.ndarray, rotations: np.ndarray, fades: list[Any], speaker: int, rng: Any
) -> tuple[np.ndarray, np.ndarray]:
    """Gestures with a vocabulary, two hands and a living trunk (tools/corpus/gestures.py)."""
    from gesturestream.tools.corpus import gestures, prosody

    loudness = prosody.frame_loudness(audio, TARGET_SAMPLE_RATE_HZ, len(rotations), FPS)
    windows = [(start, stop) for start, _, _, stop in fades]
    habits = gestures.speaker_habits(speaker)
    return gestures.apply_gestures(library.skeleton, translations, rotations, loudness, habits, windows, FPS, rng)


def _word_timing_check(audio: np.ndarray, words: list[tuple[float, float, str]], gaps: list[tuple[float, float]]) -> float | None:
    """Mean energy inside words over mean energy in the gaps between words, in dB:
    accurate timings put the gaps in the pauses (a large positive number)."""

    def energy(spans: list[tuple[float, float]]) -> float:
        values = [audio[int(a * TARGET_SAMPLE_RATE_HZ) : int(b * TARGET_SAMPLE_RATE_HZ)] for a, b in spans]
        values = [v for v in values if v.size]
        return float(np.mean(np.concatenate(values) ** 2)) if values else 0.0

    if not gaps:
        return None
    inside = energy([(s, e) for s, e, _ in words])
    between = energy([(a + 0.01, b - 0.01) for a, b in gaps if b - a > 0.03])
    return round(10 * math.log10(max(inside, 1e-12) / max(between, 1e-12)), 1) if between else None


GESTURE_TIMINGS = ("stroke", "start")
BEAT_STYLES = ("gestures", "prosody", "stressed")


def build_corpus(
    out: Path,
    motion_dir: Path,
    minutes: float,
    seed: int = 0,
    take_seconds: float = 75.0,
    workers: int = 2,
    gesture_timing: str = "start",
    beat_gap_s: float = BEAT_GAP_S,
    beats: str = "gestures",
) -> dict[str, Any]:
    """``gesture_timing``: where a lexical gesture sits against its trigger word:
    ``start`` (it begins 0.05 s after the word's onset: what a model that sees only its
    look-ahead ahead can learn to follow; the corpus the bundled model was trained on)
    or ``stroke`` (its stroke 0.05 s after the onset, the preparation before it).
    ``beats``: ``gestures`` (the default and the bundled model's corpus: a vocabulary of
    gestures in gesture space, one hand or both, strokes on loud syllables, head and
    trunk alive, speakers with habits: tools/corpus/gestures.py), ``prosody`` (the
    previous model's corpus: both arms lift toward one pose and beat on loud syllables,
    tools/corpus/prosody.py) or ``stressed`` (an older model's corpus: a beat gesture on
    a stressed syllable at least ``beat_gap_s`` after the gesture before it)."""
    if gesture_timing not in GESTURE_TIMINGS:
        raise ValueError(f"gesture_timing must be one of {GESTURE_TIMINGS}")
    if beats not in BEAT_STYLES:
        raise ValueError(f"beats must be one of {BEAT_STYLES}")
    from tqdm import tqdm

    out = Path(out)
    style = {"gesture_timing": gesture_timing, "beat_gap_s": beat_gap_s, "beats": beats}
    jobs = _take_jobs(out, motion_dir, minutes, seed, take_seconds, style)
    for split in ("trn", "val"):
        for sub in ("wav", "tsv", "bvh", "gestures"):
            (out / split / sub).mkdir(parents=True, exist_ok=True)
    results = []
    context = multiprocessing.get_context("spawn")
    # One fresh process per take: eSpeak NG carries state from one utterance to the next
    # inside a process, so a take is reproducible only when it starts from a fresh one.
    with context.Pool(workers, maxtasksperchild=1) as pool_workers:
        for result in tqdm(
            pool_workers.imap(_build_take, jobs, chunksize=1), total=len(jobs), desc="building takes", unit="take"
        ):
            results.append(result)
    results.sort(key=lambda r: r["name"])
    for split in ("trn", "val"):
        rows = ["name,fingers,speaker_id"]
        rows += [f"{r['name']},fingers_excl,{r['speaker']}" for r in results if r["split"] == split]
        (out / split / f"{split}_metadata.csv").write_text("\n".join(rows) + "\n")
    report = _report(results)
    (out / "report.json").write_text(json.dumps({"report": report, "takes": results}, indent=2))
    return report


def _take_jobs(
    out: Path, motion_dir: Path, minutes: float, seed: int, take_seconds: float, style: dict[str, Any]
) -> list[dict[str, Any]]:
    """One job per take (speakers in turn, every tenth take held out for validation), each
    with its own seed and the next sentences of the seeded pool; ``style``: the corpus's
    gesture timing, beat gap and beat style, the same for every take."""
    from gesturestream.tools.corpus.sentences import sentence_pool

    pool = sentence_pool(seed)
    take_count = max(len(SPEAKERS), math.ceil(minutes * 60 / take_seconds))
    rng = random.Random(seed)
    jobs: list[dict[str, Any]] = []
    cursor = 0
    for index in range(take_count):
        spec = SPEAKERS[index % len(SPEAKERS)]
        split = "val" if index % 10 == 9 or (take_count <= 10 and index == take_count - 1) else "trn"
        needed = max(4, int(take_seconds / 2.0) + 4)
        sentences = [pool[(cursor + k) % len(pool)] for k in range(needed)]
        cursor += needed
        jobs.append(
            {
                "spec": spec,
                "seed": rng.randrange(2**31),
                "name": f"{split}_demo_{index:03d}",
                "split": split,
                "seconds": take_seconds,
                "sentences": sentences,
                "motion_dir": str(motion_dir),
                "out": str(out),
                **style,
            }
        )
    return jobs


def _report(results: list[dict[str, Any]]) -> dict[str, Any]:
    minutes = {str(s.speaker_id): 0.0 for s in SPEAKERS}
    gestures: dict[str, int] = {}
    for r in results:
        minutes[str(r["speaker"])] += r["seconds"] / 60
        for kind, count in r["gestures"].items():
            gestures[kind] = gestures.get(kind, 0) + count
    total_s = sum(r["seconds"] for r in results)
    timing = [r["timing_db"] for r in results if r["timing_db"] is not None]
    return {
        "takes": len(results),
        "total_minutes": round(total_s / 60, 2),
        "minutes_per_speaker": {k: round(v, 2) for k, v in minutes.items()},
        "speaker_styles": {str(s.speaker_id): f"{s.d1_style}/{s.d2_style} ({s.engine} {s.voice})".strip() for s in SPEAKERS},
        "gesture_counts": dict(sorted(gestures.items())),
        "speech_minutes": round(sum(r["speech_s"] for r in results) / 60, 2),
        "silence_ratio": round(1 - sum(r["speech_s"] for r in results) / max(total_s, 1e-9), 3),
        "blend_max_step_cm": round(max(r["max_blend_step_cm"] for r in results), 2),
        "capture_step_max_cm": round(max(r["capture_step_max_cm"] for r in results), 2),
        "blend_max_velocity_change_cm": round(max(r["max_blend_jerk_cm"] for r in results), 2),
        "capture_velocity_change_max_cm": round(max(r["capture_jerk_max_cm"] for r in results), 2),
        "foot_slide_at_blends_cm_s_median": round(float(np.median([r["foot_slide_cm_s"] for r in results])), 2),
        "foot_slide_elsewhere_cm_s_median": round(float(np.median([r["capture_foot_slide_cm_s"] for r in results])), 2),
        "word_timing_energy_words_over_gaps_db_median": round(float(np.median(timing)), 1) if timing else None,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("output", type=Path, help="corpus root to write (trn/, val/)")
    parser.add_argument(
        "--motion", type=Path, default=DEFAULT_MOTION_DIR, help="Bandai Namco BVH folder (dataset-1/, dataset-2/)"
    )
    parser.add_argument(
        "--minutes",
        type=float,
        default=215.0,
        help="total length; about 58%% is speech, so the default holds over 2 hours of speech",
    )
    parser.add_argument("--tiny", action="store_true", help="a few seconds per speaker, for tests")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--gesture-timing",
        choices=GESTURE_TIMINGS,
        default="start",
        help="lexical gestures: beginning with the trigger word (default) or their stroke on it",
    )
    parser.add_argument(
        "--beat-gap-s",
        type=float,
        default=BEAT_GAP_S,
        help="--beats stressed: least time from one gesture to a beat on a stressed syllable",
    )
    parser.add_argument(
        "--beats",
        choices=BEAT_STYLES,
        default="gestures",
        help="gestures (default): a gesture vocabulary, one hand or both, strokes on loud syllables, a living "
        "head and trunk, speakers with habits (the bundled model's corpus); prosody: both arms lift toward one "
        "pose and beat on loud syllables (the prosody-2026-12-15 model's corpus); stressed: beat gestures on "
        "stressed syllables every --beat-gap-s",
    )


def run(args: argparse.Namespace) -> int:
    if args.tiny:
        minutes, take_seconds = len(SPEAKERS) * 8 / 60, 8.0
    else:
        minutes, take_seconds = args.minutes, 75.0
    report = build_corpus(
        args.output, args.motion, minutes, args.seed, take_seconds, args.workers, args.gesture_timing, args.beat_gap_s, args.beats
    )
    print(json.dumps(report, indent=2))
    return 0
