"""The five parts of one speech session's pipeline, each with its own state
(models/speech/pipeline.SpeechPipeline holds one of each and says how they connect):

- ``AudioFeatures``: client audio -> the model's rate -> normalised feature rows per
  motion frame (computed as they arrive, or deferred for a runner's ``FEATURES`` phase);
- ``WordSettling``: the ASR word timeline and the rule that settles a frame's encoder
  input (its audio rows + the vector of the word filling it);
- ``EncoderStream``: settled rows through the causal encoder in fixed blocks, its
  state carried block to block;
- ``StyleGlide``: speaker style and gain, gliding to a new value;
- ``DecoderStream``: the autoregressive keyframe decoder's state, the keyframes not yet
  framed and the frames made from them.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.face.model import FaceStream
from gesturestream.models.motion.frame import MotionFrame
from gesturestream.models.motion.keyframes import KeyframeInterpolator
from gesturestream.models.speech.audio_features import AudioFeatureExtractor, FeatureWindows, StreamingResampler, frame_features
from gesturestream.models.speech.onnx_model import DecoderState, Float32Array, OnnxGestureModel
from gesturestream.models.speech.voice_pacing import VoicePacing
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord, WordTimeline, frame_span, frame_word_indices

STYLE_GLIDE_S = 0.5
MAX_GAIN = 3.0


def check_gain(gain: float) -> float:
    if not 0.0 <= gain <= MAX_GAIN:
        raise ValueError(f"gain must be within [0, {MAX_GAIN}]")
    return float(gain)


class AudioFeatures:
    """Client audio -> the model's rate -> normalised feature rows, grouped per motion
    frame (``audio_frames_per_motion_frame`` rows each) until word settling takes them."""

    def __init__(
        self, model: OnnxGestureModel, input_rate_hz: int, face: FaceStream | None, defer: bool, pacing: VoicePacing | None = None
    ) -> None:
        self.model = model
        self.input_rate_hz = input_rate_hz
        self.face = face  # reads the raw rows too (models/face/model.py)
        self.pacing = pacing  # reads their log energy (models/speech/voice_pacing.py)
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
        # end (see EncoderStream).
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
        if self.pacing is not None:
            self.pacing.push_log_energy(features[:, self.model.audio_config.n_mels])
        self._rows.extend(self.model.normalise_audio(features))
        while len(self._rows) >= per:
            self.frames.append(np.concatenate(self._rows[:per]))
            del self._rows[:per]


class WordSettling:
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

    def settle(self, features: AudioFeatures, finished: bool) -> list[Float32Array]:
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


class EncoderStream:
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


class StyleGlide:
    """Speaker style and motion gain, each gliding to a new value over STYLE_GLIDE_S
    (counted in keyframes) so a change never pops."""

    def __init__(self, model: OnnxGestureModel, speaker: int | None, seed: int, gain: float) -> None:
        self.model = model
        self.seed = seed
        self.speaker = speaker
        self._glide_keyframes = max(1, round(STYLE_GLIDE_S * model.fps / model.keyframe_interval))
        self._style = model.speaker_style(speaker, seed)
        self._style_from = self._style_to = self._style
        self.gain = self._gain_from = self._gain_to = check_gain(gain)
        self._step = self._glide_keyframes

    def change(self, speaker: int | None, gain: float | None) -> None:
        self._style_from, self._gain_from = self._style, self.gain
        if speaker is not None or gain is None:
            self.speaker = speaker if speaker is not None else self.speaker
            self._style_to = self.model.speaker_style(self.speaker, self.seed)
        if gain is not None:
            self._gain_to = check_gain(gain)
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


class DecoderStream:
    """The autoregressive keyframe decoder's state (fed-back pose, attention cache), the
    keyframes decoded and not yet framed, and the frames made from them."""

    def __init__(self, model: OnnxGestureModel, seed: int, face: FaceStream | None = None) -> None:
        self.model = model
        # A frame waits in ``faceless`` (seq, translations, rotations) until its face is
        # made too (with the shipped model's look-ahead it always is: models/face/model.py),
        # and becomes a MotionFrame once, with its curves.
        self.face = face
        self.faceless: deque[tuple[int, NDArray[np.float64], NDArray[np.float64]]] = deque()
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
        if self.total_frames is not None:
            count = max(0, min(len(roots), self.total_frames - self.frames_out))
            roots, rotations = roots[:count], rotations[:count]
        for root, frame_rotations in zip(roots, rotations, strict=True):
            translations = layout.static_translations.copy()
            translations[joint] = root
            seq = self.frames_out
            if self.face is None:
                self.frames.append(MotionFrame(seq, seq / fps, translations, frame_rotations))
            else:
                self.faceless.append((seq, translations, frame_rotations))
            self.frames_out += 1
        self.add_faces()

    def add_faces(self) -> None:
        """Frames whose face is made, with it, out of ``faceless``."""
        face, waiting, fps = self.face, self.faceless, self.model.fps
        while face is not None and waiting and waiting[0][0] < face.frames_ready:
            seq, translations, rotations = waiting.popleft()
            self.frames.append(MotionFrame(seq, seq / fps, translations, rotations, face.curves_for(seq)))
