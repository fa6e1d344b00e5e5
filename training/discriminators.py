"""The two discriminators of the thesis's training (4.1.5): the quality discriminator
(real or generated keyframe sequences) and the siamese semantic discriminator (does this
motion go with this audio), with the audio each keyframe carries and the contrastive
loss. PyTorch; training only (not exported)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gesturestream.training.config import ModelConfig


class _SequenceEncoder(nn.Module):
    """Linear in, one Transformer encoder layer, global average pooling."""

    def __init__(self, in_dim: int, d: int, dropout: float) -> None:
        super().__init__()
        self.inp = nn.Linear(in_dim, d)
        self.layer = nn.TransformerEncoderLayer(d, 4, 2 * d, dropout, batch_first=True, norm_first=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.layer(self.inp(x)).mean(dim=1)


class QualityDiscriminator(nn.Module):
    """Two branches (pose, velocity), pooled and joined: a logit for 'real' (4.1.5).
    It reads keyframe sequences: the frames between keyframes are their interpolation
    for real and generated motion alike, so the keyframes carry all the information.

    With ``audio_dim`` (``train --conditional-quality 1``; not the thesis's) each
    keyframe also carries a small projection of its own audio, aligned in time, so the
    discriminator can tell motion in a pause from motion in speech: an unconditioned one
    rewards any lively motion, and the generators it trained moved as much in pauses as
    in speech (docs/results/experiments/README.md, session 20)."""

    AUDIO_SUMMARY = 16

    def __init__(self, motion_dim: int, d: int = 96, dropout: float = 0.1, audio_dim: int = 0) -> None:
        super().__init__()
        self.audio = nn.Linear(audio_dim, self.AUDIO_SUMMARY) if audio_dim else None
        extra = self.AUDIO_SUMMARY if audio_dim else 0
        self.pose = _SequenceEncoder(motion_dim + extra, d, dropout)
        self.velocity = _SequenceEncoder(motion_dim + extra, d, dropout)
        self.out = nn.Linear(2 * d, 1)

    def forward(self, keyframes: Tensor, audio: Tensor | None = None) -> Tensor:  # (B, K, D) [, (B, K, A)] -> (B,)
        pose, velocity = keyframes[:, 1:], keyframes[:, 1:] - keyframes[:, :-1]
        if self.audio is not None:
            if audio is None:
                raise ValueError("a conditional quality discriminator needs the keyframes' audio")
            summary = self.audio(audio[:, 1:])
            pose, velocity = torch.cat([pose, summary], dim=-1), torch.cat([velocity, summary], dim=-1)
        return self.out(torch.cat([self.pose(pose), self.velocity(velocity)], dim=1))[:, 0]


class SemanticDiscriminator(nn.Module):
    """Siamese audio and motion encoders into one space (4.1.5, fig. 4.7): the shared
    Transformer layer extracts both. Per keyframe: the audio of its ``interval`` frames
    stacked, and the keyframe pose with its velocity."""

    def __init__(self, audio_dim: int, motion_dim: int, d: int = 96, embedding: int = 64, dropout: float = 0.1) -> None:
        super().__init__()
        self.audio_in = nn.Linear(audio_dim, d)
        self.motion_in = nn.Linear(2 * motion_dim, d)  # pose and velocity
        self.shared = nn.TransformerEncoderLayer(d, 4, 2 * d, dropout, batch_first=True, norm_first=True)
        self.out = nn.Linear(d, embedding)

    def _embed(self, x: Tensor) -> Tensor:
        return F.normalize(self.out(self.shared(x).mean(dim=1)), dim=-1)

    def embed_audio(self, audio: Tensor) -> Tensor:
        return self._embed(self.audio_in(audio))

    def embed_motion(self, keyframes: Tensor) -> Tensor:
        velocity = torch.cat([torch.zeros_like(keyframes[:, :1]), keyframes[:, 1:] - keyframes[:, :-1]], dim=1)
        return self._embed(self.motion_in(torch.cat([keyframes, velocity], dim=-1)))

    def distance(self, audio: Tensor, keyframes: Tensor) -> Tensor:
        return torch.linalg.vector_norm(self.embed_audio(audio) - self.embed_motion(keyframes), dim=-1)


def keyframe_audio(features: Tensor, config: ModelConfig, keyframes: int) -> Tensor:
    """(B, T, in) -> (B, K, interval * stacked audio): the audio of frames 5k .. 5k + 4."""
    stacked = features[..., : config.audio_dim * config.audio_frames_per_motion_frame]
    needed = keyframes * config.keyframe_interval
    if stacked.shape[1] < needed:
        stacked = F.pad(stacked, (0, 0, 0, needed - stacked.shape[1]))
    return stacked[:, :needed].reshape(stacked.shape[0], keyframes, -1)


def contrastive_loss(distance: Tensor, similar: Tensor, margin: float) -> Tensor:
    """Eq. 4.10: y d^2 + (1 - y) max(margin - d, 0)^2."""
    return (similar * distance**2 + (1 - similar) * F.relu(margin - distance) ** 2).mean()
