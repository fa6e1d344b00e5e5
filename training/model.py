"""The gesture model (thesis chapter 4), made streamable. PyTorch; training and export only.

Shapes: T motion frames at 30 fps, K keyframes (one every ``keyframe_interval`` frames),
``encoder_input_dim`` = two stacked 60 Hz audio feature frames + one word vector per
motion frame.

* Feature-fusion encoder (4.1.3): a causal convolutional audio encoder and a causal TCN
  text encoder (4 levels, 32 channels), concatenated per frame, then projected. Both are
  *valid* convolutions: ``T_in`` input frames give ``T_in - encoder_context`` outputs,
  output ``j`` depending on inputs ``j - context .. j`` only. Streaming runs it on fixed
  blocks with the context in front; training pads the context with zeros in front, which
  is what a session sees at its start.
* Look-ahead: keyframe ``k`` (frame ``5k``) may see encoder outputs up to frame
  ``5k + lookahead_frames`` and cross-attends to the last ``cross_window`` of them.
* Speaker style (4.1.4): embedding -> mean, log-variance -> sampled style vector.
* Decoder (4.1.4): pre-norm Transformer over keyframes, self-attention bounded to the
  last ``self_window`` keyframes with ALiBi (relative linear) biases, so a step costs the
  same at any session length; the KV cache is a fixed-size rolling buffer. Token ``k`` is
  ``proj(previous keyframe pose) + proj(style)``, the previous pose of token 0 being the
  zero (mean) pose: the thesis's <bos>, which also carries the style.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gesturestream.training.config import ModelConfig
from gesturestream.training.discriminators import QualityDiscriminator, SemanticDiscriminator, contrastive_loss, keyframe_audio

__all__ = ["GestureModel", "QualityDiscriminator", "SemanticDiscriminator", "contrastive_loss", "keyframe_audio"]


def keyframe_count(frames: int, config: ModelConfig) -> int:
    """Keyframes a window of ``frames`` frames can train: keyframe k needs input up to
    frame ``5k + lookahead``."""
    return max(0, (frames - 1 - config.lookahead_frames) // config.keyframe_interval + 1)


class CausalConvStack(nn.Module):
    """Valid dilated convolutions (kernel 3, dilation 2^level) with residuals: a TCN."""

    def __init__(self, in_channels: int, channels: int, levels: int, dropout: float) -> None:
        super().__init__()
        self.inp = nn.Conv1d(in_channels, channels, 1)
        self.convs = nn.ModuleList(nn.Conv1d(channels, channels, 3, dilation=2**level) for level in range(levels))
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:  # (B, C_in, T) -> (B, C, T - context)
        x = self.inp(x)
        for conv in self.convs:
            y = self.dropout(F.gelu(conv(x)))
            x = x[:, :, x.shape[2] - y.shape[2] :] + y
        return x

    @property
    def state_frames(self) -> list[int]:
        """Frames of its input each level keeps between streaming steps (2 x dilation)."""
        return [2 * int(conv.dilation[0]) for conv in self.convs]  # type: ignore[index]

    def forward_stream(self, x: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """The same numbers as ``forward`` over a long input, ``n`` frames at a time,
        time-major: x (B, n, C_in), state (B, sum(state_frames), C): each level's last
        input frames, level 0 first -> (B, n, C), next state. Each level computes only
        its n new frames (``forward`` on a block recomputes the whole context), and as
        one matrix product over batch and time: each convolution's three taps side by
        side against its weights laid out to match (a per-sample convolution over five
        frames ran at a third of the speed)."""
        x = F.linear(x, self.inp.weight[:, :, 0], self.inp.bias)
        kept, start = [], 0
        for conv, width in zip(self.convs, self.state_frames, strict=True):
            assert isinstance(conv, nn.Conv1d)
            d = int(conv.dilation[0])
            full = torch.cat([state[:, start : start + width], x], dim=1)
            kept.append(full[:, -width:])
            # Slices counted from the ends (constants in the exported graph, not shape arithmetic).
            taps = torch.cat([full[:, : -2 * d], full[:, d:-d], full[:, 2 * d :]], dim=2)
            weight = conv.weight.permute(0, 2, 1).reshape(conv.out_channels, -1)  # [tap][in channel]
            x = x + self.dropout(F.gelu(F.linear(taps, weight, conv.bias)))
            start += width
        return x, torch.cat(kept, dim=1)


class FeatureFusionEncoder(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        audio_in = config.audio_dim * config.audio_frames_per_motion_frame
        self.audio = CausalConvStack(audio_in, config.audio_channels, config.encoder_levels, config.dropout)
        self.text = CausalConvStack(config.word_dim, config.text_channels, config.encoder_levels, config.dropout)
        self.out = nn.Linear(config.audio_channels + config.text_channels, config.d_model)

    def forward(self, features: Tensor) -> Tensor:
        """(B, T_in, encoder_input_dim) -> (B, T_in - context, d_model)."""
        audio_in = self.config.audio_dim * self.config.audio_frames_per_motion_frame
        x = features.transpose(1, 2)
        audio = self.audio(x[:, :audio_in])
        text = self.text(x[:, audio_in:])
        return self.out(torch.cat([audio, text], dim=1).transpose(1, 2))

    @property
    def state_channels(self) -> int:
        return self.config.audio_channels + self.config.text_channels

    def forward_stream(self, features: Tensor, state: Tensor) -> tuple[Tensor, Tensor]:
        """Streaming: features (B, n, in), state (B, context, audio + text channels)
        -> encoded (B, n, d), next state. Starting from ``initial_state`` it gives
        ``encode_window``'s numbers (a session's start: zeros in front)."""
        audio_in = self.config.audio_dim * self.config.audio_frames_per_motion_frame
        channels = self.config.audio_channels
        audio, audio_state = self.audio.forward_stream(features[:, :, :audio_in], state[:, :, :channels])
        text, text_state = self.text.forward_stream(features[:, :, audio_in:], state[:, :, channels:])
        return self.out(torch.cat([audio, text], dim=2)), torch.cat([audio_state, text_state], dim=2)

    def initial_state(self, batch: int = 1) -> Tensor:
        """The state after ``context`` zero frames: what zero padding in front gives.
        From any state, that many frames of input fill every level's kept frames."""
        context = self.config.encoder_context
        zeros = torch.zeros(batch, context, self.state_channels)
        _, state = self.forward_stream(torch.zeros(batch, context, self.config.encoder_input_dim), zeros)
        return state


class SpeakerStyle(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.embedding = nn.Embedding(config.speakers, config.speaker_embedding_dim)
        self.mean = nn.Linear(config.speaker_embedding_dim, config.style_dim)
        self.log_var = nn.Linear(config.speaker_embedding_dim, config.style_dim)

    def distribution(self, speaker: Tensor) -> tuple[Tensor, Tensor]:
        embedded = self.embedding(speaker)
        return self.mean(embedded), self.log_var(embedded).clamp(-8.0, 4.0)

    def forward(self, speaker: Tensor, noise: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean, log_var = self.distribution(speaker)
        return mean + torch.exp(0.5 * log_var) * noise, mean, log_var


def alibi_slopes(heads: int) -> Tensor:
    return torch.tensor([2.0 ** (-8.0 * (h + 1) / heads) for h in range(heads)])


def _attend(q: Tensor, k: Tensor, v: Tensor, bias: Tensor) -> Tensor:
    """q (..., Lq, dh), k/v (..., Lk, dh), bias broadcast to (..., Lq, Lk)."""
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1]) + bias
    return torch.softmax(scores, dim=-1) @ v


class DecoderLayer(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d = config.d_model
        self.config = config
        self.norm_self, self.norm_cross, self.norm_ff = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.self_out = nn.Linear(d, d)
        self.cross_q = nn.Linear(d, d)
        self.cross_kv = nn.Linear(d, 2 * d)
        self.cross_out = nn.Linear(d, d)
        self.ff = nn.Sequential(nn.Linear(d, config.ff_size), nn.GELU(), nn.Linear(config.ff_size, d))
        self.dropout = nn.Dropout(config.dropout)

    def _heads(self, x: Tensor) -> Tensor:  # (..., L, d) -> (..., H, L, dh)
        h = self.config.heads
        return x.reshape(*x.shape[:-1], h, self.config.head_dim).transpose(-2, -3)

    def _merge(self, x: Tensor) -> Tensor:  # (..., H, L, dh) -> (..., L, d)
        x = x.transpose(-2, -3)
        return x.reshape(*x.shape[:-2], self.config.d_model)

    def cross(self, x: Tensor, memory: Tensor) -> Tensor:
        """x (B, K, d) queries; memory (B, K, C, d): each keyframe's own encoder window."""
        q = self._heads(self.cross_q(self.norm_cross(x)).unsqueeze(2))  # (B, K, H, 1, dh)
        k, v = self.cross_kv(memory).chunk(2, dim=-1)
        attended = _attend(q, self._heads(k), self._heads(v), torch.zeros((), dtype=x.dtype))
        return self.dropout(self.cross_out(self._merge(attended).squeeze(2)))

    def forward_parallel(self, x: Tensor, memory: Tensor, self_bias: Tensor) -> Tensor:
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, dim=-1)
        attended = _attend(self._heads(q), self._heads(k), self._heads(v), self_bias)
        x = x + self.dropout(self.self_out(self._merge(attended)))
        x = x + self.cross(x, memory)
        return x + self.dropout(self.ff(self.norm_ff(x)))

    def _step_heads(self, x: Tensor, length: int = 1) -> Tensor:  # (B, length, d) -> (B, H, length, dh)
        # Shapes as Python ints (batch -1): the exported step gets one Reshape, not shape arithmetic.
        return x.reshape(-1, length, self.config.heads, self.config.head_dim).transpose(1, 2)

    def forward_step(
        self, x: Tensor, memory: Tensor, cache_k: Tensor, cache_v: Tensor, cache_bias: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, 1, d); memory (B, C, d); cache (B, H, W, dh); cache_bias (B, H, 1, W + 1).
        The numbers of ``forward_parallel`` for one token."""
        d = self.config.d_model
        q, k, v = self.qkv(self.norm_self(x)).chunk(3, dim=-1)
        keys = torch.cat([cache_k, self._step_heads(k)], dim=2)
        values = torch.cat([cache_v, self._step_heads(v)], dim=2)
        attended = _attend(self._step_heads(q), keys, values, cache_bias)
        x = x + self.self_out(attended.transpose(1, 2).reshape(-1, 1, d))
        cross_q = self._step_heads(self.cross_q(self.norm_cross(x)))
        cross_k, cross_v = self.cross_kv(memory).chunk(2, dim=-1)
        window = self.config.cross_window
        attended = _attend(
            cross_q, self._step_heads(cross_k, window), self._step_heads(cross_v, window), torch.zeros((), dtype=x.dtype)
        )
        x = x + self.cross_out(attended.transpose(1, 2).reshape(-1, 1, d))
        x = x + self.ff(self.norm_ff(x))
        return x, keys[:, :, 1:], values[:, :, 1:]


NEG_INF = -1e9


class MotionDecoder(nn.Module):
    slopes: Tensor
    layers: nn.ModuleList

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.pose_in = nn.Linear(config.motion_dim, config.d_model)
        self.style_in = nn.Linear(config.style_dim, config.d_model)
        self.layers = nn.ModuleList(DecoderLayer(config) for _ in range(config.layers))
        self.norm = nn.LayerNorm(config.d_model)
        self.pose_out = nn.Linear(config.d_model, config.motion_dim)
        if config.pose_tokens:  # ModelConfig.pose_tokens: the token's logits, and its pose's offset in the state
            self.token_out = nn.Linear(config.d_model, config.pose_tokens)
            self.token_in = nn.Embedding(config.pose_tokens, config.d_model)
        self.register_buffer("slopes", alibi_slopes(config.heads), persistent=False)

    def pose_from_hidden(self, hidden: Tensor, tokens: Tensor | None = None, token_noise: Tensor | None = None) -> Tensor:
        """The pose ``pose_out`` reads from the decoder's state (..., d); with pose tokens,
        from the state and a token: ``tokens`` given (teacher forcing), or drawn as the
        argmax of the logits plus ``token_noise`` (Gumbel noise, (..., pose_tokens);
        None: drawn here from torch's generator)."""
        if not self.config.pose_tokens:
            return self.pose_out(hidden)
        if tokens is None:
            logits = self.token_out(hidden)
            noise = gumbel_noise(logits.shape, logits) if token_noise is None else token_noise
            tokens = torch.argmax(logits + noise, dim=-1)
        return self.pose_out(hidden + self.token_in(tokens))

    def parallel_bias(self, keyframes: int) -> Tensor:
        """(H, K, K): ALiBi over the last ``self_window`` keyframes, causal."""
        position = torch.arange(keyframes)
        distance = (position[:, None] - position[None, :]).to(self.slopes.dtype)
        allowed = (distance >= 0) & (distance <= self.config.self_window)
        bias = -self.slopes[:, None, None] * distance[None]
        return torch.where(allowed[None], bias, torch.full_like(bias, NEG_INF))

    def hidden_parallel(self, previous_poses: Tensor, style: Tensor, memory: Tensor) -> Tensor:
        """Teacher forcing. previous_poses (B, K, motion_dim): the pose before each
        keyframe (zeros for the first); style (B, S); memory (B, K, C, d) -> the
        normalised last hidden state (B, K, d) that ``pose_out`` reads."""
        x = self.pose_in(previous_poses) + self.style_in(style)[:, None]
        bias = self.parallel_bias(x.shape[1])
        for layer in self.layers:
            assert isinstance(layer, DecoderLayer)
            x = layer.forward_parallel(x, memory, bias)
        return self.norm(x)

    def forward_parallel(
        self,
        previous_poses: Tensor,
        style: Tensor,
        memory: Tensor,
        tokens: Tensor | None = None,
        token_noise: Tensor | None = None,
    ) -> Tensor:
        """(B, K, motion_dim) keyframe poses; arguments as ``hidden_parallel`` and ``pose_from_hidden``."""
        return self.pose_from_hidden(self.hidden_parallel(previous_poses, style, memory), tokens, token_noise)

    def step_bias(self, cache_valid: Tensor) -> Tensor:
        """cache_valid (B, W) of 0/1, oldest first -> (B, H, 1, W + 1) bias."""
        window = self.config.self_window
        distance = torch.arange(window, -1, -1, dtype=self.slopes.dtype)  # W .. 0
        valid = torch.cat([cache_valid, torch.ones_like(cache_valid[:, :1])], dim=1)  # (B, W + 1)
        bias = -self.slopes[None, :, None] * distance[None, None, :]  # (1, H, W + 1)
        masked = (1.0 - valid)[:, None, :] * NEG_INF
        return (bias + masked)[:, :, None, :]

    def forward_step(
        self,
        previous_pose: Tensor,
        style: Tensor,
        memory: Tensor,
        cache_k: Tensor,
        cache_v: Tensor,
        cache_valid: Tensor,
        token_noise: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One keyframe. previous_pose (B, motion_dim), style (B, S), memory (B, C, d),
        cache_k/v (layers, B, H, W, dh), cache_valid (B, W), with pose tokens the draw's
        Gumbel noise (B, pose_tokens) -> pose, caches, valid."""
        x = (self.pose_in(previous_pose) + self.style_in(style))[:, None]
        bias = self.step_bias(cache_valid)
        new_k, new_v = [], []
        for index, layer in enumerate(self.layers):
            assert isinstance(layer, DecoderLayer)
            x, k, v = layer.forward_step(x, memory, cache_k[index], cache_v[index], bias)
            new_k.append(k)
            new_v.append(v)
        pose = self.pose_from_hidden(self.norm(x)[:, 0], token_noise=token_noise)
        valid = torch.cat([cache_valid[:, 1:], torch.ones_like(cache_valid[:, :1])], dim=1)
        return pose, torch.stack(new_k), torch.stack(new_v), valid

    def empty_cache(self, batch: int) -> tuple[Tensor, Tensor, Tensor]:
        c = self.config
        shape = (c.layers, batch, c.heads, c.self_window, c.head_dim)
        return torch.zeros(shape), torch.zeros(shape), torch.zeros(batch, c.self_window)


class GestureModel(nn.Module):
    """Generator: encoder + style + decoder."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = FeatureFusionEncoder(config)
        self.style = SpeakerStyle(config)
        self.decoder = MotionDecoder(config)

    def encode_window(self, features: Tensor) -> Tensor:
        """(B, T, in) -> (B, T, d): causal outputs, zero context in front (a session's start)."""
        padded = F.pad(features, (0, 0, self.config.encoder_context, 0))
        return self.encoder(padded)

    def keyframe_memory(self, encoded: Tensor, keyframes: int) -> Tensor:
        """(B, T, d) -> (B, K, C, d): for keyframe k, encoder frames
        ``5k + L - C + 1 .. 5k + L`` (zeros before frame 0)."""
        c = self.config
        padded = F.pad(encoded, (0, 0, c.cross_window - 1, 0))
        ends = torch.arange(keyframes) * c.keyframe_interval + c.lookahead_frames  # in unpadded frames
        index = ends[:, None] + torch.arange(c.cross_window)[None, :]  # padded index of start..end
        return padded[:, index]

    def forward(
        self, features: Tensor, speaker: Tensor, style_noise: Tensor, previous_poses: Tensor, tokens: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """features (B, T, in); previous_poses (B, K, motion_dim) -> keyframe poses (B, K, motion_dim),
        style mean, style log-variance, and the decoder's last hidden state (B, K, d) for
        training's auxiliary heads. With pose tokens: ``tokens`` (B, K) the poses' tokens
        (teacher forcing), None: drawn."""
        encoded = self.encode_window(features)
        memory = self.keyframe_memory(encoded, previous_poses.shape[1])
        style, mean, log_var = self.style(speaker, style_noise)
        hidden = self.decoder.hidden_parallel(previous_poses, style, memory)
        return self.decoder.pose_from_hidden(hidden, tokens), mean, log_var, hidden


def interpolate_keyframes(keyframes: Tensor, interval: int) -> Tensor:
    """(B, K, D) -> (B, (K - 1) * interval + 1, D): linear in between (6D and root);
    differentiable stand-in for the Slerp the server applies."""
    t = torch.arange(interval, dtype=keyframes.dtype, device=keyframes.device) / interval
    start, end = keyframes[:, :-1, None], keyframes[:, 1:, None]
    between = start + t[None, None, :, None] * (end - start)
    frames = between.reshape(keyframes.shape[0], -1, keyframes.shape[2])
    return torch.cat([frames, keyframes[:, -1:]], dim=1)


def kl_to_standard_normal(mean: Tensor, log_var: Tensor) -> Tensor:
    return (-0.5 * (1 + log_var - mean**2 - log_var.exp()).sum(dim=-1)).mean()


def gumbel_noise(shape: tuple[int, ...] | torch.Size, like: Tensor, generator: torch.Generator | None = None) -> Tensor:
    """-log(-log U), U uniform in (0, 1): argmax(logits + this) draws from softmax(logits)."""
    uniform = torch.rand(shape, generator=generator, dtype=like.dtype, device=like.device).clamp(1e-12, 1 - 1e-7)
    return -torch.log(-torch.log(uniform))


@torch.no_grad()
def generate_keyframes(
    model: GestureModel, features: Tensor, style: Tensor, keyframes: int, token_noise: Tensor | None = None
) -> Tensor:
    """Free-running generation with the step decoder, as the server runs it:
    features (B, T, in) for the whole clip, style (B, S) -> (B, K, motion_dim). With
    pose tokens, ``token_noise`` (B, K, pose_tokens) is each step's draw (None: torch's)."""
    config = model.config
    encoded = model.encode_window(features)
    memory = model.keyframe_memory(encoded, keyframes)
    cache_k, cache_v, valid = model.decoder.empty_cache(features.shape[0])
    cache_k, cache_v, valid = cache_k.to(features), cache_v.to(features), valid.to(features)
    pose = torch.zeros(features.shape[0], config.motion_dim, dtype=features.dtype, device=features.device)
    poses = []
    for k in range(keyframes):
        noise = None if token_noise is None else token_noise[:, k]
        pose, cache_k, cache_v, valid = model.decoder.forward_step(pose, style, memory[:, k], cache_k, cache_v, valid, noise)
        poses.append(pose)
    return torch.stack(poses, dim=1)
