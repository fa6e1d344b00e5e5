"""One speech session's streaming pipeline: audio chunks and ASR words in, frames out.
No sockets, no threads, no clocks: the server's scheduler (server/inference.py) and the
offline ``gesturestream generate`` drive the same object.

Per motion frame f (30 fps) the encoder input is two 60 Hz audio feature frames and the
word vector of the word filling f (models/words.py, the feature store's rule). A frame's
input is *settled* once its audio features exist and ``words_wait_s`` of audio has
arrived after it (words arriving later than that no longer change it). The encoder steps
through fixed blocks of ``keyframe_interval`` settled frames, carrying its convolution
state from block to block (a session starts from the state zero padding gives): fixed
shapes, so the numbers never depend on how the audio was chunked. Keyframe k (frame
5k) runs once encoder outputs reach frame ``5k + lookahead``; the frames between
keyframes are Slerp (rotations) and linear (root) interpolation (models/keyframes.py).
``finish()`` pads the audio with silence to
reach the last keyframe's look-ahead and yields exactly ``floor(samples * fps / rate)``
frames, frame n stamped ``n / fps`` seconds of session audio.

Speaker style and motion gain may change mid-session: both glide to their new value
over ``STYLE_GLIDE_S``, so the change never pops.

The work is split so a runner can batch it across sessions: the pipeline's phases
(features, encoder, decoder, keyframes, faces) are declared in models/pipeline_phases.py,
each a take/compute/accept over this object's public methods; ``run_until_blocked`` and
``take_frames`` run the same phases for one session alone.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.audio_features import AudioFeatureExtractor, FeatureWindows, StreamingResampler, frame_features
from gesturestream.models.face import FaceModel, FaceStream, face_rows_needed
from gesturestream.models.keyframes import KeyframeInterpolator
from gesturestream.models.motion import MotionFrame
from gesturestream.models.onnx_model import DecoderState, Float32Array, OnnxGestureModel
from gesturestream.models.pipeline_phases import (
    DECODER,
    ENCODER,
    FACES,
    KEYFRAMES,
    DecoderInput,
    FramedKeyframes,
    KeyframesToFrame,
    run_alone,
)
from gesturestream.models.word_vectors import WordVectors
from gesturestream.models.words import TimedWord, WordTimeline, frame_span, frame_word_indices

STYLE_GLIDE_S = 0.5
MAX_GAIN = 3.0


def _check_gain(gain: float) -> float:
    if not 0.0 <= gain <= MAX_GAIN:
        raise ValueError(f"gain must be within [0, {MAX_GAIN}]")
    return float(gain)


class _AudioFeatures:
    """Client audio -> the model's rate -> normalised feature rows, grouped per motion
    frame (``audio_frames_per_motion_frame`` rows each) until word settling takes them."""

    def __init__(self, model: OnnxGestureModel, input_rate_hz: int, face: FaceStream | None, defer: bool) -> None:
        self.model = model
        self.input_rate_hz = input_rate_hz
        self.face = face  # reads the raw rows too (models/face.py)
        self._resampler = StreamingResampler(input_rate_hz, model.audio_config.sample_rate_hz)
        self._extractor = AudioFeatureExtractor(model.audio_config, mel_basis_t64=model.mel_basis_t64)
        self.input_samples = 0  # at the client's rate
        self.model_samples = 0  # at the model's rate, silence padding excluded
        self._pending_audio: list[Float32Array] = []  # resampled, not yet through the extractor
        self._next_extract_at = 0
        # With ``defer`` (a batch runner's pipelines), windows wait here and the runner
        # computes every session's features in one call (pipeline_phases.FEATURES).
        self.defer = defer
        self.deferred: list[FeatureWindows] = []
        self._rows: list[Float32Array] = []  # normalised 60 Hz frames not yet grouped
        self.frames: list[Float32Array] = []  # per motion frame (2 x audio_dim), not yet settled

    @property
    def heard_s(self) -> float:
        return self.model_samples / self.model.audio_config.sample_rate_hz

    def push(self, samples: Float32Array) -> None:
        self.input_samples += samples.size
        resampled = self._resampler.push(samples)
        self.model_samples += resampled.size
        self._pending_audio.append(resampled)
        # Features are computed a block at a time, the moment the next encoder block's
        # last audio frame becomes computable: no later than needed, and far fewer calls
        # than one per small client chunk (per-call overhead dominated).
        if self.model_samples >= self._next_extract_at:
            self._extract()

    def _extract(self) -> None:
        samples = np.concatenate(self._pending_audio) if self._pending_audio else np.zeros(0, np.float32)
        self._pending_audio = []
        windows = self._extractor.push_windows(samples)
        if self.defer:
            if windows.count:
                self.deferred.append(windows)
        else:
            self.add_features(frame_features(windows, self.model.audio_config, self.model.mel_basis_t64))
        # The next encoder block's last frame: blocks end where keyframes' look-aheads
        # end (see _EncoderStream).
        interval, per_frame = self.model.keyframe_interval, self.model.audio_frames_per_motion_frame
        frame = self._extractor.frames_done // per_frame
        frame += (self.model.lookahead_frames - frame) % interval
        last = (frame + 1) * per_frame - 1
        config = self.model.audio_config
        self._next_extract_at = config.centre_of(last) + config.reach

    def finish(self, frames_needed: int, frames_settled: int) -> None:
        """The rest of the audio, then silence until ``frames_needed`` motion frames
        have features (``frames_settled`` of them already left ``frames``)."""
        resampled = self._resampler.finish()
        self.model_samples += resampled.size
        self._pending_audio.append(resampled)
        self._extract()
        self.flush()  # the padding below counts the frames that have features
        config = self.model.audio_config
        have_frames = frames_settled + len(self.frames)
        pad_samples = max(0, int(np.ceil((frames_needed - have_frames) * config.sample_rate_hz / self.model.fps)))
        self.add_features(self._extractor.push(np.zeros(pad_samples + config.reach, np.float32)))
        self.add_features(self._extractor.finish())
        if self.face is not None:
            self.face.finish()

    def flush(self) -> None:
        """The deferred windows' features, computed here (row-wise: the same numbers as
        in any batch)."""
        if self.deferred:
            windows, self.deferred = FeatureWindows.joined(self.deferred), []
            self.add_features(frame_features(windows, self.model.audio_config, self.model.mel_basis_t64))

    def add_features(self, features: Float32Array) -> None:
        if not features.size:
            return
        per = self.model.audio_frames_per_motion_frame
        if self.face is not None:
            self.face.push_rows(features)
        self._rows.extend(self.model.normalise_audio(features))
        while len(self._rows) >= per:
            self.frames.append(np.concatenate(self._rows[:per]))
            del self._rows[:per]


class _WordSettling:
    """The ASR word timeline, and the rule that settles a frame's encoder input: its
    audio features plus the vector of the word filling it, once ``words_wait_s`` of audio
    has arrived after it (a later word no longer changes it: counted as late)."""

    def __init__(self, model: OnnxGestureModel, word_vectors: WordVectors, words_wait_s: float) -> None:
        self.model = model
        self.word_vectors = word_vectors
        self.words_wait_s = words_wait_s
        self._words = WordTimeline()
        self._word_cache: dict[str, Float32Array] = {}
        self.first_unsettled = 0  # motion frame index of the features' first frame
        self.late_words = 0  # words that arrived after some of their frames had settled

    def push(self, batch: list[TimedWord]) -> None:
        for word in batch:
            first, stop = frame_span(word.start_s, word.end_s, self.model.fps)
            if first < self.first_unsettled and stop > first:
                self.late_words += 1
        self._words.insert(batch)

    def settle(self, features: _AudioFeatures, finished: bool) -> list[Float32Array]:
        """Encoder input rows for the frames that can no longer change (taken from
        ``features``)."""
        if not features.frames:
            return []
        fps = self.model.fps
        if finished:
            count = len(features.frames)
        else:
            last_settled = int(np.floor((features.heard_s - self.words_wait_s) * fps)) - 1
            count = min(len(features.frames), max(0, last_settled - self.first_unsettled + 1))
        if count == 0:
            return []
        first = self.first_unsettled
        words = frame_word_indices(self._words.words_between(first / fps, (first + count) / fps), first, first + count, fps)
        rows = [
            np.concatenate([audio, self._word_vector(word)]) for audio, word in zip(features.frames[:count], words, strict=True)
        ]
        del features.frames[:count]
        self.first_unsettled += count
        self._words.forget_before(self.first_unsettled / fps - 1.0)
        return rows

    def _word_vector(self, word: TimedWord | None) -> Float32Array:
        if word is None:
            return np.zeros(self.model.word_dim, np.float32)
        vector = self._word_cache.get(word.word)
        if vector is None:
            vector = self._word_cache[word.word] = self.word_vectors.vector(word.word)
            if len(self._word_cache) > 4096:
                self._word_cache.clear()
        return vector


class _EncoderStream:
    """Settled rows through the causal encoder in fixed blocks of ``keyframe_interval``,
    its convolution state carried block to block; keeps the window of outputs the next
    keyframes' cross-attention reaches.

    Blocks end where a keyframe's look-ahead ends (frame k * interval + lookahead), so a
    keyframe never waits for frames after its window: with the shipped 8-frame
    look-ahead that is one frame (33 ms) sooner than blocks starting at frame 0. The
    first block starts with ``lead`` zero rows, the padding a session starts from
    (``initial_encoder_state`` is the state after zero frames, and one more leaves it
    as it is); their outputs are dropped. The encoder is causal and row-wise, so every
    frame's output is bit for bit what any block phase gives (tested)."""

    def __init__(self, model: OnnxGestureModel) -> None:
        self.model = model
        interval = model.keyframe_interval
        self.lead = (interval - (model.lookahead_frames + 1) % interval) % interval
        self.inputs: list[Float32Array] = [np.zeros(model.encoder_input_dim, np.float32)] * self.lead
        self._drop_rows = self.lead  # of the next block's outputs: the lead's
        self._state = model.initial_encoder_state
        self.frames_encoded = 0  # causal encoder outputs made
        self._outputs = np.zeros((model.cross_window - 1, model.d_model), np.float32)  # window tail
        self._outputs_start = -(model.cross_window - 1)  # frame index of _outputs[0]

    def next_block(self) -> tuple[Float32Array, Float32Array] | None:
        interval = self.model.keyframe_interval
        if len(self.inputs) < interval:
            return None
        return np.stack(self.inputs[:interval]), self._state

    def accept(self, encoded: Float32Array, state: Float32Array) -> None:
        interval = self.model.keyframe_interval
        del self.inputs[:interval]
        self._state = state
        self._outputs = np.concatenate([self._outputs, encoded[self._drop_rows :]])
        self.frames_encoded += interval - self._drop_rows
        self._drop_rows = 0

    def memory(self, last_frame: int) -> Float32Array:
        """The ``cross_window`` outputs ending at frame ``last_frame``."""
        first = last_frame - self.model.cross_window + 1 - self._outputs_start
        return self._outputs[first : first + self.model.cross_window]

    def forget_before(self, frame: int) -> None:
        drop = max(0, frame - self._outputs_start)
        self._outputs = self._outputs[drop:]
        self._outputs_start += drop


class _StyleGlide:
    """Speaker style and motion gain, each gliding to a new value over STYLE_GLIDE_S
    (counted in keyframes) so a change never pops."""

    def __init__(self, model: OnnxGestureModel, speaker: int | None, seed: int, gain: float) -> None:
        self.model = model
        self.seed = seed
        self.speaker = speaker
        self._glide_keyframes = max(1, round(STYLE_GLIDE_S * model.fps / model.keyframe_interval))
        self._style = model.speaker_style(speaker, seed)
        self._style_from = self._style_to = self._style
        self.gain = self._gain_from = self._gain_to = _check_gain(gain)
        self._step = self._glide_keyframes

    def change(self, speaker: int | None, gain: float | None) -> None:
        self._style_from, self._gain_from = self._style, self.gain
        if speaker is not None or gain is None:
            self.speaker = speaker if speaker is not None else self.speaker
            self._style_to = self.model.speaker_style(self.speaker, self.seed)
        if gain is not None:
            self._gain_to = _check_gain(gain)
        self._step = 0

    def _progress(self) -> float:
        """How far the current change has come, 0 .. 1."""
        return min(1.0, self._step / self._glide_keyframes)

    def style(self) -> Float32Array:
        t = self._progress()
        return (self._style_from + t * (self._style_to - self._style_from)).astype(np.float32)

    def advance(self) -> None:
        """One keyframe on: the style and gain it got become current."""
        self._style = self.style()
        self.gain = self._gain_from + self._progress() * (self._gain_to - self._gain_from)
        self._step += 1


class _DecoderStream:
    """The autoregressive keyframe decoder's state (fed-back pose, attention cache), the
    keyframes decoded and not yet framed, and the frames made from them."""

    def __init__(self, model: OnnxGestureModel, seed: int, face: FaceStream | None = None) -> None:
        self.model = model
        # A frame waits in ``faceless`` until its face is made too (with the shipped
        # model's look-ahead it always is: models/face.py).
        self.face = face
        self.faceless: deque[MotionFrame] = deque()
        self.state = model.empty_state()
        self.previous_pose = model.start_pose.copy()  # see training/export.start_pose
        self.keyframes = 0
        self.interpolator = KeyframeInterpolator(model.keyframe_interval)
        self.pending_keyframes: list[tuple[Float32Array, float]] = []  # (pose, gain), not yet framed
        self.frames: list[MotionFrame] = []
        self.frames_out = 0
        self.total_frames: int | None = None  # known at finish
        # The decoder was trained on fed-back poses with Gaussian noise (TrainConfig.input_noise);
        # feeding it the same keeps it off a fixed point in steady input (silence would freeze).
        self._pose_noise = model.input_noise
        self._noise_rng = np.random.default_rng([seed, 1])
        self._token_draws = model.token_draws(seed)  # None: a model without pose tokens

    @property
    def next_keyframe_reach(self) -> int:
        """The last encoder frame the next keyframe's window reaches."""
        return self.keyframes * self.model.keyframe_interval + self.model.lookahead_frames

    def fed_back_pose(self) -> Float32Array:
        previous = self.previous_pose
        if self._pose_noise > 0:  # as in training: the fed-back pose carries a little noise
            previous = (previous + self._pose_noise * self._noise_rng.standard_normal(previous.shape)).astype(np.float32)
        return previous

    def token_noise(self) -> Float32Array | None:
        """The next keyframe's pose-token draw (called once a keyframe, like ``fed_back_pose``)."""
        return None if self._token_draws is None else self._token_draws.next()

    def all_decoded(self) -> bool:
        if self.total_frames is None:
            return False
        needed = -(-max(self.total_frames - 1, 0) // self.model.keyframe_interval) + 1
        return self.keyframes >= needed

    def advance(self, pose: Float32Array, state: DecoderState, gain: float) -> None:
        self.previous_pose = np.asarray(pose, np.float32)
        self.state = state
        self.keyframes += 1
        self.pending_keyframes.append((self.previous_pose, gain))

    def emit(self, roots: NDArray[np.float64], rotations: NDArray[np.float64]) -> None:
        """Frames from interpolated roots (n, 3) and rotations (n, J, 4); every other
        joint keeps the layout's static translation (what ``MotionLayout.decode`` gives
        it). Nothing past the session's last frame."""
        layout = self.model.layout
        joint = layout.translation_joint
        fps = self.model.fps
        for root, frame_rotations in zip(roots, rotations, strict=True):
            if self.total_frames is not None and self.frames_out >= self.total_frames:
                return
            translations = layout.static_translations.copy()
            translations[joint] = root
            seq = self.frames_out
            frame = MotionFrame(seq, seq / fps, translations, frame_rotations)
            (self.frames if self.face is None else self.faceless).append(frame)
            self.frames_out += 1
        self.add_faces()

    def add_faces(self) -> None:
        """Frames whose face is made, with it, out of ``faceless``."""
        face, waiting = self.face, self.faceless
        while face is not None and waiting and waiting[0].seq < face.frames_ready:
            body = waiting.popleft()
            self.frames.append(MotionFrame(body.seq, body.time_s, body.translations, body.rotations, face.curves_for(body.seq)))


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
        self._features = _AudioFeatures(model, self.input_rate_hz, face_stream, batched_features)
        self._words = _WordSettling(model, word_vectors, words_wait_s)
        self._encoder = _EncoderStream(model)
        self._style = _StyleGlide(model, speaker, seed, gain)
        self._decoder = _DecoderStream(model, seed, face_stream)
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
        return KeyframesToFrame(poses, gains, decoder.interpolator.earlier)

    def accept_framed(self, framed: FramedKeyframes) -> None:
        """The frames of every keyframe ``keyframes_to_frame`` gave (and, after the last
        keyframe, the session's last frames)."""
        decoder = self._decoder
        for key, roots, rotations in framed:
            decoder.interpolator.advance(key, len(roots))
            decoder.emit(roots, rotations)
        decoder.pending_keyframes = []
        if decoder.all_decoded() and decoder.total_frames is not None:
            decoder.emit(*decoder.interpolator.finish(decoder.total_frames))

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
    # Through the keyframe's look-ahead: encoder blocks end there (see _EncoderStream).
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
