"""The speech pipeline's phases, declared once: what a runner does for many sessions.

A ``SpeechPipeline`` (models/speech/pipeline.py) is five parts with their own state; five of
its steps are worth running for many sessions in one call (per-call overhead, not
arithmetic, is the cost of one session's step: docs/BENCHMARKS.md). Each is a ``Phase``
over the pipeline's public methods (``PhasedPipeline``): ``take(pipeline)`` gives that
session's input row (None: it has none now), ``compute(model, rows)`` runs them all in
one call, and ``accept(pipeline, result)`` hands each session its own result.
``models/speech/batch.BatchRunner`` loops over ``PHASES`` and nothing else;
``SpeechPipeline.run_until_blocked`` runs the same phases for one session alone.

The contract every phase keeps, so batching never changes a number and a failure stays
with its session:

- ``compute`` is row-wise: a row's result never depends on the other rows or on how
  many there are (tests/models/test_speech_pipeline.py runs sessions alone and together);
- ``take`` may move a session's own bookkeeping on (settle words, draw the next
  keyframe's noise) but leaves nothing that a failed ``compute`` would need undone: a
  runner whose batched call raises calls ``compute`` again with each row alone;
- ``accept`` changes only its own session.

The phases, in the order a pass runs them: ``FEATURES`` (audio windows -> feature rows:
pitch and FFTs, a third of the inference process as a call per session), ``ENCODER``
(one block of settled frames per session per call, ``MAX_ENCODER_BLOCKS`` rounds since
each block needs the state the one before left), ``DECODER`` (one keyframe step),
``KEYFRAMES`` (decoded poses -> rotations -> the frames between keyframes) and ``FACES``
(the face's curves, when the session has a face).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import FaceStream, advance_faces
from gesturestream.models.motion.keyframes import Keyframe, interpolate_keyframes
from gesturestream.models.motion.stance import Feet, StanceRow, plant_rows
from gesturestream.models.speech.audio_features import FeatureWindows, frame_features
from gesturestream.models.speech.onnx_model import DecoderState, Float32Array, OnnxGestureModel
from gesturestream.models.speech.voice_pacing import PacingRow, pace_rows

Row = TypeVar("Row")
Result = TypeVar("Result")

MAX_ENCODER_BLOCKS = 64  # per session per pass: bounds a pass after a long upload
FEATURE_BATCH_ROWS = 64  # audio feature frames per call when many sessions' are computed together


@dataclass(frozen=True)
class DecoderInput:
    previous_pose: Float32Array  # (D,)
    style: Float32Array  # (S,)
    memory: Float32Array  # (C, d)
    state: DecoderState
    token_noise: Float32Array | None = None  # (pose_tokens,): this keyframe's draw (OnnxGestureModel.TokenDraws)


@dataclass(frozen=True)
class KeyframesToFrame:
    """A session's decoded keyframes not yet framed, with the keys framed before them."""

    poses: list[Float32Array]  # (D,) each, normalised, as the decoder gave them
    gains: list[float]
    earlier: list[Keyframe]  # the last keys framed, oldest first (2 at most)
    pacing: PacingRow | None = None  # the voice pacing of their frames (models/speech/voice_pacing.py)
    stance: StanceRow | None = None  # their weight shifts and where the feet stand (models/motion/stance.py)


@dataclass(frozen=True)
class FramedKeyframes:
    """A session's keyframes framed: (key, roots (n, 3), rotations (n, J, 4)) each, and
    with voice pacing where its paced joints' moving average ended."""

    keys: list[tuple[Keyframe, NDArray[np.float64], NDArray[np.float64]]]
    paced_average: NDArray[np.float64] | None = None
    feet: Feet | None = None  # with a stance: where the feet stand after these frames


class PhasedPipeline(Protocol):
    """What the phases need of a session's pipeline (models/speech/pipeline.SpeechPipeline)."""

    def feature_windows(self) -> list[FeatureWindows]: ...
    def accept_features(self, features: Float32Array) -> None: ...
    def encoder_input(self) -> tuple[Float32Array, Float32Array] | None: ...
    def accept_encoded(self, encoded: Float32Array, state: Float32Array) -> None: ...
    def decoder_input(self) -> DecoderInput | None: ...
    def accept_decoded(self, pose: Float32Array, state: DecoderState) -> None: ...
    def keyframes_to_frame(self) -> KeyframesToFrame | None: ...
    def accept_framed(self, framed: FramedKeyframes) -> None: ...

    @property
    def face_stream(self) -> FaceStream | None: ...


@dataclass(frozen=True)
class Phase(Generic[Row, Result]):
    """One step of the pipeline that a runner runs for many sessions in one call."""

    name: str
    take: Callable[[PhasedPipeline], Row | None]
    compute: Callable[[OnnxGestureModel, list[Row]], Sequence[Result]]
    accept: Callable[[PhasedPipeline, Result], None]
    rounds: int = 1  # per pass: a session that gave a row is asked again, this often at most
    model_call: bool = False  # an onnxruntime call: at most the runner's max_batch rows, timed, counts as work


# ------------------------------------------------------------------ features


def _feature_windows(pipeline: PhasedPipeline) -> list[FeatureWindows] | None:
    return pipeline.feature_windows() or None


def compute_features(model: OnnxGestureModel, rows: list[list[FeatureWindows]]) -> list[Float32Array]:
    """Every session's waiting windows to feature rows, in slices: one call's float64 FFT
    temporaries for a thousand windows outgrow the CPU caches and cost more per row than
    small calls (measured: a server behind with its backlog in one call fell further
    behind)."""
    counts = [sum(part.count for part in parts) for parts in rows]
    # One copy of every window into one array (joining each session's first, then all,
    # copied each row twice; py-spy put joining at 13 % of the inference child at 100
    # sessions).
    windows = FeatureWindows.joined([part for parts in rows for part in parts])
    features = np.concatenate([
        frame_features(FeatureWindows(windows.mel[i : i + FEATURE_BATCH_ROWS], windows.pitch[i : i + FEATURE_BATCH_ROWS]),
                       model.audio_config, model.mel_basis_t64)
        for i in range(0, windows.count, FEATURE_BATCH_ROWS)
    ])  # fmt: skip
    bounds = np.cumsum([0, *counts])
    return [features[start:stop] for start, stop in itertools.pairwise(bounds)]


def _accept_features(pipeline: PhasedPipeline, features: Float32Array) -> None:
    pipeline.accept_features(features)


# ------------------------------------------------------------------ encoder and decoder


def _encoder_input(pipeline: PhasedPipeline) -> tuple[Float32Array, Float32Array] | None:
    return pipeline.encoder_input()


def _encode(model: OnnxGestureModel, rows: list[tuple[Float32Array, Float32Array]]) -> list[tuple[Float32Array, Float32Array]]:
    encoded, states = model.encode(np.stack([block for block, _ in rows]), np.stack([state for _, state in rows]))
    return list(zip(encoded, states, strict=True))


def _accept_encoded(pipeline: PhasedPipeline, result: tuple[Float32Array, Float32Array]) -> None:
    pipeline.accept_encoded(*result)


def _decoder_input(pipeline: PhasedPipeline) -> DecoderInput | None:
    return pipeline.decoder_input()


def _decode(model: OnnxGestureModel, rows: list[DecoderInput]) -> list[tuple[Float32Array, DecoderState]]:
    noises = [row.token_noise for row in rows]
    poses, states = model.decode_steps(
        np.stack([row.previous_pose for row in rows]),
        np.stack([row.style for row in rows]),
        np.stack([row.memory for row in rows]),
        [row.state for row in rows],
        None if any(noise is None for noise in noises) else np.stack(noises),  # type: ignore[arg-type]
    )
    return list(zip(poses, states, strict=True))


def _accept_decoded(pipeline: PhasedPipeline, result: tuple[Float32Array, DecoderState]) -> None:
    pipeline.accept_decoded(*result)


# ------------------------------------------------------------------ keyframes to frames


def _keyframes_to_frame(pipeline: PhasedPipeline) -> KeyframesToFrame | None:
    return pipeline.keyframes_to_frame()


def frame_keyframes(model: OnnxGestureModel, rows: list[KeyframesToFrame]) -> list[FramedKeyframes]:
    """Every session's decoded keyframes to frames in one batch: the poses denormalised,
    scaled by their gain, turned into rotations and interpolated, whatever sessions and
    keyframes they come from (per-call numpy overhead, not arithmetic, is the cost of one
    keyframe). Row-wise throughout."""
    poses = [pose for row in rows for pose in row.poses]
    gains = np.array([gain for row in rows for gain in row.gains])
    motion = model.denormalise_motion(np.stack(poses))
    scaled = gains != 1.0
    if scaled.any():  # scale the pose's departure from the corpus's mean pose
        motion[scaled] = model.motion_mean + gains[scaled, None].astype(np.float32) * (motion[scaled] - model.motion_mean)
    translations, rotations = model.layout.decode(motion)
    root_joint = model.layout.translation_joint
    keys = [Keyframe(translations[r, root_joint], rotations[r]) for r in range(len(poses))]
    # Each key's two before it: the session's last framed ones, then this batch's own.
    earlier: list[list[Keyframe]] = []
    at = 0
    for row in rows:
        chain = list(row.earlier)
        for key in keys[at : at + len(row.poses)]:
            earlier.append(chain[-2:])
            chain.append(key)
        at += len(row.poses)
    interpolated = interpolate_keyframes(earlier, keys, model.keyframe_interval)
    spans, at = [], 0
    for row in rows:
        spans.append(range(at, at + len(row.poses)))
        at += len(row.poses)
    paced_rows = [(row.pacing, span) for row, span in zip(rows, spans, strict=True) if row.pacing is not None]
    averages: dict[int, NDArray[np.float64]] = {}
    if paced_rows:  # every paced session's frames in one pass, frame by frame
        targets = [np.concatenate([interpolated[i][1][:, pacing.joints] for i in span]) for pacing, span in paced_rows]
        paced = pace_rows([pacing for pacing, _ in paced_rows], targets)
        for (pacing, span), (rotations, average) in zip(paced_rows, paced, strict=True):
            averages[span.start] = average
            first = 0
            for i in span:
                count = len(interpolated[i][1])
                interpolated[i][1][:, pacing.joints] = rotations[first : first + count]
                first += count
    feet = _stand(model, rows, spans, interpolated)
    return [
        FramedKeyframes(
            [(keys[i], interpolated[i][0], interpolated[i][1]) for i in span], averages.get(span.start), feet.get(span.start)
        )
        for span in spans
    ]


def _stand(
    model: OnnxGestureModel,
    rows: list[KeyframesToFrame],
    spans: list[range],
    interpolated: list[tuple[NDArray[np.float64], NDArray[np.float64]]],
) -> dict[int, Feet]:
    """Every stance session's frames (paced) given their weight shifts and planted feet
    in one call (``plant_rows``), written back in place; each one's feet after."""
    standing = [(row.stance, span) for row, span in zip(rows, spans, strict=True) if row.stance is not None]
    if not standing or model.stance is None or model.leg_rig is None:
        return {}
    planted = plant_rows(
        model.leg_rig,
        model.stance,
        [stance for stance, _ in standing],
        [np.concatenate([interpolated[i][0] for i in span]) for _, span in standing],
        [np.concatenate([interpolated[i][1] for i in span]) for _, span in standing],
        model.fps,
    )
    feet = {}
    for (_, span), (roots, rotations, after) in zip(standing, planted, strict=True):
        feet[span.start] = after
        first = 0
        for i in span:
            count = len(interpolated[i][0])
            interpolated[i] = (roots[first : first + count], rotations[first : first + count])
            first += count
    return feet


def _accept_frames(pipeline: PhasedPipeline, framed: FramedKeyframes) -> None:
    pipeline.accept_framed(framed)


# ------------------------------------------------------------------ faces


def _face_waiting(pipeline: PhasedPipeline) -> FaceStream | None:
    stream = pipeline.face_stream
    return stream if stream is not None and stream.waiting else None


def _advance_faces(model: OnnxGestureModel, rows: list[FaceStream]) -> list[None]:
    advance_faces(rows)  # models/face/model.py: row-wise, each stream keeps its own curves
    return [None] * len(rows)


def _accept_face(pipeline: PhasedPipeline, result: None) -> None:
    pass  # the stream holds the curves; ``take_frames`` puts them on the frames


FEATURES: Phase[Any, Any] = Phase("features", _feature_windows, compute_features, _accept_features)
ENCODER: Phase[Any, Any] = Phase("encoder", _encoder_input, _encode, _accept_encoded, MAX_ENCODER_BLOCKS, True)
DECODER: Phase[Any, Any] = Phase("decoder", _decoder_input, _decode, _accept_decoded, 1, True)
KEYFRAMES: Phase[Any, Any] = Phase("keyframes", _keyframes_to_frame, frame_keyframes, _accept_frames)
FACES: Phase[Any, Any] = Phase("faces", _face_waiting, _advance_faces, _accept_face)
PHASES: tuple[Phase[Any, Any], ...] = (FEATURES, ENCODER, DECODER, KEYFRAMES, FACES)


def run_alone(phase: Phase[Any, Any], pipeline: PhasedPipeline, model: OnnxGestureModel) -> bool:
    """One round of ``phase`` for one session (a batch of one); True if it had a row."""
    row = phase.take(pipeline)
    if row is None:
        return False
    (result,) = phase.compute(model, [row])
    phase.accept(pipeline, result)
    return True
