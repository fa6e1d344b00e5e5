"""Export a trained checkpoint to the two ONNX files the server runs, then check them.

    python tools/export_onnx.py RUN/best.pt -o MODEL_DIR --store STORE
    (or python -m gesturestream.training.export ...; PyTorch, the train extra)

MODEL_DIR gets ``encoder.onnx`` (one streaming step: features ``(B, interval, in)`` and
the convolution state ``(B, context, channels)`` in; encoded ``(B, interval, d)`` and the
next state out) and ``decoder_step.onnx`` (one keyframe: previous pose, style, the
keyframe's encoder window and the KV cache in; pose and the next cache out). Both
carry the same metadata JSON under the key ``gesturestream`` (models/speech/onnx_model.py
checks it at load): frame rate, keyframe
interval, look-ahead, joint names/parents/offsets (the motion layout), normalisation,
audio feature settings, cache shapes, speaker styles and the model version.

Parity: onnxruntime against PyTorch on real inputs from STORE (validation takes, else
training takes): the streaming encoder stepped through whole takes against the
PyTorch encoder run on each take at once, and a long autoregressive run (every take
one after another, >= 600 keyframes) in which onnxruntime steps along PyTorch's
free-running trajectory (fed PyTorch's previous pose each step, its own KV cache all
the way); reports the largest error after denormalisation and fails above 1e-4. The
same run with both free-running is reported beside it: an autoregressive model feeds
float rounding back and may amplify it at its own rate, so two correct runtimes can
part after many steps (how far they stay within 1e-4 is in parity.json).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import warnings
from pathlib import Path
from typing import Any

import numpy as np

PARITY_TOLERANCE = 1e-4
MODEL_FORMAT = "gesturestream-onnx"
MODEL_FORMAT_VERSION = 2  # 2: streaming encoder step with explicit state


def _metadata(state: dict[str, Any], model: Any) -> dict[str, Any]:
    import torch

    from gesturestream.training.model import ModelConfig

    config = ModelConfig(**state["model_config"])
    speakers = torch.arange(config.speakers)
    with torch.no_grad():
        mean, log_var = model.style.distribution(speakers)
    std = torch.exp(0.5 * log_var)
    store = state["store_meta"]
    return {
        "format": MODEL_FORMAT,
        "format_version": MODEL_FORMAT_VERSION,
        "model_config": config.to_dict(),
        "fps": config.fps,
        "keyframe_interval": config.keyframe_interval,
        "lookahead_frames": config.lookahead_frames,
        "lookahead_ms": config.lookahead_ms,
        "encoder_context": config.encoder_context,
        "encoder_input_dim": config.encoder_input_dim,
        "encoder_state_shape": ["batch", config.encoder_context, model.encoder.state_channels],
        "cross_window": config.cross_window,
        "cache_shape": [config.layers, "batch", config.heads, config.self_window, config.head_dim],
        "layout": store["layout"],
        "normalisation": {
            "kind": store["normalisation"],
            "motion": store["motion_stats"],
            "audio": store["audio_stats"],
        },
        "audio_features": store["config"]["audio"],
        "word_vectors": "models/word_vectors/minilm_wordpiece_int8.npz",
        "speakers": {
            "count": config.speakers,
            "style_mean": mean.tolist(),
            "style_std": std.tolist(),
            # An unknown speaker: the average of the trained speakers' style distributions.
            "neutral_mean": mean.mean(dim=0).tolist(),
            "neutral_std": std.mean(dim=0).tolist(),
        },
        "training": {"train_config": state["train_config"], "step": state["step"]},
    }


def start_pose(store_dir: Path) -> list[float]:
    """The normalised training frame nearest the mean (a real, typical pose): what a
    session's first keyframe is decoded from. Zeros (the mean itself) average the
    capture's facings into no real pose, and the first half second shows it."""
    from gesturestream.models.dataset.feature_store import FeatureStore

    store = FeatureStore(store_dir)
    frames = np.concatenate(
        [store.normalise_motion(store.motion(i))[::10] for i, take in enumerate(store.takes) if take["split"] == "train"]
    )
    return frames[int(np.argmin(np.linalg.norm(frames, axis=1)))].astype(float).tolist()


WEIGHTS = ("auto", "ema", "raw")


def generator_weights(state: dict[str, Any], which: str = "auto") -> dict[str, Any]:
    """The generator weights to export: ``ema`` (the moving average; ``auto`` takes it
    when the checkpoint has one) or ``raw`` (the last step's)."""
    if which not in WEIGHTS:
        raise ValueError(f"weights must be one of {', '.join(WEIGHTS)}")
    if which == "ema" and "ema_model" not in state:
        raise ValueError("the checkpoint has no moving-average weights (train with --ema-decay)")
    if which in ("auto", "ema") and "ema_model" in state:
        return dict(state["ema_model"])
    return dict(state["model"])


def export(
    checkpoint: Path,
    out_dir: Path,
    model_version: str | None = None,
    store_dir: Path | None = None,
    inference_noise: float | None = None,
    which: str = "auto",
    token_temperature: float = 1.0,
    token_hold_keyframes: int = 1,
    voice_pacing: dict[str, Any] | None = None,
    stance: bool = False,
) -> Path:
    """The checkpoint's generator as ``encoder.onnx`` + ``decoder_step.onnx`` in
    ``out_dir``, each stamped with the metadata the server reads."""
    state, model, weights = _load_generator(checkpoint, which)
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = _metadata(state, model)
    meta["model_version"] = model_version or f"sha256:{_weights_digest(weights)[:16]}"
    meta["start_pose"] = start_pose(store_dir) if store_dir is not None else [0.0] * model.config.motion_dim
    # Noise on the fed-back pose at inference (default: the training's input noise).
    meta["inference_noise"] = float(state["train_config"].get("input_noise", 0.0) if inference_noise is None else inference_noise)
    if model.config.pose_tokens:  # the draws' temperature in sessions (OnnxGestureModel.TokenDraws)
        meta["token_temperature"] = float(token_temperature)
        meta["token_hold_keyframes"] = int(token_hold_keyframes)
    if voice_pacing is not None:  # the arms' pace from the voice in sessions (models/speech/voice_pacing.py)
        from gesturestream.models.motion.features import MotionLayout
        from gesturestream.models.speech.voice_pacing import VoicePacingConfig, arm_joints

        names = MotionLayout.from_dict(meta["layout"]).skeleton.names
        meta["voice_pacing"] = VoicePacingConfig(joints=arm_joints(names), **voice_pacing).to_dict()
    if stance:
        meta["stance"] = _stance_metadata(meta)
    encoder_path, decoder_path = out_dir / "encoder.onnx", out_dir / "decoder_step.onnx"
    _export_graphs(model, encoder_path, decoder_path)
    for path in (encoder_path, decoder_path):
        _stamp_metadata(path, meta)
    return out_dir


def _load_generator(checkpoint: Path, which: str) -> tuple[dict[str, Any], Any, dict[str, Any]]:
    """(the checkpoint's state, its GestureModel in eval mode, the generator weights)."""
    import torch

    from gesturestream.training.model import GestureModel, ModelConfig

    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    model = GestureModel(ModelConfig(**state["model_config"]))
    weights = generator_weights(state, which)
    model.load_state_dict(weights)
    model.eval()
    return state, model, weights


def _weights_digest(weights: dict[str, Any]) -> str:
    digest = hashlib.sha256()
    for name, tensor in sorted(weights.items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().numpy().tobytes())
    return digest.hexdigest()


def _export_graphs(model: Any, encoder_path: Path, decoder_path: Path) -> None:
    """The streaming encoder block and the decoder step, batch dimension dynamic."""
    import torch
    from torch import nn

    config = model.config

    class Step(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.decoder = model.decoder

        def forward(self, previous_pose, style, memory, cache_k, cache_v, cache_valid, token_noise=None):  # type: ignore[no-untyped-def]
            return self.decoder.forward_step(previous_pose, style, memory, cache_k, cache_v, cache_valid, token_noise)

    class EncoderStep(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.encoder = model.encoder

        def forward(self, features, state):  # type: ignore[no-untyped-def]
            return self.encoder.forward_stream(features, state)

    batch = 2
    features = torch.zeros(batch, config.keyframe_interval, config.encoder_input_dim)
    encoder_state = model.encoder.initial_state(batch)
    step_inputs, step_names, decoder_axes = _decoder_step_example(model, batch)
    # The TorchScript exporter is deprecated but is the one that needs no onnxscript; its
    # tracer warns about the constant head size, which is meant to be constant.
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        torch.onnx.export(
            EncoderStep(),
            (features, encoder_state),
            encoder_path,
            input_names=["features", "encoder_state"],
            output_names=["encoded", "next_encoder_state"],
            dynamic_axes={name: {0: "batch"} for name in ("features", "encoder_state", "encoded", "next_encoder_state")},
            opset_version=17,
            dynamo=False,
        )
        torch.onnx.export(
            Step(),
            step_inputs,
            decoder_path,
            input_names=step_names,
            output_names=["pose", "next_cache_k", "next_cache_v", "next_cache_valid"],
            dynamic_axes=decoder_axes,
            opset_version=17,
            dynamo=False,
        )


def _decoder_step_example(model: Any, batch: int) -> tuple[tuple[Any, ...], list[str], dict[str, dict[int, str]]]:
    """The decoder step's example inputs, their names and the axes that are the batch."""
    import torch

    config = model.config
    cache_k, cache_v, valid = model.decoder.empty_cache(batch)
    step_inputs: tuple[Any, ...] = (
        torch.zeros(batch, config.motion_dim),
        torch.zeros(batch, config.style_dim),
        torch.zeros(batch, config.cross_window, config.d_model),
        cache_k,
        cache_v,
        valid,
    )
    step_names = ["previous_pose", "style", "memory", "cache_k", "cache_v", "cache_valid"]
    batch_first: tuple[str, ...] = ("previous_pose", "style", "memory", "cache_valid", "pose", "next_cache_valid")
    if config.pose_tokens:  # the draw's Gumbel noise: the caller's (a session's seed), so runs repeat
        step_inputs = (*step_inputs, torch.zeros(batch, config.pose_tokens))
        step_names.append("token_noise")
        batch_first = (*batch_first, "token_noise")
    decoder_axes = {name: {0: "batch"} for name in batch_first} | {
        name: {1: "batch"} for name in ("cache_k", "cache_v", "next_cache_k", "next_cache_v")
    }
    return step_inputs, step_names, decoder_axes


def _stance_metadata(meta: dict[str, Any]) -> dict[str, Any]:
    """The default stance (models/motion/stance.py), checked against the model's skeleton."""
    from gesturestream.models.motion.features import MotionLayout
    from gesturestream.models.motion.stance import LegRig, StanceConfig

    layout = MotionLayout.from_dict(meta["layout"])
    LegRig.of(layout.skeleton.names, layout.skeleton.parents, layout.translation_joint, layout.static_translations)
    return StanceConfig().to_dict()


def restamp_stance(model_dir: Path, stance: bool) -> None:
    """An exported model's stance turned on (the default one) or off, nothing else
    changed: the graphs and every other metadata entry as they were."""
    import onnx

    paths = [model_dir / "encoder.onnx", model_dir / "decoder_step.onnx"]
    metas = [json.loads(next(p.value for p in onnx.load(path).metadata_props if p.key == "gesturestream")) for path in paths]
    for path, meta in zip(paths, metas, strict=True):
        meta.pop("stance", None)
        if stance:
            meta["stance"] = _stance_metadata(meta)
        _stamp_metadata(path, meta)


def _stamp_metadata(path: Path, meta: dict[str, Any]) -> None:
    """The server's metadata as the ONNX file's one ``gesturestream`` property."""
    import onnx

    proto = onnx.load(path)
    del proto.metadata_props[:]
    entry = proto.metadata_props.add()
    entry.key, entry.value = "gesturestream", json.dumps(meta)
    onnx.save(proto, path)


def _parity_inputs(store_dir: Path, config: Any, min_keyframes: int) -> tuple[list[np.ndarray], list[int], np.ndarray]:
    """Real inputs: every validation take's features (the training takes' without a
    validation split), their speakers, and a long run of them one after another until it
    holds ``min_keyframes``."""
    from gesturestream.models.dataset.feature_store import FeatureStore
    from gesturestream.training.data import TrainingData

    store = FeatureStore(store_dir)
    try:
        data = TrainingData(store, "validation")
    except ValueError:
        data = TrainingData(store, "train")
    clips = [data.features(take, 0, take.motion.shape[0]) for take in data.takes]
    speakers = [take.speaker for take in data.takes]
    needed_frames = (min_keyframes + 2) * config.keyframe_interval + config.lookahead_frames
    parts: list[np.ndarray] = []
    while sum(len(p) for p in parts) < needed_frames:
        parts.append(clips[len(parts) % len(clips)])
    long_features = np.concatenate(parts)[: max(needed_frames, len(parts[0]))]
    return clips, speakers, long_features


def parity(checkpoint: Path, model_dir: Path, store_dir: Path, min_keyframes: int = 600, which: str = "auto") -> dict[str, float]:
    """Largest |onnxruntime - PyTorch| after denormalisation, on real inputs."""
    import torch

    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.training.model import GestureModel, ModelConfig, generate_keyframes

    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    config = ModelConfig(**state["model_config"])
    model = GestureModel(config)
    model.load_state_dict(generator_weights(state, which))
    model.eval()
    onnx_model = OnnxGestureModel.load(model_dir)
    clips, speakers, long_features = _parity_inputs(store_dir, config, min_keyframes)
    encoder_error = 0.0
    for clip in clips:
        frames = clip.shape[0] // config.keyframe_interval * config.keyframe_interval
        with torch.no_grad():
            expected = model.encode_window(torch.from_numpy(clip[None, :frames])).numpy()[0]
        encoder_error = max(encoder_error, float(np.abs(onnx_model.encode_clip(clip[:frames]) - expected).max()))

    keyframes = (long_features.shape[0] - 1 - config.lookahead_frames) // config.keyframe_interval + 1
    style = np.asarray(onnx_model.speaker_style(speakers[0], seed=7), dtype=np.float32)[None]
    draws = onnx_model.token_draws(7)  # with pose tokens: the same draws on both sides
    token_noise = None if draws is None else draws.rows(keyframes)
    with torch.no_grad():
        expected_poses = generate_keyframes(
            model,
            torch.from_numpy(long_features[None]),
            torch.from_numpy(style),
            keyframes,
            None if token_noise is None else torch.from_numpy(token_noise[None]),
        )
    expected_poses_np = expected_poses[0].numpy()
    zero = np.zeros(config.motion_dim, np.float32)
    denormalise = onnx_model.denormalise_motion
    # The export's error: onnxruntime stepped along PyTorch's trajectory (each step fed
    # PyTorch's previous pose, its KV cache its own over the whole run).
    following = onnx_model.generate_keyframes(
        long_features, style[0], start_pose=zero, follow=expected_poses_np, token_noise=token_noise
    )
    decoder_error = float(np.abs(denormalise(following) - denormalise(expected_poses_np)).max())
    # Both free-running: float rounding fed back through an autoregressive model grows
    # at the model's own rate (a model property, reported, not the export's error).
    free = onnx_model.generate_keyframes(long_features, style[0], start_pose=zero, token_noise=token_noise)
    free_error = np.abs(denormalise(free) - denormalise(expected_poses_np)).max(axis=1)
    beyond = np.flatnonzero(free_error > PARITY_TOLERANCE)
    return {
        "encoder_max_abs_error": encoder_error,
        "keyframes": float(keyframes),
        "decoder_max_abs_error_denormalised": decoder_error,
        "free_running_max_abs_difference_denormalised": float(free_error.max()),
        "free_running_keyframes_within_tolerance": float(beyond[0] if beyond.size else keyframes),
    }


def restamp_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="export_onnx.py --restamp", description="an exported model's run-time layers changed, the graphs kept"
    )
    parser.add_argument("--restamp", type=Path, required=True, metavar="MODEL_DIR")
    parser.add_argument("--stance", choices=("on", "off"), required=True, help="planted feet and weight shifts in sessions")
    args = parser.parse_args(argv)
    restamp_stance(args.restamp, args.stance == "on")
    print(f"{args.restamp}: stance {args.stance}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--restamp" in argv:
        return restamp_main(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("-o", "--out", type=Path, required=True)
    parser.add_argument("--store", type=Path, required=True, help="feature store for the parity inputs")
    parser.add_argument("--model-version", default=None)
    parser.add_argument("--min-keyframes", type=int, default=600)
    parser.add_argument(
        "--inference-noise", type=float, default=None,
        help="noise on the fed-back pose in sessions (default: the training input noise); less is smoother, 0 can freeze",
    )  # fmt: skip
    parser.add_argument(
        "--weights", choices=WEIGHTS, default="auto",
        help="the generator's moving-average weights (auto: when the checkpoint has them) or its last step's",
    )  # fmt: skip
    parser.add_argument(
        "--token-temperature", type=float, default=1.0,
        help="pose tokens: the draws' temperature in sessions (1: as trained; lower holds the likeliest poses, 0: always them)",
    )  # fmt: skip
    parser.add_argument(
        "--token-hold-keyframes", type=int, default=1,
        help="pose tokens: keep each draw's noise this many keyframes (1: fresh every keyframe; more: fewer, steadier changes)",
    )  # fmt: skip
    parser.add_argument(
        "--voice-pacing", metavar="MIN,POWER,OFFHAND", default=None,
        help="the arms' pace from the voice's loudness (models/speech/voice_pacing.py): the share of the way an arm goes per "
        "frame in silence, the loudness power, the off hand's power factor, e.g. 0.012,2,4 (the bundled model's; default: off)",
    )  # fmt: skip
    parser.add_argument(
        "--stance", action="store_true",
        help="plant the feet and shift the weight in sessions (models/motion/stance.py; the bundled model's). "
        "On a model already exported: --restamp MODEL_DIR --stance on|off",
    )  # fmt: skip
    args = parser.parse_args(argv)
    pacing = None
    if args.voice_pacing is not None:
        try:
            min_follow, power, offhand = (float(v) for v in args.voice_pacing.split(","))
        except ValueError:
            parser.error("--voice-pacing wants three numbers: MIN,POWER,OFFHAND")
        pacing = {"min_follow": min_follow, "follow_power": power, "offhand_power_factor": offhand}
    export(
        args.checkpoint, args.out, args.model_version, args.store, args.inference_noise, args.weights,
        args.token_temperature, args.token_hold_keyframes, pacing, args.stance,
    )  # fmt: skip
    report = parity(args.checkpoint, args.out, args.store, args.min_keyframes, args.weights)
    (args.out / "parity.json").write_text(json.dumps(report, indent=2) + "\n")
    for key, value in report.items():
        print(f"{key}: {value:.3g}")
    worst = max(report["encoder_max_abs_error"], report["decoder_max_abs_error_denormalised"])
    if worst > PARITY_TOLERANCE:
        print(f"parity FAILED: {worst:.3g} > {PARITY_TOLERANCE}", file=sys.stderr)
        return 1
    print(f"parity ok: largest error {worst:.3g} <= {PARITY_TOLERANCE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
