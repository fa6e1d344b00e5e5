"""What the decoder is trained against and fed, beside the losses in train.py: the
keyframes of a crop, their second differences, a per-keyframe weighted error, the
fed-back poses of scheduled sampling, and the pose tokens (the clustered arm poses a
token decoder draws from, ``train --pose-tokens K``). PyTorch; training only."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from torch import Tensor

from gesturestream.training.config import ModelConfig


def keyframes_of(motion: Tensor, config: ModelConfig, count: int) -> Tensor:
    return motion[:, : (count - 1) * config.keyframe_interval + 1 : config.keyframe_interval]


def second_difference(keyframes: Tensor) -> Tensor:
    return keyframes[:, 2:] - 2 * keyframes[:, 1:-1] + keyframes[:, :-2]


def weighted_mse(predicted: Tensor, target: Tensor, weight: Tensor) -> Tensor:
    """Mean squared error with a weight per keyframe (B, K), normalised by the weights:
    equal to F.mse_loss where every weight is 1."""
    error = ((predicted - target) ** 2).mean(dim=-1)
    return (weight * error).sum() / weight.sum()


def previous_keyframes(keyframes: Tensor) -> Tensor:
    return torch.cat([torch.zeros_like(keyframes[:, :1]), keyframes[:, :-1]], dim=1)


def scheduled_sampling_inputs(
    decode: Callable[[Tensor], Tensor], target: Tensor, choose_tokens: Callable[[], Tensor], passes: int
) -> Tensor:
    """The keyframes whose predecessors the last decoder pass reads: ``target`` where
    teacher-forced, the previous pass's prediction on the tokens ``choose_tokens``
    picks (once, after the first pass: the random stream of the two-pass original).
    ``decode`` maps previous poses (B, K, D) to keyframes. With every token chosen, a
    decoder that copies its history lags ``passes - 1`` keyframes behind ``target``."""
    mixed = target
    use_model: Tensor | None = None
    for _ in range(max(1, passes - 1)):
        fed_back = decode(previous_keyframes(mixed))
        if use_model is None:
            use_model = choose_tokens()
        mixed = torch.where(use_model, fed_back, target)
    return mixed


def token_channels(layout: dict[str, Any]) -> list[int]:
    """The motion vector's channels a pose token clusters: the arms' rotations (every
    joint whose name has "Arm": UpperArm/LowerArm, GENEA's LeftArm/LeftForeArm), all
    channels where a skeleton has none."""
    channels = [
        3 + 6 * position + offset
        for position, joint in enumerate(layout["rotation_joints"])
        if "arm" in layout["names"][joint].lower()
        for offset in range(6)
    ]
    return channels or list(range(3 + 6 * len(layout["rotation_joints"])))


def pose_token_centers(takes: list[Any], channels: list[int], tokens: int, interval: int, seed: int) -> np.ndarray:
    """k-means (k-means++ start) over every keyframe's token channels of the training
    takes' normalised motion: (tokens, len(channels))."""
    from scipy.cluster.vq import kmeans2

    points = np.concatenate([take.motion[::interval][:, channels] for take in takes]).astype(np.float64)
    centers, _ = kmeans2(points, tokens, minit="++", seed=seed)
    return centers.astype(np.float32)


def nearest_tokens(keyframes: Tensor, centers: Tensor, channels: Tensor) -> Tensor:
    """(B, K, D) -> (B, K): each keyframe's nearest pose-token centre."""
    return torch.cdist(keyframes[..., channels], centers[None].expand(keyframes.shape[0], -1, -1)).argmin(dim=-1)


def keyframe_loss_terms(
    predicted: Tensor, target: Tensor, kinds: Tensor, gesture_logits: Tensor, gesture_weight: float, ignored_kind: int
) -> dict[str, Tensor]:
    """The generator's terms against the target keyframes: position (keyframes inside a
    gesture weighted up), velocity, acceleration, and the gesture-kind head's
    cross-entropy. Crops without words carry no gesture labels (``ignored_kind``): a sum
    over the labelled ones, not F.cross_entropy's mean, which is NaN when none is labelled."""
    import torch.nn.functional as F

    weight = 1.0 + gesture_weight * (kinds > 0).float()
    labelled = (kinds.flatten() != ignored_kind).sum().clamp(min=1)
    gesture_kind = (
        F.cross_entropy(gesture_logits.flatten(0, 1), kinds.flatten(), ignore_index=ignored_kind, reduction="sum") / labelled
    )
    return {
        "reconstruction": weighted_mse(predicted, target, weight),
        "gesture_kind": gesture_kind,
        "velocity": weighted_mse(predicted[:, 1:] - predicted[:, :-1], target[:, 1:] - target[:, :-1], weight[:, 1:]),
        "acceleration": F.mse_loss(second_difference(predicted), second_difference(target)),
    }
