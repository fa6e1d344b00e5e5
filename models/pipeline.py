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

The work is split so a scheduler can batch it across sessions: ``encoder_input()`` /
``accept_encoded()`` and ``decoder_input()`` / ``accept_decoded()``; ``run_until_blocked``
does both for one session alone.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.audio_features import AudioFeatureExtractor, StreamingResampler
from gesturestream.models.keyframes import Keyframe, KeyframeInterpolator, interpolate_keyframes
from gesturestream.models.motion import MotionFrame
from gesturestream.models.onnx_model import DecoderState, Float32Array, OnnxGestureModel
from gesturestream.models.word_vectors import WordVectors
from gesturestream.models.words import TimedWord, WordTimeline, frame_span, frame_word_indices

STYLE_GLIDE_S = 0.5
MAX_GAIN = 3.0
MAX_ENCODER_BLOCKS = 64  # per session per scheduler pass: bounds a pass after a long upload


@dataclass(frozen=True)
class DecoderInput:
    previous_pose: Float32Array  # (D,)
    style: Float32Array  # (S,)
    memory: Float32Array  # (C, d)
    state: DecoderState


class SpeechPipeline:
    def __init__(
        self,
        model: OnnxGestureModel,
        word_vectors: WordVectors,
        speaker: int | None = None,
        seed: int = 0,
        gain: float = 1.0,
        input_rate_hz: int | None = None,
        words_wait_s: float = 0.0,
    ) -> None:
        self.model = model
        self.word_vectors = word_vectors
        self.seed = seed
        self.words_wait_s = words_wait_s
        self.fps = model.fps
        self.input_rate_hz = input_rate_hz or model.audio_config.sample_rate_hz
        self._resampler = StreamingResampler(self.input_rate_hz, model.audio_config.sample_rate_hz)
        self._extractor = AudioFeatureExtractor(model.audio_config, mel_basis_t64=model.mel_basis_t64)
        self._words = WordTimeline()
        self._word_cache: dict[str, Float32Array] = {}
        self._input_samples = 0  # at the client's rate
        self._model_samples = 0  # at the model's rate, silence padding excluded
        self._pending_audio: list[Float32Array] = []  # resampled, not yet through the extractor
        self._next_extract_at = 0
        self._audio_rows: list[Float32Array] = []  # normalised 60 Hz frames not yet grouped
        self._audio_frames: list[Float32Array] = []  # per motion frame (2 x audio_dim), not yet settled
        self._first_unsettled = 0  # motion frame index of _audio_frames[0]
        self.late_words = 0  # words that arrived after some of their frames had settled
        self._encoder_inputs: list[Float32Array] = []  # settled frames not yet encoded
        self._encoder_state = model.initial_encoder_state
        self._encoded_frames = 0  # causal encoder outputs made
        self._encoded = np.zeros((model.cross_window - 1, model.d_model), np.float32)  # window tail
        self._encoded_start = -(model.cross_window - 1)  # frame index of _encoded[0]
        self._state = model.empty_state()
        self._previous_pose = model.start_pose.copy()  # see tools/export_onnx.start_pose
        self._keyframes = 0
        self._interpolator = KeyframeInterpolator(model.keyframe_interval)
        self._pending_keyframes: list[tuple[Float32Array, float]] = []  # (pose, gain), not yet framed
        self._frames: list[MotionFrame] = []
        self._frames_out = 0
        self._finished = False
        self._total_frames: int | None = None
        self._glide_keyframes = max(1, round(STYLE_GLIDE_S * self.fps / model.keyframe_interval))
        # The decoder was trained on fed-back poses with Gaussian noise (TrainConfig.input_noise);
        # feeding it the same keeps it off a fixed point in steady input (silence would freeze).
        self._pose_noise = model.input_noise
        self._noise_rng = np.random.default_rng([seed, 1])
        self._style = model.speaker_style(speaker, seed)
        self._style_from = self._style_to = self._style
        self._gain = self._gain_from = self._gain_to = self._check_gain(gain)
        self._glide_step = self._glide_keyframes
        self.speaker = speaker

    # ------------------------------------------------------------ input

    @staticmethod
    def _check_gain(gain: float) -> float:
        if not 0.0 <= gain <= MAX_GAIN:
            raise ValueError(f"gain must be within [0, {MAX_GAIN}]")
        return float(gain)

    def push_audio(self, samples: NDArray[np.floating]) -> None:
        """Mono float samples in [-1, 1] at ``input_rate_hz``."""
        if self._finished:
            raise RuntimeError("audio after finish")
        samples = np.asarray(samples, dtype=np.float32).ravel()
        self._input_samples += samples.size
        resampled = self._resampler.push(samples)
        self._model_samples += resampled.size
        self._pending_audio.append(resampled)
        # Features are computed a block at a time, the moment the next encoder block's
        # last audio frame becomes computable: no later than needed, and far fewer calls
        # than one per small client chunk (per-call overhead dominated).
        if self._model_samples >= self._next_extract_at:
            self._extract()

    def _extract(self) -> None:
        samples = np.concatenate(self._pending_audio) if self._pending_audio else np.zeros(0, np.float32)
        self._pending_audio = []
        self._add_audio_features(self._extractor.push(samples))
        per_block = self.model.keyframe_interval * self.model.audio_frames_per_motion_frame
        last = (self._extractor.frames_done // per_block + 1) * per_block - 1
        config = self.model.audio_config
        self._next_extract_at = int(config.centre(np.array([last]))[0]) + config.reach

    def push_words(self, words: Iterable[TimedWord]) -> None:
        """A batch of recognised words; a later batch revises the span it covers. A word
        that would fill frames already settled counts for nothing there: counted in
        ``late_words`` (the session tells its client)."""
        batch = list(words)
        for word in batch:
            first, stop = frame_span(word.start_s, word.end_s, self.fps)
            if first < self._first_unsettled and stop > first:
                self.late_words += 1
        self._words.insert(batch)

    def set_style(self, speaker: int | None = None, gain: float | None = None) -> None:
        """Change speaker and/or gain; both glide over STYLE_GLIDE_S from where they are."""
        self._style_from, self._gain_from = self._style, self._gain
        if speaker is not None or gain is None:
            self.speaker = speaker if speaker is not None else self.speaker
            self._style_to = self.model.speaker_style(self.speaker, self.seed)
        if gain is not None:
            self._gain_to = self._check_gain(gain)
        self._glide_step = 0

    def finish(self) -> None:
        """End of audio: pad with silence far enough for the last keyframe's look-ahead."""
        if self._finished:
            return
        self._finished = True
        self._total_frames = int(self._input_samples * self.fps // self.input_rate_hz)
        resampled = self._resampler.finish()
        self._model_samples += resampled.size
        self._pending_audio.append(resampled)
        self._extract()
        rate = self.model.audio_config.sample_rate_hz
        needed_frames = (self._total_frames // self.model.keyframe_interval + 2) * self.model.keyframe_interval
        needed_frames += self.model.lookahead_frames + 1
        have_frames = self._first_unsettled + len(self._audio_frames)
        pad_samples = max(0, int(np.ceil((needed_frames - have_frames) * rate / self.fps))) + self.model.audio_config.reach
        self._add_audio_features(self._extractor.push(np.zeros(pad_samples, np.float32)))
        self._add_audio_features(self._extractor.finish())

    def _add_audio_features(self, features: Float32Array) -> None:
        if not features.size:
            return
        per = self.model.audio_frames_per_motion_frame
        self._audio_rows.extend(self.model.normalise_audio(features))
        while len(self._audio_rows) >= per:
            self._audio_frames.append(np.concatenate(self._audio_rows[:per]))
            del self._audio_rows[:per]

    def _settle(self) -> None:
        """Move frames whose words can no longer change into the encoder input."""
        if not self._audio_frames:
            return
        heard_s = self._model_samples / self.model.audio_config.sample_rate_hz
        if self._finished:
            count = len(self._audio_frames)
        else:
            last_settled = int(np.floor((heard_s - self.words_wait_s) * self.fps)) - 1
            count = min(len(self._audio_frames), max(0, last_settled - self._first_unsettled + 1))
        if count == 0:
            return
        first = self._first_unsettled
        words = frame_word_indices(
            self._words.words_between(first / self.fps, (first + count) / self.fps), first, first + count, self.fps
        )
        for audio, word in zip(self._audio_frames[:count], words, strict=True):
            self._encoder_inputs.append(np.concatenate([audio, self._word_vector(word)]))
        del self._audio_frames[:count]
        self._first_unsettled += count
        self._words.forget_before(self._first_unsettled / self.fps - 1.0)

    def _word_vector(self, word: TimedWord | None) -> Float32Array:
        if word is None:
            return np.zeros(self.model.word_dim, np.float32)
        vector = self._word_cache.get(word.word)
        if vector is None:
            vector = self._word_cache[word.word] = self.word_vectors.vector(word.word)
            if len(self._word_cache) > 4096:
                self._word_cache.clear()
        return vector

    # ------------------------------------------------------------ model work

    def encoder_input(self) -> tuple[Float32Array, Float32Array] | None:
        """The next encoder block, ``(interval, in)``, with the encoder state before it;
        None until ``interval`` settled frames wait. Blocks run one after another (each
        needs the state the one before leaves) and across sessions in one call."""
        self._settle()
        interval = self.model.keyframe_interval
        if len(self._encoder_inputs) < interval:
            return None
        return np.stack(self._encoder_inputs[:interval]), self._encoder_state

    def accept_encoded(self, encoded: Float32Array, state: Float32Array) -> None:
        """The ``(interval, d)`` outputs and next state for the block ``encoder_input`` gave."""
        interval = self.model.keyframe_interval
        del self._encoder_inputs[:interval]
        self._encoder_state = state
        self._encoded = np.concatenate([self._encoded, encoded])
        self._encoded_frames += interval

    def decoder_input(self) -> DecoderInput | None:
        model = self.model
        end = self._keyframes * model.keyframe_interval + model.lookahead_frames
        if self._encoded_frames <= end or self._keyframes_needed_reached():
            return None
        first = end - model.cross_window + 1 - self._encoded_start
        memory = self._encoded[first : first + model.cross_window]
        previous = self._previous_pose
        if self._pose_noise > 0:  # as in training: the fed-back pose carries a little noise
            previous = (previous + self._pose_noise * self._noise_rng.standard_normal(previous.shape)).astype(np.float32)
        return DecoderInput(previous, self._current_style(), memory, self._state)

    def _keyframes_needed_reached(self) -> bool:
        if self._total_frames is None:
            return False
        needed = -(-max(self._total_frames - 1, 0) // self.model.keyframe_interval) + 1
        return self._keyframes >= needed

    def _glide(self) -> float:
        """How far the current speaker/gain change has come, 0 .. 1."""
        return min(1.0, self._glide_step / self._glide_keyframes)

    def _current_style(self) -> Float32Array:
        t = self._glide()
        return (self._style_from + t * (self._style_to - self._style_from)).astype(np.float32)

    def accept_decoded(self, pose: Float32Array, state: DecoderState) -> None:
        """The decoder's pose for the next keyframe. Its frames are made when taken
        (``take_frames``, or ``materialise_frames`` for many sessions at once)."""
        self._advance(pose, state)
        self._pending_keyframes.append((self._previous_pose, self._gain))

    def _next_gain(self) -> float:
        """The gain the next keyframe gets (the glide's next point)."""
        return self._gain_from + self._glide() * (self._gain_to - self._gain_from)

    def _advance(self, pose: Float32Array, state: DecoderState) -> None:
        """One keyframe's bookkeeping."""
        model = self.model
        self._style = self._current_style()
        self._gain = self._next_gain()
        self._glide_step += 1
        self._previous_pose = np.asarray(pose, np.float32)
        self._state = state
        self._keyframes += 1
        # Drop encoder outputs no later keyframe's window reaches.
        next_first = self._keyframes * model.keyframe_interval + model.lookahead_frames - model.cross_window + 1
        drop = max(0, next_first - self._encoded_start)
        self._encoded = self._encoded[drop:]
        self._encoded_start += drop

    def _emit(self, roots: NDArray[np.float64], rotations: NDArray[np.float64]) -> None:
        """Frames from interpolated roots (n, 3) and rotations (n, J, 4); every other
        joint keeps the layout's static translation (what ``MotionLayout.decode`` gives
        it). Nothing past the session's last frame."""
        layout = self.model.layout
        joint = layout.translation_joint
        for root, frame_rotations in zip(roots, rotations, strict=True):
            if self._total_frames is not None and self._frames_out >= self._total_frames:
                return
            translations = layout.static_translations.copy()
            translations[joint] = root
            seq = self._frames_out
            self._frames.append(MotionFrame(seq, seq / self.fps, translations, frame_rotations))
            self._frames_out += 1

    # ------------------------------------------------------------ output

    def take_frames(self) -> list[MotionFrame]:
        materialise_frames([self])
        frames, self._frames = self._frames, []
        return frames

    @property
    def frames_out(self) -> int:
        return self._frames_out

    @property
    def keyframes(self) -> int:
        return self._keyframes

    @property
    def input_samples(self) -> int:
        """Samples pushed so far, at the client's rate."""
        return self._input_samples

    @property
    def audio_seconds(self) -> float:
        return self._input_samples / self.input_rate_hz

    @property
    def done(self) -> bool:
        return (
            self._total_frames is not None
            and self._frames_out >= self._total_frames
            and not self._frames
            and not self._pending_keyframes
        )

    def run_until_blocked(self) -> None:
        """Run every encoder block and decoder step the input allows, batch of one."""
        while True:
            block = self.encoder_input()
            if block is not None:
                encoded, encoder_state = self.model.encode(block[0][None], block[1][None])
                self.accept_encoded(encoded[0], encoder_state[0])
                continue
            step = self.decoder_input()
            if step is None:
                return
            poses, (state,) = self.model.decode_steps(step.previous_pose[None], step.style[None], step.memory[None], [step.state])
            self.accept_decoded(poses[0], state)


def materialise_frames(pipelines: Sequence[SpeechPipeline]) -> None:
    """Frames for every keyframe decoded and not yet framed, across ``pipelines`` (one
    model): the poses are denormalised, turned into rotations and Slerped as one batch,
    whatever sessions and keyframes they come from (per-call numpy overhead, not
    arithmetic, is the cost of one keyframe). All of it is row-wise, so every session
    gets the numbers it would get alone; everything that can fail runs before any
    pipeline changes."""
    rows = [(p, pose, gain) for p in pipelines for pose, gain in p._pending_keyframes]
    if not rows:
        return
    model = rows[0][0].model
    gains = np.array([gain for _, _, gain in rows])
    motion = model.denormalise_motion(np.stack([pose for _, pose, _ in rows]))
    scaled = gains != 1.0
    if scaled.any():  # scale the pose's departure from the corpus's mean pose
        motion[scaled] = model.motion_mean + gains[scaled, None].astype(np.float32) * (motion[scaled] - model.motion_mean)
    translations, rotations = model.layout.decode(motion)
    root_joint = model.layout.translation_joint
    keys = [Keyframe(translations[r, root_joint], rotations[r]) for r in range(len(rows))]
    last: dict[int, Keyframe | None] = {}
    previous = []
    for (pipeline, _, _), key in zip(rows, keys, strict=True):
        previous.append(last.get(id(pipeline), pipeline._interpolator.previous))
        last[id(pipeline)] = key
    interpolated = interpolate_keyframes(previous, keys, model.keyframe_interval)
    for (pipeline, _, _), key, (roots, frame_rotations) in zip(rows, keys, interpolated, strict=True):
        pipeline._interpolator.advance(key, len(roots))
        pipeline._emit(roots, frame_rotations)
    for pipeline in {id(p): p for p, _, _ in rows}.values():
        pipeline._pending_keyframes = []
        if pipeline._keyframes_needed_reached() and pipeline._total_frames is not None:
            pipeline._emit(*pipeline._interpolator.finish(pipeline._total_frames))


def samples_needed_for_frame(model: OnnxGestureModel, frame: int, words_wait_s: float = 0.0) -> int:
    """How many model-rate samples must have arrived before frame ``frame`` can be made:
    its next keyframe, that keyframe's look-ahead, the encoder's block alignment, the
    audio features' analysis window and the words wait. The algorithmic latency of the
    frame is this instant minus the frame's own time."""
    interval = model.keyframe_interval
    keyframe = -(-frame // interval)
    encoded_needed = keyframe * interval + model.lookahead_frames + 1
    settled_needed = -(-encoded_needed // interval) * interval
    config = model.audio_config
    last_audio_frame = settled_needed * model.audio_frames_per_motion_frame - 1
    centre = int(np.round((last_audio_frame + 0.5) * config.sample_rate_hz / config.frame_rate_hz))
    words_samples = int(np.ceil(max(0.0, words_wait_s) * config.sample_rate_hz))
    by_words = int(np.ceil(settled_needed * config.sample_rate_hz / model.fps)) + words_samples
    return max(centre + config.reach, by_words)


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
) -> list[MotionFrame]:
    """A whole clip through the streaming pipeline, as a session would stream it (the
    same frames for the same inputs): what ``gesturestream generate`` and the
    evaluation's real-speech check run."""
    pipeline = SpeechPipeline(model, word_vectors, speaker=speaker, seed=seed, gain=gain, input_rate_hz=sample_rate_hz)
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
