"""One speech session's streaming pipeline: audio chunks and ASR words in, frames out.
No sockets, no threads, no clocks: the server's scheduler (server/inference.py) and the
offline ``gesturestream generate`` drive the same object.

Per motion frame f (30 fps) the encoder input is two 60 Hz audio feature frames and the
word vector of the word filling f (models/speech/words.py, the feature store's rule). A frame's
input is *settled* once its audio features exist and ``words_wait_s`` of audio has
arrived after it (words arriving later than that no longer change it). The encoder steps
through fixed blocks of ``keyframe_interval`` settled frames, carrying its convolution
state from block to block (a session starts from the state zero padding gives): fixed
shapes, so the numbers never depend on how the audio was chunked. Keyframe k (frame
5k) runs once encoder outputs reach frame ``5k + lookahead``; the frames between
keyframes are Slerp (rotations) and linear (root) interpolation (models/motion/keyframes.py).
``finish()`` pads the audio with silence to
reach the last keyframe's look-ahead and yields exactly ``floor(samples * fps / rate)``
frames, frame n stamped ``n / fps`` seconds of session audio.

Speaker style and motion gain may change mid-session: both glide to their new value
over ``STYLE_GLIDE_S``, so the change never pops.

The work is split so a runner can batch it across sessions: the pipeline's phases
(features, encoder, decoder, keyframes, faces) are declared in models/speech/pipeline_phases.py,
each a take/compute/accept over this object's public methods; ``run_until_blocked`` and
``take_frames`` run the same phases for one session alone.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import FaceModel, FaceStream, face_rows_needed
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.stance import Stance
from gesturestream.models.speech.audio_features import FeatureWindows
from gesturestream.models.speech.onnx_model import DecoderState, Float32Array, OnnxGestureModel
from gesturestream.models.speech.pipeline_parts import (
    AudioFeatures,
    DecoderStream,
    EncoderStream,
    StyleGlide,
    WordSettling,
)
from gesturestream.models.speech.pipeline_phases import (
    DECODER,
    ENCODER,
    FACES,
    KEYFRAMES,
    DecoderInput,
    FramedKeyframes,
    KeyframesToFrame,
    run_alone,
)
from gesturestream.models.speech.voice_pacing import VoicePacing
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord


class SpeechPipeline:
    """One session's pipe, in five parts with their own state: audio features, word
    settling, the encoder stream, the style glide and the decoder stream."""

    def __init__(
        self,
        model: OnnxGestureModel,
        word_vectors: WordVectors,
        speaker: int | None = None,
        seed: int = 0,
        gain: float = 1.0,
        input_rate_hz: int | None = None,
        words_wait_s: float = 0.0,
        face: FaceModel | None = None,
        batched_features: bool = False,
    ) -> None:
        """``face``: also the face's curves (``ARKIT_CURVES``) on every frame.
        ``batched_features``: audio windows wait for a runner's ``FEATURES`` phase (many
        sessions in one call) instead of being computed as they arrive."""
        self.model = model
        self.seed = seed
        self.words_wait_s = words_wait_s
        self.fps = model.fps
        self.input_rate_hz = input_rate_hz or model.audio_config.sample_rate_hz
        face_stream = None if face is None else FaceStream(face, seed, model.fps)
        self._pacing = None
        if model.voice_pacing is not None:
            self._pacing = VoicePacing(
                model.voice_pacing, model.layout.skeleton.names, model.fps, model.audio_frames_per_motion_frame
            )
            self._pacing.set_speaker(speaker, seed)
        self._stance = None if model.stance is None else Stance(model.stance, model.fps, speaker, seed)
        self._features = AudioFeatures(model, self.input_rate_hz, face_stream, batched_features, self._pacing)
        self._words = WordSettling(model, word_vectors, words_wait_s)
        self._encoder = EncoderStream(model)
        self._style = StyleGlide(model, speaker, seed, gain)
        self._decoder = DecoderStream(model, seed, face_stream)
        self._finished = False

    # ------------------------------------------------------------ input

    def push_audio(self, samples: NDArray[np.floating]) -> None:
        """Mono float samples in [-1, 1] at ``input_rate_hz``."""
        if self._finished:
            raise RuntimeError("audio after finish")
        self._features.push(np.asarray(samples, dtype=np.float32).ravel())

    def push_words(self, words: Iterable[TimedWord]) -> None:
        """A batch of recognised words; a later batch revises the span it covers. A word
        that would fill frames already settled counts for nothing there: counted in
        ``late_words`` (the session tells its client)."""
        self._words.push(list(words))

    def set_style(self, speaker: int | None = None, gain: float | None = None) -> None:
        """Change speaker and/or gain; both glide over STYLE_GLIDE_S from where they are."""
        self._style.change(speaker, gain)
        if self._pacing is not None and speaker is not None:
            self._pacing.set_speaker(speaker, self.seed)
        if self._stance is not None and speaker is not None:
            self._stance.set_speaker(speaker, self.seed)

    def finish(self) -> None:
        """End of audio: pad with silence far enough for the last keyframe's look-ahead."""
        if self._finished:
            return
        self._finished = True
        total = self._decoder.total_frames = int(self._features.input_samples * self.fps // self.input_rate_hz)
        interval = self.model.keyframe_interval
        needed_frames = (total // interval + 2) * interval + self.model.lookahead_frames + 1
        self._features.finish(needed_frames, self._words.first_unsettled)

    # ------------------------------------------------------------ the phases' work

    def feature_windows(self) -> list[FeatureWindows]:
        """Audio windows waiting for their features (``batched_features``); they stay
        until ``accept_features`` takes their rows."""
        return self._features.deferred

    def accept_features(self, features: Float32Array) -> None:
        """The feature rows of every window ``feature_windows`` gave, in order."""
        self._features.deferred = []
        self._features.add_features(features)

    def encoder_input(self) -> tuple[Float32Array, Float32Array] | None:
        """The next encoder block, ``(interval, in)``, with the encoder state before it;
        None until ``interval`` settled frames wait. Blocks run one after another (each
        needs the state the one before leaves) and across sessions in one call."""
        self._features.flush()  # deferred windows not batched by a runner: here, alone
        self._encoder.inputs.extend(self._words.settle(self._features, self._finished))
        return self._encoder.next_block()

    def accept_encoded(self, encoded: Float32Array, state: Float32Array) -> None:
        """The ``(interval, d)`` outputs and next state for the block ``encoder_input`` gave."""
        self._encoder.accept(encoded, state)

    def decoder_input(self) -> DecoderInput | None:
        reach = self._decoder.next_keyframe_reach
        if self._encoder.frames_encoded <= reach or self._decoder.all_decoded():
            return None
        memory = self._encoder.memory(reach)
        decoder = self._decoder
        return DecoderInput(decoder.fed_back_pose(), self._style.style(), memory, decoder.state, decoder.token_noise())

    def accept_decoded(self, pose: Float32Array, state: DecoderState) -> None:
        """The decoder's pose for the next keyframe. Its frames are made when taken
        (``take_frames``, or a runner's ``KEYFRAMES`` phase for many sessions at once)."""
        self._style.advance()
        self._decoder.advance(pose, state, self._style.gain)
        # Drop encoder outputs no later keyframe's window reaches.
        self._encoder.forget_before(self._decoder.next_keyframe_reach - self.model.cross_window + 1)

    def keyframes_to_frame(self) -> KeyframesToFrame | None:
        decoder = self._decoder
        if not decoder.pending_keyframes:
            return None
        poses, gains = [pose for pose, _ in decoder.pending_keyframes], [gain for _, gain in decoder.pending_keyframes]
        earlier = decoder.interpolator.earlier
        # The session's first keyframe makes one frame, each later one an interval.
        interval = self.model.keyframe_interval
        frames = len(poses) * interval - (0 if earlier else interval - 1)
        pacing = None if self._pacing is None else self._pacing.row(frames)
        stance = None
        if self._stance is not None:  # the weight shifts scaled by each keyframe's gain, as the pose is
            per_key = [1 if i == 0 and not earlier else interval for i in range(len(gains))]
            stance = self._stance.row(frames, np.repeat(gains, per_key))
        return KeyframesToFrame(poses, gains, earlier, pacing, stance)

    def accept_framed(self, framed: FramedKeyframes) -> None:
        """The frames of every keyframe ``keyframes_to_frame`` gave (and, after the last
        keyframe, the session's last frames)."""
        decoder = self._decoder
        for key, roots, rotations in framed.keys:
            decoder.interpolator.advance(key, len(roots))
            decoder.emit(roots, rotations)
        framed_count = sum(len(roots) for _, roots, _ in framed.keys)
        if self._pacing is not None and framed.paced_average is not None:
            self._pacing.advance(framed_count, framed.paced_average)
        if self._stance is not None and framed.feet is not None:
            self._stance.advance(framed_count, framed.feet)
        decoder.pending_keyframes = []
        if decoder.all_decoded() and decoder.total_frames is not None:
            roots, rotations = decoder.interpolator.finish(decoder.total_frames)
            if self._pacing is not None and len(rotations):
                rotations = self._pacing.pace(rotations)
            if self._stance is not None and self.model.leg_rig is not None:
                roots, rotations = self._stance.apply(self.model.leg_rig, roots, rotations, self._style.gain)
            decoder.emit(roots, rotations)

    @property
    def face_stream(self) -> FaceStream | None:
        return self._features.face

    # ------------------------------------------------------------ output

    def take_frames(self) -> list[MotionFrame]:
        run_alone(KEYFRAMES, self, self.model)  # (nothing left to do after a runner's phases)
        run_alone(FACES, self, self.model)
        self._decoder.add_faces()
        frames, self._decoder.frames = self._decoder.frames, []
        return frames

    @property
    def speaker(self) -> int | None:
        return self._style.speaker

    @property
    def late_words(self) -> int:
        return self._words.late_words

    @property
    def frames_out(self) -> int:
        return self._decoder.frames_out

    @property
    def keyframes(self) -> int:
        return self._decoder.keyframes

    @property
    def input_samples(self) -> int:
        """Samples pushed so far, at the client's rate."""
        return self._features.input_samples

    @property
    def audio_seconds(self) -> float:
        return self._features.input_samples / self.input_rate_hz

    @property
    def done(self) -> bool:
        decoder = self._decoder
        return (
            decoder.total_frames is not None
            and decoder.frames_out >= decoder.total_frames
            and not decoder.frames
            and not decoder.pending_keyframes
            and not decoder.faceless
        )

    def run_until_blocked(self) -> None:
        """Run every encoder block and decoder step the input allows, batch of one."""
        while run_alone(ENCODER, self, self.model) or run_alone(DECODER, self, self.model):
            pass


def samples_needed_for_frame(model: OnnxGestureModel, frame: int, words_wait_s: float = 0.0, face: bool = False) -> int:
    """How many model-rate samples must have arrived before frame ``frame`` can be made:
    its next keyframe, that keyframe's look-ahead, the audio features' analysis window
    and the words wait (and with ``face``, the face's window, when it reaches further).
    The algorithmic latency of the frame is this instant minus the frame's own time."""
    interval = model.keyframe_interval
    keyframe = -(-frame // interval)
    # Through the keyframe's look-ahead: encoder blocks end there (see EncoderStream).
    settled_needed = keyframe * interval + model.lookahead_frames + 1
    config = model.audio_config
    last_audio_frame = settled_needed * model.audio_frames_per_motion_frame - 1
    if face:
        last_audio_frame = max(last_audio_frame, face_rows_needed(frame) - 1)
    # Python's round and math.ceil: numpy's answers, a tenth of the time (this runs for
    # every frame sent, for its latency metric).
    centre = config.centre_of(last_audio_frame)
    words_samples = math.ceil(max(0.0, words_wait_s) * config.sample_rate_hz)
    by_words = math.ceil(settled_needed * config.sample_rate_hz / model.fps) + words_samples
    return max(centre + config.reach, by_words)


def latency_parts_s(model: OnnxGestureModel, words_wait_s: float = 0.0, face: bool = False) -> dict[str, float]:
    """What the largest algorithmic latency (the frame that waits longest; the pattern
    repeats every keyframe) is made of, in seconds; the parts add up to it exactly.

    ``keyframe_wait``: frames before a keyframe wait for it (they are Slerped between
    two keyframes). ``lookahead``: the keyframe sees this far ahead. ``frame``: the
    look-ahead's last frame needs its own 1/fps of audio. ``audio_window``: the feature
    analysis window reaches past that frame's audio. ``words_wait``: the time a word
    may come late, when it is longer than the analysis window (which it then hides).
    With ``face``, ``face_window``: how much longer the face's window makes the wait (0
    when the body's look-ahead covers it, as the shipped model's does)."""
    config, fps, interval = model.audio_config, model.fps, model.keyframe_interval
    rate = config.sample_rate_hz

    def latency_s(frame: int) -> float:
        return samples_needed_for_frame(model, frame, words_wait_s) / rate - frame / fps

    worst = max(range(1, 2 * interval + 1), key=latency_s)
    keyframe = -(-worst // interval) * interval
    parts = {"keyframe_wait": (keyframe - worst) / fps, "lookahead": model.lookahead_frames / fps, "frame": 1 / fps}
    rest = latency_s(worst) - sum(parts.values())
    audio_bound = samples_needed_for_frame(model, worst, 0.0) >= samples_needed_for_frame(model, worst, words_wait_s)
    parts["audio_window"] = rest if audio_bound else 0.0
    parts["words_wait"] = 0.0 if audio_bound else rest
    if face:

        def with_face_s(frame: int) -> float:
            return samples_needed_for_frame(model, frame, words_wait_s, face=True) / rate - frame / fps

        parts["face_window"] = max(0.0, max(map(with_face_s, range(1, 2 * interval + 1))) - latency_s(worst))
    return parts


OFFLINE_CHUNK_S = 1.0  # audio per push when generating offline (any size gives the same frames)


def generate_offline(
    model: OnnxGestureModel,
    word_vectors: WordVectors,
    samples: NDArray[np.floating],
    sample_rate_hz: int,
    words: Iterable[TimedWord] = (),
    speaker: int | None = None,
    seed: int = 0,
    gain: float = 1.0,
    face: FaceModel | None = None,
) -> list[MotionFrame]:
    """A whole clip through the streaming pipeline, as a session would stream it (the
    same frames for the same inputs): what ``gesturestream generate`` and the
    evaluation's real-speech check run."""
    pipeline = SpeechPipeline(model, word_vectors, speaker=speaker, seed=seed, gain=gain, input_rate_hz=sample_rate_hz, face=face)
    pipeline.push_words(words)
    chunk = max(1, int(OFFLINE_CHUNK_S * sample_rate_hz))
    frames: list[MotionFrame] = []
    for start in range(0, len(samples), chunk):
        pipeline.push_audio(samples[start : start + chunk])
        pipeline.run_until_blocked()
        frames.extend(pipeline.take_frames())
    pipeline.finish()
    pipeline.run_until_blocked()
    frames.extend(pipeline.take_frames())
    return frames
