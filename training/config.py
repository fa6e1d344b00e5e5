"""Model and training settings: plain dataclasses, importable without torch (the
command line parser reads them)."""

from __future__ import annotations

import argparse
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class ModelConfig:
    motion_dim: int = 129
    audio_dim: int = 67  # per 60 Hz audio frame
    audio_frames_per_motion_frame: int = 2
    word_dim: int = 384
    speakers: int = 8
    fps: float = 30.0
    keyframe_interval: int = 5
    lookahead_frames: int = 8
    audio_channels: int = 128
    text_channels: int = 128  # as wide as the audio branch (32 before the start-timed default model)
    encoder_levels: int = 4  # kernel 3, dilations 1, 2, 4, 8
    d_model: int = 192
    heads: int = 4
    ff_size: int = 512
    layers: int = 3
    self_window: int = 24  # keyframes of history each step attends to (4 s)
    cross_window: int = 10  # encoder frames each keyframe attends to
    style_dim: int = 16
    speaker_embedding_dim: int = 32
    dropout: float = 0.1
    # Pose tokens (0: off, the thesis's decoder): each keyframe's pose is one of this many
    # arm-pose clusters of the corpus, drawn from the decoder's categorical (Gumbel-max on
    # noise the caller gives: a seed's), plus a regressed detail. A regression loss
    # averages the poses a voice leaves open into the mean pose; a draw commits to one.
    pose_tokens: int = 0

    @property
    def encoder_input_dim(self) -> int:
        return self.audio_dim * self.audio_frames_per_motion_frame + self.word_dim

    @property
    def encoder_context(self) -> int:
        return sum(2 * 2**level for level in range(self.encoder_levels))

    @property
    def head_dim(self) -> int:
        return self.d_model // self.heads

    @property
    def lookahead_ms(self) -> float:
        return 1000.0 * self.lookahead_frames / self.fps

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 4000
    semantic_steps: int = 300
    batch: int = 16
    frames: int = 300  # 10 s crops (thesis 5.1)
    learning_rate: float = 3e-4
    semantic_learning_rate: float = 1e-4
    margin: float = 0.4  # contrastive margin (thesis 5.2)
    kl_weight: float = 1e-3  # beta
    quality_weight: float = 0.05  # gamma
    sync_weight: float = 0.1  # lambda
    velocity_weight: float = 1.0  # keyframe-to-keyframe velocity reconstruction
    acceleration_weight: float = 0.5  # keyframe second differences: penalises keyframe-rate jitter
    # Lexical gestures (stores with the demo corpus's annotations; no effect elsewhere):
    # reconstruction weight added on keyframes in a gesture's window (BEAT's semantic-
    # relevance weighting), and an auxiliary loss that makes the decoder state name the
    # gesture kind under way, so the word path must carry it.
    gesture_weight: float = 2.0
    gesture_kind_weight: float = 0.2
    # Chance that a training crop has its words removed (zero word vectors), so motion
    # must come from the audio when a client sends no words (0: never, as before).
    word_dropout: float = 0.0
    adversarial_from: float = 0.2  # fraction of generator steps before the GAN terms start
    sampling_probability: float = 0.5  # scheduled sampling: chance a token sees the model's own pose
    input_noise: float = 0.1  # Gaussian noise (normalised units) on the poses fed back in the last pass
    # Decoder passes per step (4.2 uses 2: teacher-forced, then mixed). Each further pass
    # feeds the previous pass's mixed-in predictions back again, so a decoder that copies
    # its history falls one keyframe further behind per pass: the loss sees the drift
    # free running would show, which two passes hide (pass 1 is teacher-forced).
    feedback_passes: int = 2
    # 1: each keyframe token reads the previous keyframe's pose (the thesis's decoder);
    # 0: it never does (the pose input's weights held at zero, so the exported step
    # ignores the pose it is given): the decoder hears and remembers, it cannot copy.
    pose_feedback: int = 1
    # Exponential moving average of the generator's weights (0: off). Checkpoints carry
    # both; export takes the average when a checkpoint has one (training/export.py).
    ema_decay: float = 0.0
    # 1: the quality discriminator also reads each keyframe's audio (training/model.py
    # QualityDiscriminator), so lively motion in a pause reads as fake (0: the thesis's).
    conditional_quality: int = 0
    # With pose tokens: the cross-entropy weight of the token the decoder should draw.
    token_weight: float = 1.0
    seed: int = 0
    log_every: int = 25
    validate_every: int = 250
    checkpoint_every: int = 250


MODEL_OVERRIDES = (
    "keyframe_interval",
    "d_model",
    "layers",
    "heads",
    "ff_size",
    "self_window",
    "cross_window",
    "style_dim",
    "text_channels",
    "pose_tokens",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("store", type=Path, help="feature store (gesturestream features)")
    parser.add_argument("-o", "--out", type=Path, required=True, help="run directory")
    parser.add_argument("--resume", action="store_true", help="continue from RUN/checkpoint.pt")
    parser.add_argument("--lookahead-ms", type=float, default=None, help="encoder look-ahead (default 250 ms)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    parser.add_argument(
        "--stop-after",
        type=int,
        default=None,
        help="stop after this many steps in this invocation (time-limited jobs); --resume goes on",
    )
    for field in fields(TrainConfig):
        parser.add_argument("--" + field.name.replace("_", "-"), type=type(field.default), default=None)
    for name in MODEL_OVERRIDES:
        parser.add_argument("--" + name.replace("_", "-"), type=int, default=None)


def configs_from_arguments(args: argparse.Namespace) -> tuple[ModelConfig, TrainConfig]:
    train = TrainConfig(**{f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name, None) is not None})
    model = ModelConfig()
    overrides = {n: getattr(args, n) for n in MODEL_OVERRIDES}
    model = replace(model, **{k: v for k, v in overrides.items() if v is not None})
    if args.lookahead_ms is not None:
        model = replace(model, lookahead_frames=round(args.lookahead_ms * model.fps / 1000.0))
    return model, train
