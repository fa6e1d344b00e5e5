"""The exported gesture model on onnxruntime: loaded once, shared by every session.

``OnnxGestureModel.load(directory)`` opens ``encoder.onnx`` and ``decoder_step.onnx``
(written by ``tools/export_onnx.py``), reads the metadata both carry under the key
``gesturestream`` and refuses a model whose files disagree, whose format it does not
know, or whose graph inputs do not have the shapes the metadata promises. Sessions run
one intra-op thread each: results do not depend on thread scheduling, and the server's
inference scheduler owns the parallelism. Holds no per-session state.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gesturestream.models.motion.features import MotionLayout
from gesturestream.models.motion.stance import LegRig, StanceConfig
from gesturestream.models.speech.audio_features import AudioFeatureConfig, mel_basis_for_features
from gesturestream.models.speech.voice_pacing import VoicePacingConfig

DEFAULT_MODEL_DIR = Path(__file__).parents[1] / "default"
MODEL_FORMAT = "gesturestream-onnx"
MODEL_FORMAT_VERSION = 2  # 2: streaming encoder step with explicit state
Float32Array = NDArray[np.float32]


class ModelLoadError(Exception):
    pass


@dataclass(frozen=True)
class DecoderState:
    """One session's decoder KV cache: (layers, H, W, dh) each, and (W,) validity."""

    cache_k: Float32Array
    cache_v: Float32Array
    cache_valid: Float32Array


class TokenDraws:
    """One session's Gumbel noise for its pose-token draws, one row per keyframe, from
    its seed: argmax(logits + noise) draws a token with softmax(logits)'s chances."""

    def __init__(self, tokens: int, seed: int, temperature: float = 1.0, hold_keyframes: int = 1) -> None:
        self._rng = np.random.default_rng([seed, 2])  # [seed, 1]: the fed-back pose's noise
        self.tokens = tokens
        self.temperature = temperature  # argmax(logits + T g): a draw at temperature T
        # Fresh noise every hold_keyframes: in between, the token changes only where the
        # logits do (the voice, the history), not with each keyframe's noise (jitter).
        self.hold_keyframes = max(1, hold_keyframes)
        self._held: Float32Array | None = None
        self._left = 0

    def next(self) -> Float32Array:
        if self._left == 0:
            uniform = self._rng.uniform(1e-12, 1.0 - 1e-7, self.tokens)
            self._held = (self.temperature * -np.log(-np.log(uniform))).astype(np.float32)
            self._left = self.hold_keyframes
        self._left -= 1
        assert self._held is not None
        return self._held

    def rows(self, count: int) -> Float32Array:
        """The next ``count`` keyframes' draws, (count, tokens)."""
        return np.stack([self.next() for _ in range(count)]) if count else np.zeros((0, self.tokens), np.float32)


class OnnxGestureModel:
    def __init__(self, directory: Path, meta: dict[str, Any], encoder: Any, decoder: Any) -> None:
        self.directory = directory
        self.meta = meta
        self._encoder = encoder
        self._decoder = decoder
        config = meta["model_config"]
        self.fps = float(meta["fps"])
        self.keyframe_interval = int(meta["keyframe_interval"])
        self.lookahead_frames = int(meta["lookahead_frames"])
        self.encoder_context = int(meta["encoder_context"])
        self.encoder_input_dim = int(meta["encoder_input_dim"])
        self.cross_window = int(meta["cross_window"])
        _, state_frames, state_channels = meta["encoder_state_shape"]
        self.encoder_state_shape = (int(state_frames), int(state_channels))
        self.motion_dim = int(config["motion_dim"])
        self.style_dim = int(config["style_dim"])
        self.d_model = int(config["d_model"])
        self.audio_dim = int(config["audio_dim"])
        self.audio_frames_per_motion_frame = int(config["audio_frames_per_motion_frame"])
        self.word_dim = int(config["word_dim"])
        # Pose tokens (training/config.ModelConfig.pose_tokens): each decoder step draws
        # its pose's token as argmax(logits + the Gumbel noise it is given); 0: none.
        self.pose_tokens = int(config.get("pose_tokens", 0))
        # Gumbel noise times T draws at temperature T (argmax(logits / T + g) = argmax(logits + T g)).
        self.token_temperature = float(meta.get("token_temperature", 1.0))
        # A draw's noise held this many keyframes: the choice stands while the logits allow.
        self.token_hold_keyframes = int(meta.get("token_hold_keyframes", 1))
        # The arms' pace from the voice (models/speech/voice_pacing.py); None: poses as decoded.
        try:
            self.voice_pacing = VoicePacingConfig.from_dict(meta["voice_pacing"]) if "voice_pacing" in meta else None
        except (TypeError, ValueError) as error:
            raise ModelLoadError(f"{directory}: voice_pacing: {error}") from error
        layers, _, heads, window, head_dim = meta["cache_shape"]
        self.cache_shape = (int(layers), int(heads), int(window), int(head_dim))
        self.layout = MotionLayout.from_dict(meta["layout"])
        # The feet planted and the weight shifting (models/motion/stance.py); None: legs as decoded.
        self.stance: StanceConfig | None = None
        self.leg_rig: LegRig | None = None
        if "stance" in meta:
            try:
                self.stance = StanceConfig.from_dict(meta["stance"])
                skeleton = self.layout.skeleton
                self.leg_rig = LegRig.of(
                    skeleton.names, skeleton.parents, self.layout.translation_joint, self.layout.static_translations
                )
            except (TypeError, ValueError) as error:
                raise ModelLoadError(f"{directory}: stance: {error}") from error
        self.audio_config = AudioFeatureConfig(**meta["audio_features"])
        norm = meta["normalisation"]
        self.normalisation = norm["kind"]
        self.motion_mean = np.asarray(norm["motion"]["mean"], np.float32)
        self.motion_std = np.asarray(norm["motion"]["std"], np.float32)
        self.motion_max = np.asarray(norm["motion"]["max"], np.float32)
        self.audio_mean = np.asarray(norm["audio"]["mean"], np.float32)
        self.audio_std = np.asarray(norm["audio"]["std"], np.float32)
        self.start_pose = np.asarray(meta.get("start_pose", np.zeros(self.motion_dim)), np.float32)
        trained_noise = float(meta.get("training", {}).get("train_config", {}).get("input_noise", 0.0))
        self.input_noise = float(meta.get("inference_noise", trained_noise))
        speakers = meta["speakers"]
        self.speaker_count = int(speakers["count"])
        self._style_mean = np.asarray(speakers["style_mean"], np.float32)
        self._style_std = np.asarray(speakers["style_std"], np.float32)
        self._neutral_mean = np.asarray(speakers["neutral_mean"], np.float32)
        self._neutral_std = np.asarray(speakers["neutral_std"], np.float32)

    @classmethod
    def load(cls, directory: Path = DEFAULT_MODEL_DIR) -> OnnxGestureModel:
        import onnxruntime as ort

        directory = Path(directory)
        sessions, metas = [], []
        for name in ("encoder.onnx", "decoder_step.onnx"):
            path = directory / name
            if not path.exists():
                raise ModelLoadError(f"{path}: missing (export one with tools/export_onnx.py)")
            options = ort.SessionOptions()
            options.intra_op_num_threads = 1
            options.inter_op_num_threads = 1
            options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            text = session.get_modelmeta().custom_metadata_map.get("gesturestream")
            if text is None:
                raise ModelLoadError(f"{path}: no gesturestream metadata")
            sessions.append(session)
            metas.append(json.loads(text))
        if metas[0] != metas[1]:
            raise ModelLoadError(f"{directory}: encoder and decoder metadata differ (mixed exports)")
        meta = metas[0]
        if meta.get("format") != MODEL_FORMAT or meta.get("format_version") != MODEL_FORMAT_VERSION:
            raise ModelLoadError(f"{directory}: model format {meta.get('format')} v{meta.get('format_version')} unknown")
        model = cls(directory, meta, sessions[0], sessions[1])
        model._check_graphs()
        return model

    def _check_graphs(self) -> None:
        self._check_inputs(
            "encoder",
            self._encoder,
            {"features": [self.keyframe_interval, self.encoder_input_dim], "encoder_state": list(self.encoder_state_shape)},
        )
        layers, heads, window, head_dim = self.cache_shape
        expected = {  # the fixed dimensions of each input; batch is symbolic
            "previous_pose": [self.motion_dim],
            "style": [self.style_dim],
            "memory": [self.cross_window, self.d_model],
            "cache_k": [layers, heads, window, head_dim],
            "cache_v": [layers, heads, window, head_dim],
            "cache_valid": [window],
        }
        if self.pose_tokens:
            expected["token_noise"] = [self.pose_tokens]
        self._check_inputs("decoder", self._decoder, expected)
        if self.layout.dim != self.motion_dim:
            raise ModelLoadError(f"layout has {self.layout.dim} dims, the model {self.motion_dim}")
        pacing = self.voice_pacing
        if pacing is not None:
            # Its loudness must exist before a frame is made: within the look-ahead, no added latency.
            if pacing.reach_frames > self.lookahead_frames:
                raise ModelLoadError(
                    f"voice pacing reaches {pacing.reach_frames} frames ahead, the look-ahead {self.lookahead_frames}"
                )
            unknown = sorted(set(pacing.joints) - set(self.layout.skeleton.names))
            if unknown:
                raise ModelLoadError(f"voice pacing joints not in the skeleton: {unknown}")

    @staticmethod
    def _check_inputs(graph: str, session: Any, expected: dict[str, list[int]]) -> None:
        inputs = {i.name: i.shape for i in session.get_inputs()}
        if set(inputs) != set(expected):
            raise ModelLoadError(f"{graph} inputs are {sorted(inputs)}, format v{MODEL_FORMAT_VERSION} has {sorted(expected)}")
        for name, fixed in expected.items():
            shape = inputs[name]
            if [s for s in shape if isinstance(s, int)] != fixed:
                raise ModelLoadError(f"{graph} input {name} has shape {shape}, the metadata implies {fixed} + batch")

    # ------------------------------------------------------------ shared tables

    def warm_up(self) -> None:
        """Pay the first-use costs (librosa's filterbank, soxr's import, onnxruntime's
        first runs) at load, not in the first session's start (~0.9 s measured)."""
        from gesturestream.models.speech.audio_features import StreamingResampler

        _ = self.mel_basis_t64
        StreamingResampler(22050, self.audio_config.sample_rate_hz).push(np.zeros(64, np.float32))
        _ = self.initial_encoder_state
        state = self.empty_state()
        self.decode_steps(
            np.zeros((1, self.motion_dim), np.float32),
            np.zeros((1, self.style_dim), np.float32),
            np.zeros((1, self.cross_window, self.d_model), np.float32),
            [state],
        )

    @cached_property
    def mel_basis_t64(self) -> NDArray[np.float64]:
        return mel_basis_for_features(self.audio_config)

    @cached_property
    def initial_encoder_state(self) -> Float32Array:
        """(context, channels): the encoder's state after ``context`` zero frames, the
        zero padding a session starts with (training pads the same; from any state that
        many frames fill every level, so the start state does not matter)."""
        steps = -(-self.encoder_context // self.keyframe_interval)  # at least context frames
        zeros = np.zeros((1, self.keyframe_interval, self.encoder_input_dim), np.float32)
        state = np.zeros((1, *self.encoder_state_shape), np.float32)
        for _ in range(steps):
            _, state = self.encode(zeros, state)
        return state[0]

    @property
    def version(self) -> str:
        return str(self.meta["model_version"])

    def speaker_style(self, speaker: int | None, seed: int) -> Float32Array:
        """The style vector for a speaker id: mean + std * N(0, 1) noise from ``seed``.
        An unknown speaker (None, or an id the model was not trained on) gets the
        neutral style: the average of the trained speakers' distributions."""
        if speaker is not None and 0 <= speaker < self.speaker_count:
            mean, std = self._style_mean[speaker], self._style_std[speaker]
        else:
            mean, std = self._neutral_mean, self._neutral_std
        noise = np.random.default_rng(seed).standard_normal(self.style_dim).astype(np.float32)
        return (mean + std * noise).astype(np.float32)

    def knows_speaker(self, speaker: int | None) -> bool:
        return speaker is not None and 0 <= speaker < self.speaker_count

    def normalise_audio(self, features: Float32Array) -> Float32Array:
        return ((features - self.audio_mean) / self.audio_std).astype(np.float32)

    def denormalise_motion(self, motion: Float32Array) -> Float32Array:
        motion = np.asarray(motion, dtype=np.float32)
        if self.normalisation == "zscore":
            return motion * self.motion_std + self.motion_mean
        result = motion.copy()
        result[..., :3] = motion[..., :3] * (self.motion_max[:3] - self.motion_mean[:3] + 1e-8) + self.motion_mean[:3]
        return result

    def empty_state(self) -> DecoderState:
        layers, heads, window, head_dim = self.cache_shape
        zeros = np.zeros((layers, heads, window, head_dim), np.float32)
        return DecoderState(zeros, zeros.copy(), np.zeros(window, np.float32))

    # ------------------------------------------------------------ inference (batched)

    def encode(self, features: Float32Array, state: Float32Array) -> tuple[Float32Array, Float32Array]:
        """One streaming step for B sessions: (B, interval, in), (B, context, channels)
        -> encoded (B, interval, d), next state."""
        encoded, next_state = self._encoder.run(
            None,
            {
                "features": np.ascontiguousarray(features, dtype=np.float32),
                "encoder_state": np.ascontiguousarray(state, dtype=np.float32),
            },
        )
        return encoded, next_state

    def encode_clip(self, features: Float32Array) -> Float32Array:
        """(T, in), T a multiple of the interval -> (T, d): the clip stepped through the
        encoder from a session's start state, block by block as sessions run it."""
        interval = self.keyframe_interval
        state = self.initial_encoder_state[None]
        encoded = []
        for start in range(0, features.shape[0], interval):
            out, state = self.encode(features[None, start : start + interval], state)
            encoded.append(out[0])
        return np.concatenate(encoded) if encoded else np.zeros((0, self.d_model), np.float32)

    def decode_steps(
        self,
        previous_pose: Float32Array,
        style: Float32Array,
        memory: Float32Array,
        states: list[DecoderState],
        token_noise: Float32Array | None = None,
    ) -> tuple[Float32Array, list[DecoderState]]:
        """One keyframe for each of B sessions: (B, D), (B, S), (B, C, d) -> poses (B, D).
        A model with pose tokens draws with ``token_noise`` (B, pose_tokens), each
        session's own (``TokenDraws``); None: no noise, the likeliest token."""
        cache_k = np.stack([s.cache_k for s in states], axis=1)
        cache_v = np.stack([s.cache_v for s in states], axis=1)
        valid = np.stack([s.cache_valid for s in states])
        inputs = {
            "previous_pose": np.ascontiguousarray(previous_pose, dtype=np.float32),
            "style": np.ascontiguousarray(style, dtype=np.float32),
            "memory": np.ascontiguousarray(memory, dtype=np.float32),
            "cache_k": cache_k,
            "cache_v": cache_v,
            "cache_valid": valid,
        }
        if self.pose_tokens:
            noise = np.zeros((len(states), self.pose_tokens), np.float32) if token_noise is None else token_noise
            inputs["token_noise"] = np.ascontiguousarray(noise, dtype=np.float32)
        pose, next_k, next_v, next_valid = self._decoder.run(None, inputs)
        return pose, [DecoderState(next_k[:, b], next_v[:, b], next_valid[b]) for b in range(len(states))]

    def token_draws(self, seed: int) -> TokenDraws | None:
        """A session's stream of pose-token noise from its seed (None: the model has no tokens)."""
        if not self.pose_tokens:
            return None
        return TokenDraws(self.pose_tokens, seed, self.token_temperature, self.token_hold_keyframes)

    def generate_keyframes(
        self,
        features: Float32Array,
        style: Float32Array,
        start_pose: Float32Array | None = None,
        follow: Float32Array | None = None,
        seed: int = 0,
        token_noise: Float32Array | None = None,
    ) -> Float32Array:
        """Offline reference (export parity, evaluation): the whole clip (T, in) through the
        encoder, then every keyframe stepped, without the pipeline's input noise.
        (T, in), (S,) -> (K, D) normalised; the first step starts from ``start_pose``
        (default: the model's, as sessions do). ``follow`` (K, D): poses fed back in
        place of its own (step k sees ``follow[k - 1]``; the cache stays its own), so
        export parity can step along PyTorch's trajectory. With pose tokens, each step
        draws with ``token_noise[k]`` (K, pose_tokens), or else from ``seed``'s stream as
        a session with that seed does."""
        interval = self.keyframe_interval
        whole = -(-features.shape[0] // interval) * interval  # zeros after the end: outputs there are unused
        padded = np.concatenate([features, np.zeros((whole - features.shape[0], features.shape[1]), np.float32)])
        encoded = np.concatenate([np.zeros((self.cross_window - 1, self.d_model), np.float32), self.encode_clip(padded)])
        count = (features.shape[0] - 1 - self.lookahead_frames) // self.keyframe_interval + 1
        state = self.empty_state()
        pose = (self.start_pose if start_pose is None else np.asarray(start_pose, np.float32))[None]
        poses = []
        if token_noise is None and (draws := self.token_draws(seed)) is not None:
            token_noise = draws.rows(count)
        for k in range(count):
            end = k * self.keyframe_interval + self.lookahead_frames  # in unpadded frames
            memory = encoded[end : end + self.cross_window][None]
            noise = None if token_noise is None else token_noise[k : k + 1]
            pose, (state,) = self.decode_steps(pose, style[None], memory, [state], noise)
            poses.append(pose[0])
            if follow is not None:
                pose = np.asarray(follow[k : k + 1], np.float32)
        return np.stack(poses)
