"""``gesturestream train STORE -o RUN``: the generator, the quality discriminator
(adversarial) and the frozen semantic discriminator (sync loss), thesis 4.1.5 and 4.2.

Stage 1 trains the semantic discriminator (contrastive loss, matched vs 10-s-shifted
pairs, margin 0.4, thesis 5.2); stage 2 trains the generator with
``L = L_rec + beta L_kl + gamma L_quality + lambda L_sync`` (eq. 4.4) and scheduled
sampling in two decoder passes (4.2), alternating with the quality discriminator. Where
the store carries lexical-gesture annotations (the demo corpus), L_rec weighs the
keyframes of each gesture more and a linear head on the decoder state learns the kind
of gesture under way (cross-entropy, training only).

RUN holds ``config.json``, ``checkpoint.pt`` (latest; ``--resume`` continues from it,
RNG states included), ``best.pt`` (lowest free-running validation error) and
``metrics.jsonl``. Seeds are fixed. Under ``torchrun`` (WORLD_SIZE > 1) it runs
DistributedDataParallel: NCCL on GPUs, gloo on CPUs; rank 0 logs and saves.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from gesturestream.models.dataset.feature_store import FeatureStore
from gesturestream.training.config import ModelConfig, TrainConfig
from gesturestream.training.data import IGNORED_KIND, TrainingData
from gesturestream.training.decoder_targets import (
    keyframe_loss_terms,
    keyframes_of,
    nearest_tokens,
    pose_token_centers,
    previous_keyframes,
    scheduled_sampling_inputs,
    token_channels,
)
from gesturestream.training.model import (
    GestureModel,
    QualityDiscriminator,
    SemanticDiscriminator,
    contrastive_loss,
    generate_keyframes,
    gumbel_noise,
    keyframe_audio,
    keyframe_count,
    kl_to_standard_normal,
)


def _device() -> torch.device:
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def _tensor(batch: dict[str, Any], device: torch.device) -> dict[str, Tensor]:
    return {k: torch.as_tensor(v, device=device) for k, v in batch.items()}


class Trainer:
    def __init__(self, store_dir: Path, run_dir: Path, model_config: ModelConfig, train_config: TrainConfig) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.device = _device()
        if self.world > 1:
            torch.distributed.init_process_group("nccl" if self.device.type == "cuda" else "gloo")
        self.store = FeatureStore(store_dir)
        self.train_data = TrainingData(self.store, "train")
        try:
            self.val_data: TrainingData | None = TrainingData(self.store, "validation")
        except ValueError:
            self.val_data = None
        speakers = 1 + max(int(t["speaker"]) for t in self.store.takes)
        self.model_config = replace(
            model_config,
            motion_dim=int(self.store.meta["motion_dim"]),
            audio_dim=int(self.store.meta["audio_dim"]),
            audio_frames_per_motion_frame=int(self.store.meta["audio_frames_per_motion_frame"]),
            fps=float(self.store.meta["config"]["fps"]),
            speakers=max(model_config.speakers, speakers),
        )
        self.config = train_config
        self.run_dir = Path(run_dir)
        torch.manual_seed(train_config.seed)
        self.rng = np.random.default_rng([train_config.seed, self.rank])
        self._build_networks()
        self.step = 0  # semantic steps first, then generator steps
        self.best_error = math.inf
        # The generator runs under DDP; the discriminators, called through methods
        # other than forward(), average their gradients by hand (_sync_grads).
        self.wrapped_model: nn.Module = self.model
        if self.world > 1:
            from torch.nn.parallel import DistributedDataParallel

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.wrapped_model = DistributedDataParallel(self.model, device_ids=ids)

    def _build_networks(self) -> None:
        """The generator, the two discriminators, the gesture-kind head, their optimisers,
        the weights' moving average and the pose tokens' centres (in this order: the
        seeded draws of their initial weights depend on it)."""
        mc = self.model_config
        self.model = GestureModel(mc).to(self.device)
        if not self.config.pose_feedback:  # before the average's copy: it ignores poses too
            with torch.no_grad():
                self.model.decoder.pose_in.weight.zero_()
            self.model.decoder.pose_in.weight.requires_grad_(False)
        audio_per_keyframe = mc.audio_dim * mc.audio_frames_per_motion_frame * mc.keyframe_interval
        self.quality = QualityDiscriminator(
            mc.motion_dim, audio_dim=audio_per_keyframe if self.config.conditional_quality else 0
        ).to(self.device)
        self.semantic = SemanticDiscriminator(audio_per_keyframe, mc.motion_dim).to(self.device)
        self.opt_model = torch.optim.AdamW(self.model.parameters(), lr=self.config.learning_rate, betas=(0.5, 0.99))
        self.opt_quality = torch.optim.AdamW(self.quality.parameters(), lr=self.config.learning_rate, betas=(0.5, 0.99))
        self.opt_semantic = torch.optim.AdamW(self.semantic.parameters(), lr=self.config.semantic_learning_rate)
        # Auxiliary gesture-kind head on the decoder state (training only, never exported).
        self.gesture_head = nn.Linear(mc.d_model, 1 + len(self.train_data.gesture_kinds)).to(self.device)
        self.opt_gesture = torch.optim.AdamW(self.gesture_head.parameters(), lr=self.config.learning_rate)
        # The weights' moving average: a steadier generator than the last step's weights.
        self.ema_model: GestureModel | None = None
        if self.config.ema_decay > 0:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
        # Pose tokens (ModelConfig.pose_tokens): the clusters whose index each keyframe's
        # draw is taught, from the training takes' arms (saved with the checkpoint).
        self.token_channels = torch.tensor(token_channels(self.store.meta["layout"]), device=self.device)
        self.token_centers: Tensor | None = None
        if mc.pose_tokens:
            centers = pose_token_centers(
                self.train_data.takes, self.token_channels.tolist(), mc.pose_tokens, mc.keyframe_interval, self.config.seed
            )
            self.token_centers = torch.from_numpy(centers).to(self.device)

    # ------------------------------------------------------------ persistence

    def state(self) -> dict[str, Any]:
        return {
            "model_config": self.model_config.to_dict(),
            "train_config": asdict(self.config),
            "store_meta": {k: self.store.meta[k] for k in ("layout", "normalisation", "motion_stats", "audio_stats", "config")},
            "model": self.model.state_dict(),
            "quality": self.quality.state_dict(),
            "semantic": self.semantic.state_dict(),
            "gesture_head": self.gesture_head.state_dict(),
            "opt_gesture": self.opt_gesture.state_dict(),
            "opt_model": self.opt_model.state_dict(),
            "opt_quality": self.opt_quality.state_dict(),
            "opt_semantic": self.opt_semantic.state_dict(),
            **({"ema_model": self.ema_model.state_dict()} if self.ema_model is not None else {}),
            **({"token_centers": self.token_centers.cpu()} if self.token_centers is not None else {}),
            "step": self.step,
            "best_error": self.best_error,
            "numpy_rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }

    def save(self, name: str) -> None:
        if self.rank != 0:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        partial = self.run_dir / f"{name}.partial"
        torch.save(self.state(), partial)
        partial.replace(self.run_dir / name)  # never a half-written checkpoint

    def resume(self) -> bool:
        path = self.run_dir / "checkpoint.pt"
        if not path.exists():
            return False
        state = torch.load(path, map_location=self.device, weights_only=False)
        if state["model_config"] != self.model_config.to_dict():
            raise ValueError(f"{path} was trained with another model config; start a new run directory")
        for name in ("model", "quality", "semantic", "opt_model", "opt_quality", "opt_semantic"):
            getattr(self, name).load_state_dict(state[name])
        if "gesture_head" in state:  # runs from before the head start it fresh
            self.gesture_head.load_state_dict(state["gesture_head"])
            self.opt_gesture.load_state_dict(state["opt_gesture"])
        if self.ema_model is not None:  # a run without an average starts it from its weights
            self.ema_model.load_state_dict(state.get("ema_model", state["model"]))
        if "token_centers" in state:
            self.token_centers = state["token_centers"].to(self.device)
        self.step, self.best_error = int(state["step"]), float(state["best_error"])
        # The run's config governs: a resumed run may go on at another learning rate.
        for optimizer, rate in (
            (self.opt_model, self.config.learning_rate),
            (self.opt_quality, self.config.learning_rate),
            (self.opt_gesture, self.config.learning_rate),
            (self.opt_semantic, self.config.semantic_learning_rate),
        ):
            for group in optimizer.param_groups:
                group["lr"] = rate
        self.rng.bit_generator.state = state["numpy_rng"]
        torch.set_rng_state(state["torch_rng"])
        return True

    def log(self, record: dict[str, Any]) -> None:
        if self.rank != 0:
            return
        self.run_dir.mkdir(parents=True, exist_ok=True)
        with open(self.run_dir / "metrics.jsonl", "a") as file:
            file.write(json.dumps(record) + "\n")

    # ------------------------------------------------------------ steps

    def semantic_step(self) -> dict[str, float]:
        c, mc = self.config, self.model_config
        batch = _tensor(self.train_data.sample(self.rng, c.batch, c.frames), self.device)
        count = keyframe_count(batch["motion"].shape[1], replace(mc, lookahead_frames=0))
        real = keyframes_of(batch["motion"], mc, count)
        shifted = keyframes_of(batch["shifted_motion"], mc, count)
        audio = keyframe_audio(batch["features"], mc, count)
        matched = self.semantic.distance(audio, real)
        mismatched = self.semantic.distance(audio, shifted)
        distances = torch.cat([matched, mismatched])
        labels = torch.cat([torch.ones_like(matched), torch.zeros_like(mismatched)])
        loss = contrastive_loss(distances, labels, c.margin)
        self.opt_semantic.zero_grad()
        loss.backward()
        self._sync_grads(self.semantic)
        self.opt_semantic.step()
        return {
            "semantic_loss": float(loss.detach()),
            "matched_distance": float(matched.detach().mean()),
            "shifted_distance": float(mismatched.detach().mean()),
        }

    def _sync_grads(self, module: nn.Module) -> None:
        """Average gradients across ranks (used where a module is called outside DDP's forward)."""
        if self.world == 1:
            return
        for parameter in module.parameters():
            if parameter.grad is not None:
                torch.distributed.all_reduce(parameter.grad)
                parameter.grad /= self.world

    def generator_step(self, generator_step: int, generator_steps: int) -> dict[str, float]:
        c, mc = self.config, self.model_config
        batch = _tensor(self.train_data.sample(self.rng, c.batch, c.frames, c.word_dropout), self.device)
        count = keyframe_count(batch["motion"].shape[1], mc)
        target = keyframes_of(batch["motion"], mc, count)
        noise = torch.randn(target.shape[0], mc.style_dim, device=self.device)
        mixed = self._fed_back(batch, target, noise)
        tokens = None if self.token_centers is None else nearest_tokens(target, self.token_centers, self.token_channels)
        features, speaker = batch["features"], batch["speaker"]
        predicted, mean, log_var, hidden = self.wrapped_model(features, speaker, noise, previous_keyframes(mixed), tokens)
        kinds = keyframes_of(batch["gesture_kind"][..., None], mc, count)[..., 0]  # (B, K), 0 = none
        loss, record = self._supervised_loss(predicted, target, kinds, mean, log_var, hidden, tokens)
        adversarial = generator_step >= c.adversarial_from * generator_steps
        audio = keyframe_audio(batch["features"], mc, count) if adversarial else None
        if audio is not None:
            quality_logit = self.quality(predicted, audio)
            quality_loss = F.binary_cross_entropy_with_logits(quality_logit, torch.ones_like(quality_logit))
            sync = (self.semantic.distance(audio, predicted) ** 2).mean()  # eq. 4.11, y = 1
            loss = loss + c.quality_weight * quality_loss + c.sync_weight * sync
            record |= {"quality_g": quality_loss.item(), "sync": sync.item()}
        self.opt_model.zero_grad()
        self.opt_gesture.zero_grad()
        loss.backward()
        self._sync_grads(self.gesture_head)
        self.opt_model.step()
        self.opt_gesture.step()
        self._update_average()
        if audio is not None:
            record["quality_d"] = self._quality_step(target, predicted.detach(), audio)
        record["loss"] = loss.item()
        return record

    def _fed_back(self, batch: dict[str, Tensor], target: Tensor, noise: Tensor) -> Tensor:
        """The keyframes the decoder sees as its history. Scheduled sampling (4.2): pass 1
        teacher-forced, then each token sees its predecessor's prediction with
        probability p; the last pass gives the output."""
        c, model = self.config, self.model
        with torch.no_grad():
            mixed = (
                target
                if not c.pose_feedback
                else scheduled_sampling_inputs(
                    lambda previous: model(batch["features"], batch["speaker"], noise, previous)[0],
                    target,
                    lambda: torch.rand(target.shape[:2], device=self.device)[..., None] < c.sampling_probability,
                    c.feedback_passes,
                )
            )
        if c.input_noise > 0 and c.pose_feedback:  # the model must not trust its history blindly: it will be its own
            mixed = mixed + c.input_noise * torch.randn_like(mixed)
        return mixed

    def _supervised_loss(
        self,
        predicted: Tensor,
        target: Tensor,
        kinds: Tensor,
        mean: Tensor,
        log_var: Tensor,
        hidden: Tensor,
        tokens: Tensor | None,
    ) -> tuple[Tensor, dict[str, float]]:
        """The generator's loss without the discriminators, and each term's value."""
        c = self.config
        terms = keyframe_loss_terms(predicted, target, kinds, self.gesture_head(hidden), c.gesture_weight, IGNORED_KIND)
        kl = kl_to_standard_normal(mean, log_var)
        loss = (
            terms["reconstruction"]
            + c.velocity_weight * terms["velocity"]
            + c.acceleration_weight * terms["acceleration"]
            + c.kl_weight * kl
            + c.gesture_kind_weight * terms["gesture_kind"]
        )
        record: dict[str, float] = {
            name: terms[name].item() for name in ("reconstruction", "gesture_kind", "velocity", "acceleration")
        }
        record["kl"] = kl.item()
        if tokens is not None:  # the draw taught the keyframe's own token
            token_loss = F.cross_entropy(self.model.decoder.token_out(hidden).flatten(0, 1), tokens.flatten())
            loss = loss + c.token_weight * token_loss
            record["token"] = token_loss.item()
        return loss, record

    def _quality_step(self, real: Tensor, fake: Tensor, audio: Tensor) -> float:
        """One step of the quality discriminator: real keyframes against the generator's."""
        real_logit = self.quality(real, audio)
        fake_logit = self.quality(fake, audio)
        d_loss = F.binary_cross_entropy_with_logits(real_logit, torch.ones_like(real_logit)) + F.binary_cross_entropy_with_logits(
            fake_logit, torch.zeros_like(fake_logit)
        )
        self.opt_quality.zero_grad()
        d_loss.backward()
        self._sync_grads(self.quality)
        self.opt_quality.step()
        return float(d_loss.item())

    @torch.no_grad()
    def _update_average(self) -> None:
        if self.ema_model is None:
            return
        rate = 1.0 - self.config.ema_decay
        for weight, latest in zip(self.ema_model.parameters(), self.model.parameters(), strict=True):
            weight.lerp_(latest, rate)
        for buffer, latest_buffer in zip(self.ema_model.buffers(), self.model.buffers(), strict=True):
            buffer.copy_(latest_buffer)

    @torch.no_grad()
    def validate(self) -> dict[str, float]:
        data = self.val_data or self.train_data
        rng = np.random.default_rng(12345)  # the same windows every time
        batch = _tensor(data.sample(rng, 16, self.config.frames), self.device)
        mc = self.model_config
        self.model.eval()
        count = keyframe_count(batch["motion"].shape[1], mc)
        target = keyframes_of(batch["motion"], mc, count)
        mean, _ = self.model.style.distribution(batch["speaker"])
        token_noise, tokens = None, None
        if self.token_centers is not None:  # the same draws every time
            shape = (target.shape[0], count, mc.pose_tokens)
            token_noise = gumbel_noise(shape, target, torch.Generator(device=self.device).manual_seed(12345))
            tokens = nearest_tokens(target, self.token_centers, self.token_channels)
        free = generate_keyframes(self.model, batch["features"], mean, count, token_noise)
        forced, _, _, hidden = self.model(
            batch["features"], batch["speaker"], torch.zeros_like(mean), previous_keyframes(target), tokens
        )
        audio = keyframe_audio(batch["features"], mc, count)
        record = {
            "val_free_l1": float((free - target).abs().mean()),
            "val_forced_l1": float((forced - target).abs().mean()),
            "val_sync_distance": float(self.semantic.distance(audio, free).mean()),
            "val_real_sync_distance": float(self.semantic.distance(audio, target).mean()),
            "val_motion_speed": float((free[:, 1:] - free[:, :-1]).abs().mean()),
            # Yardsticks for a collapse to the mean pose: the zero (mean) pose's error,
            # and the free-running poses' spread over time against the real ones'.
            "val_mean_pose_l1": float(target.abs().mean()),
            "val_free_spread_ratio": float(free.std(dim=1).mean() / target.std(dim=1).mean().clamp(min=1e-9)),
            "val_real_motion_speed": float((target[:, 1:] - target[:, :-1]).abs().mean()),
        }
        if tokens is not None:
            assert self.token_centers is not None
            drawn = nearest_tokens(free, self.token_centers, self.token_channels)
            forced_tokens = self.model.decoder.token_out(hidden).argmax(-1)
            record["val_forced_token_accuracy"] = float((forced_tokens == tokens).float().mean())
            # How often the free run's token changes, against the real motion's: held poses.
            record["val_free_token_changes"] = float((drawn[:, 1:] != drawn[:, :-1]).float().mean())
            record["val_real_token_changes"] = float((tokens[:, 1:] != tokens[:, :-1]).float().mean())
        self.model.train()
        return record

    def run(self, resume: bool, stop_after: int | None = None) -> Path:
        from tqdm import tqdm

        c = self.config
        if resume and self.resume() and self.rank == 0:
            print(f"resumed at step {self.step}")
        if self.rank == 0:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            (self.run_dir / "config.json").write_text(
                json.dumps({"model": self.model_config.to_dict(), "train": asdict(c)}, indent=2)
            )
        total = c.semantic_steps + c.steps
        bar = tqdm(total=total, initial=self.step, desc="training", unit="step", disable=self.rank != 0)
        started = time.monotonic()
        last = total if stop_after is None else min(total, self.step + stop_after)
        while self.step < last:
            if self.step < c.semantic_steps:
                bar.set_description("semantic discriminator")
                record = self.semantic_step()
            else:
                if self.semantic.training:
                    self.semantic.requires_grad_(False)  # frozen from here on (4.1.5)
                    self.semantic.eval()
                bar.set_description("generator")
                record = self.generator_step(self.step - c.semantic_steps, c.steps)
            self.step += 1
            bar.update(1)
            if self.step % c.log_every == 0 or self.step == total:
                bar.set_postfix({k: f"{v:.3f}" for k, v in record.items() if k in ("loss", "semantic_loss", "reconstruction")})
                self.log({"step": self.step, "elapsed_s": round(time.monotonic() - started, 2)} | record)
            if self.step > c.semantic_steps and (self.step % c.validate_every == 0 or self.step == total):
                validation = self.validate()
                self.log({"step": self.step} | validation)
                if validation["val_free_l1"] < self.best_error:
                    self.best_error = validation["val_free_l1"]
                    self.save("best.pt")
            if self.step % c.checkpoint_every == 0 or self.step in (total, last):
                self.save("checkpoint.pt")
        bar.close()
        if self.world > 1:
            torch.distributed.destroy_process_group()
        return self.run_dir


def main(args: argparse.Namespace) -> int:
    from gesturestream.training.config import configs_from_arguments

    if args.threads:
        torch.set_num_threads(args.threads)
    model_config, train_config = configs_from_arguments(args)
    trainer = Trainer(args.store, args.out, model_config, train_config)
    run_dir = trainer.run(resume=args.resume, stop_after=args.stop_after)
    if trainer.rank == 0:
        print(f"trained: {run_dir / 'best.pt'} (latest {run_dir / 'checkpoint.pt'})")
    return 0
