"""How well the face follows the voice, measured against phones the recogniser aligns.

Reference phones come from PocketSphinx's forced alignment of a transcript (two passes:
words, then ``set_alignment()`` for phones and their durations, 10 ms frames). Where a
real recording has no transcript, the transcript is PocketSphinx's own recognition of
it (its words are noisy: a misrecognised word gives wrong phones, which can only lower
the scores). Curves are the face's ARKit values at 30 fps (models/face/model.py).

Figures (aperture = max(0, JawOpen - MouthClose)):
- ``jaw_loudness_r``: Pearson r of JawOpen and loudness (log RMS), best lag within +-0.2 s;
- ``vowel_aperture``: median aperture over vowel frames;
- ``pbm_closure``: share of p/b/m phones (>= 40 ms) whose smallest aperture over the
  phone +-1 frame is <= 0.3 x the vowel median;
- ``rounding_ratio``: mean (MouthFunnel + MouthPucker) on UW/OW/W/OY/AW/UH over the same
  on IY/IH/EY/EH/AE;
- ``silence_closed``: share of silence frames (runs >= 0.5 s below 10 % of the loudness
  p95, 0.2 s trimmed at each end) with aperture < 0.1;
- ``blinks_per_minute``: EyeBlinkLeft rising through 0.5;
- ``vowel_closed`` (no bar: the price of the closures): share of vowel frames whose
  aperture is as small as a p/b/m closure's (<= 0.3 x the vowel median): lips that
  meet where they should not, or the alignment's vowel edges next to a p/b/m.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import CURVE_INDEX

Array = NDArray[np.float64]
FPS = 30.0
VOWELS = {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH", "UW"}
ROUNDED = {"UW", "OW", "W", "OY", "AW", "UH"}
SPREAD = {"IY", "IH", "EY", "EH", "AE"}
BILABIAL = {"P", "B", "M"}
CLOSED_OF_VOWEL = 0.3  # an aperture at most this share of the vowels' median counts as lips closed


def align_phones(samples: NDArray[np.floating], words: list[str], rate: int = 16000) -> list[tuple[str, float, float]]:
    """``(ARPAbet phone, start_s, end_s)`` of ``words`` spoken in ``samples`` (16 kHz
    mono), by forced alignment; words not in the dictionary are left out."""
    from pocketsphinx import Decoder

    decoder = Decoder(samprate=rate, loglevel="FATAL")
    known = [word.lower() for word in words if decoder.lookup_word(word.lower())]
    if not known:
        return []
    pcm = (np.clip(samples, -1, 1) * 32767).astype("<i2").tobytes()
    decoder.set_align_text(" ".join(known))
    for second_pass in (False, True):
        if second_pass:
            decoder.set_alignment()
        decoder.start_utt()
        decoder.process_raw(pcm, full_utt=True)
        decoder.end_utt()
    phones = []
    for word in decoder.get_alignment():
        for phone in word:
            phones.append((phone.name, phone.start / 100.0, (phone.start + phone.duration) / 100.0))
    return phones


def frame_loudness(samples: NDArray[np.floating], rate: int, frames: int) -> Array:
    """Log RMS per 30 fps frame (the frame's own samples)."""
    hop = rate / FPS
    out = np.full(frames, np.log(1e-6))
    for frame in range(frames):
        chunk = np.asarray(samples[int(frame * hop) : int((frame + 1) * hop)], np.float64)
        if chunk.size:
            out[frame] = np.log(max(float(np.sqrt(np.mean(chunk**2))), 1e-6))
    return out


def face_figures(
    curves: Array, samples: NDArray[np.floating], rate: int, phones: list[tuple[str, float, float]]
) -> dict[str, Any]:
    frames = len(curves)
    jaw = curves[:, CURVE_INDEX["JawOpen"]]
    aperture = np.maximum(0.0, jaw - curves[:, CURVE_INDEX["MouthClose"]])
    rounding = curves[:, CURVE_INDEX["MouthFunnel"]] + curves[:, CURVE_INDEX["MouthPucker"]]
    loudness = frame_loudness(samples, rate, frames)
    figures: dict[str, Any] = {"frames": frames, "jaw_loudness_r": _best_lag_r(jaw, loudness, int(0.2 * FPS))}

    def frames_of(start_s: float, end_s: float) -> range:
        return range(max(0, int(np.floor(start_s * FPS))), min(frames, int(np.ceil(end_s * FPS))))

    vowel_frames = sorted({f for name, start, end in phones if name in VOWELS for f in frames_of(start, end)})
    vowel_median = float(np.median(aperture[vowel_frames])) if vowel_frames else float("nan")
    figures["vowel_aperture"] = vowel_median
    closed = CLOSED_OF_VOWEL * vowel_median
    figures["vowel_closed"] = float((aperture[vowel_frames] <= closed).mean()) if vowel_frames else float("nan")
    closures = []
    for name, start, end in phones:
        if name in BILABIAL and end - start >= 0.04:
            span = frames_of(start - 1 / FPS, end + 1 / FPS)
            if len(span):
                closures.append(float(aperture[list(span)].min()) <= closed)
    figures["pbm_phones"] = len(closures)
    figures["pbm_closure"] = float(np.mean(closures)) if closures else float("nan")
    rounded = [f for name, start, end in phones if name in ROUNDED for f in frames_of(start, end)]
    spread = [f for name, start, end in phones if name in SPREAD for f in frames_of(start, end)]
    figures["rounding_ratio"] = (
        float(rounding[rounded].mean() / max(rounding[spread].mean(), 1e-6)) if rounded and spread else float("nan")
    )
    silent = _silence_frames(loudness)
    figures["silence_frames"] = int(silent.sum())
    figures["silence_closed"] = float((aperture[silent] < 0.1).mean()) if silent.any() else float("nan")
    blink = curves[:, CURVE_INDEX["EyeBlinkLeft"]]
    blinks = int(np.sum((blink[1:] >= 0.5) & (blink[:-1] < 0.5)))
    figures["blinks_per_minute"] = blinks / (frames / FPS / 60.0)
    return figures


def _best_lag_r(a: Array, b: Array, max_lag: int) -> float:
    best = -1.0
    for lag in range(-max_lag, max_lag + 1):
        x, y = (a[lag:], b[: len(b) - lag]) if lag >= 0 else (a[:lag], b[-lag:])
        if len(x) > 2 and np.std(x) > 0 and np.std(y) > 0:
            best = max(best, float(np.corrcoef(x, y)[0, 1]))
    return best


def _silence_frames(loudness: Array) -> NDArray[np.bool_]:
    """Frames inside runs >= 0.5 s below 10 % of the loudness p95 (in amplitude), the
    runs' first and last 0.2 s left out."""
    quiet = np.exp(loudness) < 0.1 * np.percentile(np.exp(loudness), 95)
    out = np.zeros_like(quiet)
    trim = round(0.2 * FPS)
    start = None
    for frame, value in enumerate([*quiet.tolist(), False]):
        if value and start is None:
            start = frame
        elif not value and start is not None:
            if frame - start >= 0.5 * FPS:
                out[start + trim : frame - trim] = True
            start = None
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Figures over several files: frame-weighted means of the shares, pooled counts."""
    keys = ("jaw_loudness_r", "vowel_aperture", "pbm_closure", "rounding_ratio", "silence_closed", "blinks_per_minute",
            "vowel_closed")  # fmt: skip
    weights = {"pbm_closure": "pbm_phones", "silence_closed": "silence_frames"}
    out = {}
    for key in keys:
        values = np.array([row[key] for row in rows], float)
        weight = np.array([row[weights.get(key, "frames")] for row in rows], float)
        ok = ~np.isnan(values) & (weight > 0)
        out[key] = float(np.average(values[ok], weights=weight[ok])) if ok.any() else float("nan")
    return out


BARS: dict[str, tuple[float, float]] = {  # (low, high): the bars
    "jaw_loudness_r": (0.4, np.inf),
    "pbm_closure": (0.7, np.inf),
    "rounding_ratio": (1.5, np.inf),
    "silence_closed": (0.9, np.inf),
    "vowel_aperture": (0.15, np.inf),
    "blinks_per_minute": (6.0, 30.0),
}


def meets(key: str, value: float) -> bool:
    low, high = BARS[key]
    return bool(low <= value <= high)


def face_table(sets: dict[str, dict[str, float]]) -> str:
    names = list(sets)
    lines = ["| figure | bar | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for key, (low, high) in BARS.items():
        bar_text = f">= {low:g}" if high == np.inf else f"{low:g}-{high:g}"
        cells = [f"{sets[n][key]:.2f}{'' if meets(key, sets[n][key]) else ' (miss)'}" for n in names]
        lines.append(f"| {key} | {bar_text} | " + " | ".join(cells) + " |")
    lines.append("| vowel_closed (no bar) | - | " + " | ".join(f"{sets[n]['vowel_closed']:.3f}" for n in names) + " |")
    return "\n".join(lines)


def transcript_words(audio_path: Path, samples: NDArray[np.floating]) -> tuple[list[str], str]:
    """The words to align: ``<stem>.words.txt`` beside the audio if there is one (a true
    transcript), else PocketSphinx's recognition of the audio."""
    text_path = audio_path.with_suffix(".words.txt")
    if text_path.exists():
        return text_path.read_text(encoding="utf-8").split(), "transcript"
    from gesturestream.tools.commands.asr_words import recognise

    return [word for _, _, word in recognise(np.asarray(samples, np.float32))], "recognised"


# IEEE/Harvard sentences (lists 1-2, public domain): phonetically balanced, and not in
# the sentences the face network was trained on.
HELD_OUT_SENTENCES = (
    "The birch canoe slid on the smooth planks.",
    "Glue the sheet to the dark blue background.",
    "It's easy to tell the depth of a well.",
    "These days a chicken leg is a rare dish.",
    "Rice is often served in round bowls.",
    "The juice of lemons makes fine punch.",
    "The box was thrown beside the parked truck.",
    "The hogs were fed chopped corn and garbage.",
    "Four hours of steady work faced us.",
    "A large size in stockings is hard to sell.",
    "The boy was there when the sun rose.",
    "A rod is used to catch pink salmon.",
    "The source of the huge river is the clear spring.",
    "Kick the ball straight and follow through.",
    "Help the woman get back to her feet.",
    "A pot of tea helps to pass the evening.",
    "Smoky fires lack flame and heat.",
    "The soft cushion broke the man's fall.",
    "The salt breeze came across from the sea.",
    "The girl at the booth sold fifty bonds.",
)
HELD_OUT_VOICES = (("en-us+f4", 165, 70), ("en-gb-scotland+m2", 150, 40))  # eSpeak NG: not the training voice


def face_curves(model: Any, samples: NDArray[np.floating], seed: int = 0) -> Array:
    """The face of a whole 16 kHz recording, as a session computes it."""
    from gesturestream.models.face.model import FaceStream
    from gesturestream.models.speech.audio_features import AudioFeatureConfig, extract_features

    stream = FaceStream(model, seed)
    stream.push_rows(extract_features(samples, AudioFeatureConfig()))
    stream.finish()
    stream.advance()
    frames = int(len(samples) * FPS // 16000)
    return np.stack([stream.curves_for(frame) for frame in range(frames)])


def real_speech_face(model: Any, directory: Path) -> dict[str, Any]:
    from gesturestream.models.dataset.genea import read_audio

    rows = []
    for path in sorted(p for p in directory.iterdir() if p.suffix.lower() in {".wav", ".ogg", ".flac", ".mp3"}):
        samples = read_audio(path, 16000)
        words, source = transcript_words(path, samples)
        row = face_figures(face_curves(model, samples), samples, 16000, align_phones(samples, words))
        rows.append({"file": path.name, "words_from": source, **row})
    return {"files": rows, "summary": summarise(rows)}


def held_out_voice_face(model: Any, gap_s: float = 0.7) -> dict[str, Any]:
    """eSpeak NG voices (not the voice the network learnt from) reading the held-out
    sentences, each voice's sentences joined with pauses into one recording."""
    import soxr

    from gesturestream.tools.corpus.speech import EspeakSpeaker

    out: dict[str, Any] = {}
    for voice, rate_wpm, pitch in HELD_OUT_VOICES:
        speaker = EspeakSpeaker(voice, rate_wpm, pitch)
        parts, words = [], []
        for sentence in HELD_OUT_SENTENCES:
            utterance = speaker.say(sentence)
            if utterance is None:
                continue
            parts += [soxr.resample(utterance.audio, utterance.sample_rate_hz, 16000), np.zeros(int(gap_s * 16000))]
            words += [word for _, _, word in utterance.words]
        rng = np.random.default_rng(0)
        samples = np.concatenate(parts).astype(np.float32)
        samples += rng.normal(0, 1e-3, samples.size).astype(np.float32)  # a microphone's floor, not digital zeros
        out[voice] = face_figures(face_curves(model, samples), samples, 16000, align_phones(samples, words))
    return {"voices": out, "summary": summarise(list(out.values()))}
