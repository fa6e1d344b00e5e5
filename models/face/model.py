"""The face from speech: ARKit blendshape curves, frame by frame, from the same streaming
audio features the gesture model reads.

A small network (``FaceModel``, numpy, weights in ``models/face_model/``) reads a window of
audio feature rows around each motion frame and gives the probability of each of
``VISEMES`` (mouth shapes of phone classes: lips meet on p/b/m, lower lip to teeth on
f/v, rounded on oo/oh/w, spread on ee/ih, ...). The curves are the probability-weighted
shapes (``VISEME_SHAPES``), lightly smoothed across frames (coarticulation: no snapping
per phone), the jaw scaled by loudness; the lips meet whenever p/b/m is the likely
class, whatever the jaw does. Blinks (a human rate, more at phrase ends), eye saccades
and brows on pitch accents are procedural, from a per-session seed. The head stays the
body's: ``HeadYaw/Pitch/Roll`` are 0.

Per session the state is explicit (``FaceStream``); the weights are shared. Frame ``n``
needs feature rows up to ``2n + 1 + CONTEXT_AFTER_ROWS + 2`` (the window plus one frame
for the smoothing): 183 ms of audio after the frame, less than the body's look-ahead,
so a frame's face is always ready before its body.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.arkit import ARKIT_CURVES, CURVE_INDEX
from gesturestream.models.face.inputs import (
    N_MELS,
    SILENCE_BELOW_PEAK,
    FaceInputs,
    silence_input_row,
    stateless_rows,
    subtract_spectral_means,
)
from gesturestream.models.face.procedural import Procedural, write_procedural

Float32Array = NDArray[np.float32]
Float64Array = NDArray[np.float64]
__all__ = ["ARKIT_CURVES", "CURVE_INDEX", "FaceModel", "FaceStream", "Procedural", "advance_faces", "load_face_model"]

JAW_SCALED = [CURVE_INDEX[name] for name in ("JawOpen", "MouthLowerDownLeft", "MouthLowerDownRight")]
MOUTH = [*range(CURVE_INDEX["JawForward"], CURVE_INDEX["MouthUpperUpRight"] + 1), CURVE_INDEX["TongueOut"]]  # jaw, lips, tongue

VISEMES: tuple[str, ...] = ("sil", "PBM", "FV", "TH", "SH", "round", "spread", "open", "mid", "R", "other")

# ARKit values per viseme (unlisted curves 0). Aperture = JawOpen - MouthClose: 0 where
# the lips meet (PBM), small on f/v, widest on open vowels.
VISEME_SHAPES: dict[str, dict[str, float]] = {
    "sil": {},
    "PBM": {"JawOpen": 0.08, "MouthClose": 0.08, "MouthPressLeft": 0.35, "MouthPressRight": 0.35,
            "MouthRollLower": 0.1, "MouthRollUpper": 0.1},
    "FV": {"JawOpen": 0.12, "MouthClose": 0.05, "MouthRollLower": 0.55, "MouthUpperUpLeft": 0.25,
           "MouthUpperUpRight": 0.25, "MouthShrugUpper": 0.1},
    "TH": {"JawOpen": 0.18, "TongueOut": 0.35, "MouthLowerDownLeft": 0.1, "MouthLowerDownRight": 0.1},
    "SH": {"JawOpen": 0.15, "MouthFunnel": 0.55, "MouthPucker": 0.25, "MouthShrugUpper": 0.2, "MouthShrugLower": 0.2},
    "round": {"JawOpen": 0.22, "MouthFunnel": 0.35, "MouthPucker": 0.7},
    "spread": {"JawOpen": 0.22, "MouthSmileLeft": 0.25, "MouthSmileRight": 0.25, "MouthStretchLeft": 0.35,
               "MouthStretchRight": 0.35, "MouthDimpleLeft": 0.1, "MouthDimpleRight": 0.1},
    "open": {"JawOpen": 0.5, "MouthLowerDownLeft": 0.3, "MouthLowerDownRight": 0.3, "MouthUpperUpLeft": 0.15,
             "MouthUpperUpRight": 0.15},
    "mid": {"JawOpen": 0.3, "MouthLowerDownLeft": 0.15, "MouthLowerDownRight": 0.15},
    "R": {"JawOpen": 0.15, "MouthFunnel": 0.3, "MouthPucker": 0.35},
    "other": {"JawOpen": 0.14, "MouthStretchLeft": 0.1, "MouthStretchRight": 0.1, "MouthLowerDownLeft": 0.1,
              "MouthLowerDownRight": 0.1},
}  # fmt: skip

# eSpeak NG's IPA symbols (what Piper's alignments name) -> viseme. Length and stress
# marks, word gaps and punctuation are handled by the training labeller.
PHONE_VISEME: dict[str, str] = {
    **dict.fromkeys("pbm", "PBM"),
    **dict.fromkeys("fv", "FV"),
    **dict.fromkeys("θð", "TH"),
    **dict.fromkeys("ʃʒ", "SH"),
    **dict.fromkeys("uʊowɔ", "round"),
    **dict.fromkeys("iɪeɛæjᵻ", "spread"),
    **dict.fromkeys("ɑaʌɐɒ", "open"),
    **dict.fromkeys("əɜ", "mid"),
    **dict.fromkeys("ɹɚɝ", "R"),
    **dict.fromkeys("tdnlszkɡgŋhɾʔxç", "other"),
}

CONTEXT_BEFORE_ROWS = 8  # 60 Hz feature rows before a frame's two rows (133 ms)
CONTEXT_AFTER_ROWS = 8  # and after them
PBM_PEAK = 0.2  # a p/b/m probability peak at least this high closes the lips (_mouth_curves)
SMOOTHING = np.array([0.25, 0.5, 0.25])  # across frames, centred: one frame of look-ahead more
ROWS_PER_FRAME = 2
WINDOW_ROWS = CONTEXT_BEFORE_ROWS + ROWS_PER_FRAME + CONTEXT_AFTER_ROWS


def face_rows_needed(frame: int) -> int:
    """Feature rows that must exist before frame ``frame``'s face is made: its window's,
    and the next frame's (the smoothing reaches it)."""
    return ROWS_PER_FRAME * (frame + 2) + CONTEXT_AFTER_ROWS


def vrm_presets(curves: dict[str, float]) -> tuple[tuple[str, float], ...]:
    """VRM's expression presets from ARKit values, for avatars without ARKit shapes:
    the vowels by how open (aperture over 0.5 is fully open), rounded (funnel or
    pucker) and spread (stretch and smile) the mouth is; the blinks as they are."""
    aperture = max(0.0, curves["JawOpen"] - curves["MouthClose"])
    openness = min(1.0, aperture / 0.5)
    rounded = min(1.0, max(curves["MouthFunnel"], curves["MouthPucker"]) / 0.6)
    spread = min(1.0, (curves["MouthStretchLeft"] + curves["MouthStretchRight"] + curves["MouthSmileLeft"]
                       + curves["MouthSmileRight"]) / 1.2)  # fmt: skip
    left, right = curves["EyeBlinkLeft"], curves["EyeBlinkRight"]
    return (
        ("A", openness * (1.0 - rounded) * (1.0 - spread)),
        ("I", (1.0 - openness) * spread),
        ("U", (1.0 - openness) * rounded),
        ("E", openness * spread),
        ("O", openness * rounded),
        ("Blink", min(left, right)),
        ("Blink_L", left),
        ("Blink_R", right),
    )


def shape_matrix() -> Float64Array:
    """``(len(VISEMES), len(ARKIT_CURVES))``: each viseme's curve values."""
    matrix = np.zeros((len(VISEMES), len(ARKIT_CURVES)))
    for row, viseme in enumerate(VISEMES):
        for name, value in VISEME_SHAPES[viseme].items():
            matrix[row, CURVE_INDEX[name]] = value
    return matrix


@dataclass(frozen=True)
class FaceModel:
    """The viseme network: windows of ``FaceInputs`` rows -> viseme probabilities. A
    two-hidden-layer perceptron, weights float32; shared by every session."""

    mean: Float32Array  # (INPUT_DIM,) row normalisation
    std: Float32Array
    layers: tuple[tuple[Float32Array, Float32Array], ...]  # (weight (in, out), bias (out,))
    version: str
    shapes: Float64Array
    directory: Path  # where it was loaded from (an inference child loads it again)
    spectral_mean_start: Float32Array | None = None  # trained with subtract_spectral_mean: its start

    @classmethod
    def load(cls, directory: Path) -> FaceModel:
        with np.load(directory / "face_model.npz") as data:
            count = int(data["layer_count"])
            layers = tuple((data[f"w{i}"].astype(np.float32), data[f"b{i}"].astype(np.float32)) for i in range(count))
            mean, std = data["mean"].astype(np.float32), data["std"].astype(np.float32)
            start = data["spectral_mean_start"].astype(np.float32) if "spectral_mean_start" in data.files else None
        card = json.loads((directory / "face_model.json").read_text(encoding="utf-8"))
        if tuple(card["visemes"]) != VISEMES or int(card["window_rows"]) != WINDOW_ROWS:
            raise ValueError(f"{directory}: face model made for other visemes or window; re-train it")
        return cls(mean, std, layers, str(card["version"]), shape_matrix(), directory, start)

    def probabilities(self, windows: Float32Array) -> Float64Array:
        """``(n, WINDOW_ROWS, INPUT_DIM)`` normalised rows -> ``(n, len(VISEMES))``."""
        # One BLAS call per frame (a stacked matmul loops over the stack): a batched
        # GEMM's blocking depends on the batch size, so a frame's numbers would depend on
        # how many frames the audio chunking made computable at once (GEMMs of a fixed
        # 16-row shape were tried: a row's numbers then depend on its place in the block).
        hidden = windows.reshape(windows.shape[0], 1, -1)
        for index, (weight, bias) in enumerate(self.layers):
            hidden = np.matmul(hidden, weight) + bias
            if index < len(self.layers) - 1:
                hidden = np.maximum(hidden, 0.0)
        logits = hidden[:, 0, :].astype(np.float64)
        logits -= logits.max(axis=1, keepdims=True)
        exp = np.exp(logits)
        return exp / exp.sum(axis=1, keepdims=True)


DEFAULT_FACE_DIR = Path(__file__).parents[1] / "face_model"


def load_face_model(directory: Path | None = None) -> FaceModel | None:
    """The face model in ``directory``, else the bundled one; None when no directory is
    given and none is bundled (sessions then have no face)."""
    if directory is None:
        if not (DEFAULT_FACE_DIR / "face_model.npz").exists():
            return None
        directory = DEFAULT_FACE_DIR
    return FaceModel.load(directory)


class FaceStream:
    """One session's face: feature rows in (``push_rows``, 60 Hz, raw), curves out per
    motion frame (``curves_for(n)``, in ``ARKIT_CURVES`` order), frame by frame as the
    audio allows; ``finish()`` once the audio (and its silence padding) is all in."""

    def __init__(self, model: FaceModel, seed: int, fps: float = 30.0) -> None:
        self.model = model
        self.fps = fps
        self._inputs = FaceInputs()
        self._spectral_mean = model.spectral_mean_start
        # Left padding: rows of silence before the session began (as training's
        # utterances, which start with silence).
        self._rows: Float32Array = np.repeat(self._silence_row(), CONTEXT_BEFORE_ROWS, axis=0)
        self._rows_start = -CONTEXT_BEFORE_ROWS  # row index of _rows[0]
        self._loudness: list[float] = []  # per row from _meta_start: log RMS below the running peak
        self._pitch: list[float] = []  # per row from _meta_start: log F0 (0 unvoiced)
        self._meta_start = 0
        self._probabilities: list[Float64Array] = []  # per frame from _probabilities_start
        self._probabilities_start = 0
        self._raw_waiting: list[Float32Array] = []  # raw rows pushed since the last advance
        self._curves: dict[int, Float64Array] = {}
        self._next_frame = 0  # next frame to turn into curves
        self._finished = False
        self.waiting = False  # rows (or the finish) came since the last advance
        self._procedural = Procedural(np.random.default_rng([seed, 7]), fps)

    @property
    def frames_ready(self) -> int:
        return self._next_frame

    def _silence_row(self) -> Float32Array:
        return ((silence_input_row() - self.model.mean) / self.model.std).astype(np.float32)

    def push_rows(self, raw: Float32Array) -> None:
        """Raw feature rows in; they are read, and their curves made, at the next
        ``advance`` (or, for many sessions at once, ``advance_faces``)."""
        if not len(raw):
            return
        self._raw_waiting.append(np.asarray(raw, np.float32))
        self.waiting = True

    def _keep_rows(self, normalised: Float32Array, loudness: list[float], pitch: list[float]) -> None:
        """This session's share of the rows ``_take_raw_rows`` read: the network's rows, each
        row's log RMS below the peak and its log F0."""
        self._raw_waiting = []
        self._loudness.extend(loudness)
        self._pitch.extend(pitch)
        self._rows = np.concatenate([self._rows, normalised])

    def finish(self) -> None:
        """No more rows: the last frames' windows are padded with silence."""
        self._finished = True
        self.waiting = True

    def advance(self) -> None:
        """Curves for every frame the rows allow, this session alone."""
        advance_faces([self])

    def curves_for(self, frame: int) -> Float64Array:
        """Frame ``frame``'s curves (each frame asked for once)."""
        curves = self._curves.pop(frame, None)
        if curves is None:
            raise LookupError(f"face frame {frame} not ready ({self._next_frame} made)")
        return curves

    def _rows_available(self) -> int:
        return self._rows_start + len(self._rows)

    def _window_span(self) -> tuple[int, int]:
        """Frames whose probabilities can be computed now: their whole window has
        arrived (finished: every frame with a row)."""
        available = self._rows_available()
        first = self._probabilities_start + len(self._probabilities)
        stop = (available - CONTEXT_AFTER_ROWS) // ROWS_PER_FRAME
        if self._finished:
            stop = max(stop, -(-available // ROWS_PER_FRAME))
        return first, max(first, stop)

    def _windows(self, first: int, stop: int) -> Float32Array:
        need_end = stop * ROWS_PER_FRAME + CONTEXT_AFTER_ROWS
        short = need_end - self._rows_available()
        if short > 0:  # only once finished: the windows run into silence
            self._rows = np.concatenate([self._rows, np.repeat(self._silence_row(), short, axis=0)])
        offsets = np.arange(first, stop) * ROWS_PER_FRAME - CONTEXT_BEFORE_ROWS - self._rows_start
        return self._rows[offsets[:, None] + np.arange(WINDOW_ROWS)[None, :]]

    def _curve_span(self) -> tuple[int, int] | None:
        """The frames whose curves can be made now (the smoothing needs the next frame's
        probabilities)."""
        made = self._probabilities_start + len(self._probabilities)
        first, stop = self._next_frame, made if self._finished else made - 1
        return (first, stop) if stop > first else None

    def _curve_rows(self, first: int, stop: int, base: int) -> tuple[list[int], list[int], list[int], list[float], list[float]]:
        """What frames ``first``..``stop`` need, as plain lists for one batched pass over
        every session (``base``: where this session's probabilities start in the pass's
        array): each frame's previous, own and next probability row (clipped to what is
        known), and two rows a frame of loudness below the peak and log F0."""
        start, made = self._probabilities_start, self._probabilities_start + len(self._probabilities)
        rows = [[base + min(max(frame + step, start), made - 1) - start for frame in range(first, stop)] for step in (-1, 0, 1)]
        at, end = first * ROWS_PER_FRAME - self._meta_start, stop * ROWS_PER_FRAME - self._meta_start
        loudness, pitch = self._loudness[at:end], self._pitch[at:end]
        missing = (stop - first) * ROWS_PER_FRAME - len(loudness)  # padding rows after the last: silence
        return rows[0], rows[1], rows[2], loudness + [SILENCE_BELOW_PEAK] * missing, pitch + [0.0] * missing

    def _accept_curves(self, first: int, curves: Float64Array) -> None:
        for offset, row in enumerate(curves):
            self._curves[first + offset] = row
        self._next_frame = first + len(curves)
        self._forget()

    def _forget(self) -> None:
        # The smoothing reaches one frame back, the next window CONTEXT_BEFORE_ROWS back.
        keep = max(self._next_frame - 1, self._probabilities_start)
        drop = keep - self._probabilities_start
        if drop > 0:
            del self._probabilities[:drop]
            self._probabilities_start += drop
        first_row = (self._probabilities_start + len(self._probabilities)) * ROWS_PER_FRAME - CONTEXT_BEFORE_ROWS
        if first_row > self._rows_start:
            self._rows = self._rows[first_row - self._rows_start :]
            self._rows_start = first_row
        meta_drop = self._next_frame * ROWS_PER_FRAME - self._meta_start
        if meta_drop > 0:
            del self._loudness[:meta_drop], self._pitch[:meta_drop]
            self._meta_start += meta_drop


def _take_raw_rows(streams: list[FaceStream]) -> None:
    """Every stream's raw rows pushed since its last advance, read in one pass (the
    row-wise part in one numpy call for all; the running peak and spectral mean per
    stream, in order)."""
    taking = [stream for stream in streams if stream._raw_waiting]
    if not taking:
        return
    parts = [part for stream in taking for part in stream._raw_waiting]
    raw = parts[0] if len(parts) == 1 else np.concatenate(parts)
    rows = stateless_rows(raw)
    spans, at, raw_loudness, below = [], 0, rows[:, N_MELS].tolist(), []
    for stream in taking:
        count = sum(len(part) for part in stream._raw_waiting)
        spans.append((at, count))
        below += stream._inputs.below_peak(raw_loudness[at : at + count])
        at += count
    rows[:, N_MELS] = below  # one store for every session's rows
    model = taking[0].model
    if model.spectral_mean_start is not None:
        means = [stream._spectral_mean for stream in taking]
        assert all(mean is not None for mean in means)
        for stream, mean in zip(taking, subtract_spectral_means(rows, spans, means), strict=True):  # type: ignore[arg-type]
            stream._spectral_mean = mean
    normalised = ((rows - model.mean) / model.std).astype(np.float32)
    loudness, pitch = rows[:, N_MELS].tolist(), raw[:, N_MELS + 1].tolist()
    for stream, (at, count) in zip(taking, spans, strict=True):
        stream._keep_rows(normalised[at : at + count], loudness[at : at + count], pitch[at : at + count])


def _mouth_curves(
    model: FaceModel,
    probabilities: Float64Array,
    rows: tuple[list[int], list[int], list[int]],
    loudness: list[float],
    pitch: list[float],
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """Every ready frame's curves from its viseme probabilities (its previous, own and next
    rows in ``probabilities``) and its loudness and F0 rows; with each frame's loudness
    below the peak and F0, what the procedural parts read."""
    before, own, after = rows
    smoothed = SMOOTHING[0] * probabilities[before] + SMOOTHING[1] * probabilities[own] + SMOOTHING[2] * probabilities[after]
    pbm = VISEMES.index("PBM")
    own_pbm = probabilities[own, pbm]
    closure = np.clip(2.0 * own_pbm, 0.0, 1.0)
    # A peak of the p/b/m probability (over the frame and its two neighbours) of at least
    # PBM_PEAK is a bilabial: the lips meet there. On real speech the network's p/b/m
    # peaks are often 0.2-0.3 where the synthetic voices it learnt from give 0.5-0.9, so
    # 2 x the probability alone left a third of real p/b/m phones open.
    closure[(own_pbm >= PBM_PEAK) & (own_pbm >= probabilities[before, pbm]) & (own_pbm >= probabilities[after, pbm])] = 1.0
    below_peak = np.array(loudness).reshape(-1, ROWS_PER_FRAME).mean(axis=1)
    frame_pitch = np.array(pitch).reshape(-1, ROWS_PER_FRAME).max(axis=1)
    curves = np.einsum("nv,vc->nc", smoothed, model.shapes)  # not BLAS: a row's sums never depend on the batch
    # Louder speech opens the jaw wider, quieter less: 0.6 .. 1.3 of the shape; and the
    # whole mouth fades to rest as the voice falls to a pause's level (3 to 6 nats, 26
    # to 52 dB, below the running peak), whatever the network guesses there.
    curves[:, JAW_SCALED] *= np.clip(1.3 + 0.25 * below_peak, 0.6, 1.3)[:, None]
    curves[:, MOUTH] *= np.clip((below_peak + 6.0) / 3.0, 0.0, 1.0)[:, None]
    # Lips meet on p/b/m whatever the jaw does: MouthClose follows the jaw as far as the
    # closure's probability (the frame's own, sharper than the smoothing's).
    jaw, close = CURVE_INDEX["JawOpen"], CURVE_INDEX["MouthClose"]
    curves[:, close] = np.maximum(curves[:, close], closure * curves[:, jaw])
    return curves, below_peak, frame_pitch


def advance_faces(streams: list[FaceStream]) -> None:
    """Curves for every frame the rows allow, of many sessions (one face model) at once:
    one network call for every waiting window, the curves of every frame in one
    vectorised pass, each session's blinks, gaze and brows drawn in its own order and
    written in one pass too. All of it row-wise, so each session gets the numbers it
    would get alone (numpy calls per session cost more than their arithmetic: doing
    the curves' work once for all took the face's inference cost from 9.0 M to 7.0 M
    instructions per session-second)."""
    streams = [stream for stream in streams if stream.waiting]
    if not streams:
        return
    _take_raw_rows(streams)
    model = streams[0].model
    spans = [stream._window_span() for stream in streams]
    waiting = [(stream, span) for stream, span in zip(streams, spans, strict=True) if span[1] > span[0]]
    if waiting:
        probabilities = model.probabilities(np.concatenate([stream._windows(*span) for stream, span in waiting]))
        at = 0
        for stream, (first, stop) in waiting:
            stream._probabilities.extend(probabilities[at : at + stop - first])
            at += stop - first
    ready = [(stream, span) for stream in streams if (span := stream._curve_span()) is not None]
    for stream in streams:  # everything their rows allow is made below
        stream.waiting = False
    if not ready:
        return
    # Every ready session's frames in one array: their probabilities, each frame's three
    # smoothing rows, and its loudness and F0 rows (lists built per session, numpy once).
    probabilities_list: list[Float64Array] = []
    before, own, after, loudness, pitch = [], [], [], [], []
    for stream, (first, stop) in ready:
        rows = stream._curve_rows(first, stop, len(probabilities_list))
        probabilities_list.extend(stream._probabilities)
        before += rows[0]
        own += rows[1]
        after += rows[2]
        loudness += rows[3]
        pitch += rows[4]
    probabilities = np.array(probabilities_list)
    curves, below_peak, frame_pitch = _mouth_curves(model, probabilities, (before, own, after), loudness, pitch)
    # Each session's blinks, gaze and brows, drawn in its own order, written at once.
    below_peaks, pitches, at = below_peak.tolist(), frame_pitch.tolist(), 0
    draws = []
    for stream, (first, stop) in ready:
        draws.append(stream._procedural.draw(below_peaks[at : at + stop - first], pitches[at : at + stop - first]))
        at += stop - first
    write_procedural(curves, draws)
    np.clip(curves, -1.0, 1.0, out=curves)
    at = 0
    for stream, (first, stop) in ready:
        stream._accept_curves(first, curves[at : at + stop - first])
        at += stop - first
