"""The PyTorch model, the training command, ONNX export and the loader's checks."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from gesturestream.models.speech.onnx_model import ModelLoadError, OnnxGestureModel, TokenDraws  # noqa: E402
from gesturestream.training.config import ModelConfig  # noqa: E402
from gesturestream.training.model import GestureModel, generate_keyframes, gumbel_noise, keyframe_count  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.training]  # PyTorch training runs

SMALL = ModelConfig(d_model=32, heads=2, layers=2, ff_size=64, self_window=6, cross_window=4, lookahead_frames=3, dropout=0.0)
# Keyframes every 3 frames (`train --keyframe-interval 3`): what a lower-latency model would use.
SMALL_EVERY_3 = replace(SMALL, keyframe_interval=3)


@pytest.mark.parametrize("config", [SMALL, SMALL_EVERY_3], ids=["keyframes-every-5", "keyframes-every-3"])
def test_step_decoder_reproduces_the_parallel_decoder_beyond_its_window(config):
    """What trains (band-masked parallel) is what streams (rolling KV cache)."""
    torch.manual_seed(0)
    model = GestureModel(config).eval()
    frames = 160  # 32 or 53 keyframes: several times the 6-keyframe self-attention window
    features = torch.randn(2, frames, config.encoder_input_dim)
    count = keyframe_count(frames, config)
    style = torch.randn(2, config.style_dim)
    free = generate_keyframes(model, features, style, count)
    previous = torch.cat([torch.zeros_like(free[:, :1]), free[:, :-1]], dim=1)
    memory = model.keyframe_memory(model.encode_window(features), count)
    with torch.no_grad():
        parallel = model.decoder.forward_parallel(previous, style, memory)
    assert count > 4 * config.self_window
    assert torch.allclose(parallel, free, atol=1e-5)


@pytest.mark.parametrize("config", [SMALL, SMALL_EVERY_3], ids=["keyframes-every-5", "keyframes-every-3"])
def test_streaming_encoder_steps_give_the_whole_window_numbers(config):
    """What trains (valid convolutions over a zero-padded window) is what streams
    (keyframe-interval steps carrying each level's kept frames, from the zero-padding state)."""
    torch.manual_seed(0)
    model = GestureModel(config).eval()
    features = torch.randn(2, 120, config.encoder_input_dim)
    with torch.no_grad():
        whole = model.encode_window(features)
        state = model.encoder.initial_state(2)
        steps = []
        for start in range(0, 120, config.keyframe_interval):
            encoded, state = model.encoder.forward_stream(features[:, start : start + config.keyframe_interval], state)
            steps.append(encoded)
    assert state.shape == (2, config.encoder_context, config.audio_channels + config.text_channels)
    assert torch.allclose(torch.cat(steps, dim=1), whole, atol=1e-6)
    assert not torch.allclose(whole[:, 60:], model.encode_window(features[:, 60:]), atol=1e-3)  # the state matters


def test_encoder_is_causal_up_to_its_lookahead():
    torch.manual_seed(0)
    model = GestureModel(SMALL).eval()
    features = torch.randn(1, 80, SMALL.encoder_input_dim)
    changed = features.clone()
    changed[:, 50:] += 1.0
    count = keyframe_count(80, SMALL)
    style = torch.zeros(1, SMALL.style_dim)
    a = generate_keyframes(model, features, style, count)
    b = generate_keyframes(model, changed, style, count)
    # keyframe k sees input up to frame 5k + 3: keyframes 0..9 (frames <= 48) are untouched
    last_untouched = (50 - 1 - SMALL.lookahead_frames) // SMALL.keyframe_interval
    assert torch.equal(a[:, : last_untouched + 1], b[:, : last_untouched + 1])
    assert not torch.allclose(a[:, last_untouched + 1], b[:, last_untouched + 1])


def test_training_run_writes_checkpoints_metrics_and_exports_with_parity(tiny_model):
    run = tiny_model["run"]
    assert {"checkpoint.pt", "best.pt", "config.json", "metrics.jsonl"} <= {p.name for p in run.iterdir()}
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("semantic_loss" in r for r in records)
    assert any("val_free_l1" in r for r in records)
    assert any("quality_d" in r for r in records)  # the adversarial phase ran
    parity = json.loads((tiny_model["model"] / "parity.json").read_text())
    assert parity["keyframes"] >= 200
    assert parity["decoder_max_abs_error_denormalised"] <= 1e-4
    assert parity["encoder_max_abs_error"] <= 1e-4
    assert 0 <= parity["free_running_keyframes_within_tolerance"] <= parity["keyframes"]
    assert parity["free_running_max_abs_difference_denormalised"] >= 0


def test_parity_run_can_follow_a_given_trajectory(onnx_model):
    """generate_keyframes(follow=...) feeds the given poses back instead of its own:
    following its own free-running output reproduces it exactly; following other poses
    changes what comes after the first step, not the first step."""
    rng = np.random.default_rng(0)
    features = rng.normal(size=(120, onnx_model.encoder_input_dim)).astype(np.float32)
    style = onnx_model.speaker_style(1, seed=0)
    free = onnx_model.generate_keyframes(features, style)
    np.testing.assert_array_equal(onnx_model.generate_keyframes(features, style, follow=free), free)
    other = onnx_model.generate_keyframes(features, style, follow=np.zeros_like(free))
    np.testing.assert_array_equal(other[0], free[0])
    assert not np.allclose(other[1:], free[1:])


def test_resume_continues_exactly(tiny_model, tmp_path):
    """Stopping and resuming gives the same weights as one uninterrupted run."""
    import argparse

    from gesturestream.training import config as train_config
    from gesturestream.training import train
    from tests.conftest import TINY_TRAINING_ARGS

    def run(out, *extra):
        parser = argparse.ArgumentParser()
        train_config.add_arguments(parser)
        args = [str(tiny_model["store"]), "-o", str(out), *TINY_TRAINING_ARGS, "--threads", "1", "--resume", *extra]
        train.main(parser.parse_args(args))
        return torch.load(out / "checkpoint.pt", weights_only=False)["model"]

    straight = run(tmp_path / "straight")
    run(tmp_path / "resumed", "--stop-after", "9")  # stops inside the generator phase
    resumed = run(tmp_path / "resumed")
    for name, tensor in straight.items():
        assert torch.equal(tensor, resumed[name]), name


def test_weight_average_is_kept_resumed_exactly_and_exported(tiny_model, tmp_path):
    """--ema-decay: each generator step moves the checkpoint's moving average toward the
    new weights by 1 - decay; resuming continues it exactly; export takes it (auto) or
    the last weights (raw), each with parity."""
    import argparse

    from gesturestream.tools import export_onnx
    from gesturestream.training import config as train_config
    from gesturestream.training import train
    from tests.conftest import TINY_TRAINING_ARGS

    decay = 0.6

    def run(out, *extra):
        parser = argparse.ArgumentParser()
        train_config.add_arguments(parser)
        args = [str(tiny_model["store"]), "-o", str(out), *TINY_TRAINING_ARGS, "--threads", "1", "--resume"]
        train.main(parser.parse_args([*args, "--ema-decay", str(decay), *extra]))
        return torch.load(out / "checkpoint.pt", weights_only=False)

    straight = run(tmp_path / "straight")
    before = run(tmp_path / "resumed", "--stop-after", "9")  # inside the generator phase
    after = run(tmp_path / "resumed", "--stop-after", "1")
    for name, average in after["ema_model"].items():
        if average.dtype.is_floating_point:
            expected = before["ema_model"][name].lerp(after["model"][name], 1 - decay)
            torch.testing.assert_close(average, expected, rtol=0, atol=1e-6)
    resumed = run(tmp_path / "resumed")
    for name, tensor in straight["ema_model"].items():
        assert torch.equal(tensor, resumed["ema_model"][name]), name
    assert any(not torch.equal(t, straight["ema_model"][n]) for n, t in straight["model"].items())
    checkpoint, store = str(tmp_path / "straight" / "checkpoint.pt"), str(tiny_model["store"])
    for which in ("auto", "raw"):
        out = tmp_path / f"model-{which}"
        assert export_onnx.main([checkpoint, "-o", str(out), "--store", store, "--min-keyframes", "50", "--weights", which]) == 0
    assert OnnxGestureModel.load(tmp_path / "model-auto").version != OnnxGestureModel.load(tmp_path / "model-raw").version
    with pytest.raises(ValueError, match="no moving-average"):
        export_onnx.generator_weights({"model": {}}, "ema")


def test_exported_metadata_is_what_the_server_checks(onnx_model):
    meta = onnx_model.meta
    for key in (
        "fps",
        "keyframe_interval",
        "lookahead_ms",
        "layout",
        "normalisation",
        "audio_features",
        "cache_shape",
        "model_version",
    ):
        assert key in meta
    assert onnx_model.fps == 30.0 and onnx_model.keyframe_interval == 5
    assert onnx_model.lookahead_frames == 3  # 100 ms at 30 fps
    assert meta["layout"]["names"] == list(onnx_model.layout.skeleton.names)


def test_loader_refuses_mixed_exports(tiny_model, tmp_path):
    import onnx

    mixed = tmp_path / "mixed"
    shutil.copytree(tiny_model["model"], mixed)
    proto = onnx.load(mixed / "decoder_step.onnx")
    meta = json.loads(proto.metadata_props[0].value)
    meta["lookahead_frames"] = 15
    proto.metadata_props[0].value = json.dumps(meta)
    onnx.save(proto, mixed / "decoder_step.onnx")
    with pytest.raises(ModelLoadError, match="differ"):
        OnnxGestureModel.load(mixed)
    (mixed / "encoder.onnx").unlink()
    with pytest.raises(ModelLoadError, match="missing"):
        OnnxGestureModel.load(mixed)


def test_unknown_speaker_gets_the_neutral_style(onnx_model):
    neutral = onnx_model.speaker_style(None, seed=1)
    assert np.array_equal(onnx_model.speaker_style(10_000, seed=1), neutral)
    assert not np.array_equal(onnx_model.speaker_style(0, seed=1), neutral)
    assert not np.array_equal(onnx_model.speaker_style(0, seed=2), onnx_model.speaker_style(0, seed=1))


def test_distributed_training_runs_under_torchrun(tiny_model, tmp_path):
    """Two gloo ranks on CPU: the DDP path users take on several machines."""
    import subprocess
    import sys

    from tests.conftest import TINY_TRAINING_ARGS

    args = list(TINY_TRAINING_ARGS)
    args[args.index("--steps") + 1] = "6"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "-m", "gesturestream.tools.cli", "train"]
    command += [str(tiny_model["store"]), "-o", str(tmp_path / "ddp"), *args, "--threads", "1"]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stderr[-2000:]
    state = torch.load(tmp_path / "ddp" / "checkpoint.pt", weights_only=False)
    assert state["step"] == 6 + 4


def test_evaluate_command_writes_the_table_checks_and_plots(tiny_model, tmp_path, capsys):
    """`gesturestream evaluate` end to end on the tiny run: every metric for the model and
    the four baselines, the model-card checks, a printed table and the plots."""
    import argparse

    from gesturestream.training import evaluate

    parser = argparse.ArgumentParser()
    evaluate.add_arguments(parser)
    out = tmp_path / "eval"
    store, model, checkpoint = str(tiny_model["store"]), str(tiny_model["model"]), str(tiny_model["run"] / "best.pt")
    args = parser.parse_args([store, "--model", model, "--checkpoint", checkpoint, "--seeds", "2", "-o", str(out)])
    assert evaluate.run(args) == 0
    report = json.loads((out / "report.json").read_text())
    methods = report["methods"]
    assert set(methods) == {"model", "ground_truth", "mean_pose", "shifted_gt", "random_clip"}
    for name in ("l1_position_cm", "l2_rotation_rad", "fgd", "diversity_cm", "beat_alignment", "jerk_cm_s3"):
        assert all(np.isfinite(row[name]) for row in methods.values()), name
    assert "semantic_distance" in methods["model"] and "quality_real_probability" in methods["model"]
    assert methods["ground_truth"]["l1_position_cm"] == 0 and methods["mean_pose"]["diversity_cm"] == 0
    assert methods["model"]["l1_position_cm"] > 0 and "multimodality_cm" in methods["model"]
    checks = report["checks"]
    assert 0 <= checks["speaker_classifier"]["accuracy"] <= 1 and checks["trigger_words"]["chance"] > 0
    assert checks["model_speed_speech_cm_s"] is not None
    assert (out / "metrics.png").stat().st_size > 0
    assert "| model |" in capsys.readouterr().out


@pytest.mark.parametrize("passes", [2, 3, 4])
def test_each_feedback_pass_puts_a_copying_decoder_one_keyframe_further_behind(passes):
    """The scheduled-sampling inputs of ``train --feedback-passes N``: a decoder that only
    copies the pose it is given (the mean-pose collapse's shortcut) reads poses N - 1
    keyframes old where every token is its own, so the loss sees its lag; where no
    token is its own, it reads the truth."""
    from gesturestream.training.train import scheduled_sampling_inputs

    target = torch.arange(1.0, 13.0).reshape(1, 12, 1)

    def copy(previous):
        return previous

    everyone = scheduled_sampling_inputs(copy, target, lambda: torch.ones(1, 12, 1, dtype=torch.bool), passes)
    lag = passes - 1
    assert torch.equal(everyone[0, lag:, 0], target[0, :-lag, 0])
    assert torch.equal(everyone[0, :lag, 0], torch.zeros(lag))
    nobody = scheduled_sampling_inputs(copy, target, lambda: torch.zeros(1, 12, 1, dtype=torch.bool), passes)
    assert torch.equal(nobody, target)


def test_a_decoder_trained_without_pose_feedback_ignores_the_pose_it_is_given(tiny_model, tmp_path):
    """`train --pose-feedback 0`: the pose input's weights stay zero through training and
    export, so the streamed decoder step gives the same keyframes whatever poses it is
    fed (here its own free run, then zeros): no history to copy, no exposure bias."""
    import argparse

    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.tools import export_onnx
    from gesturestream.training import config as train_config
    from gesturestream.training import train
    from tests.conftest import TINY_TRAINING_ARGS

    parser = argparse.ArgumentParser()
    train_config.add_arguments(parser)
    run = tmp_path / "run"
    args = [str(tiny_model["store"]), "-o", str(run), *TINY_TRAINING_ARGS, "--threads", "1", "--pose-feedback", "0"]
    train.main(parser.parse_args(args))
    state = torch.load(run / "best.pt", weights_only=False)["model"]
    assert not state["decoder.pose_in.weight"].any()
    assert state["decoder.pose_in.bias"].any()  # the rest trained
    assert export_onnx.main([str(run / "best.pt"), "-o", str(tmp_path / "model"), "--store", str(tiny_model["store"])]) == 0
    model = OnnxGestureModel.load(tmp_path / "model")
    features = np.random.default_rng(0).normal(size=(120, model.encoder_input_dim)).astype(np.float32)
    style = model.speaker_style(1, seed=0)
    free = model.generate_keyframes(features, style)
    np.testing.assert_array_equal(model.generate_keyframes(features, style, follow=np.zeros_like(free)), free)


def test_a_conditional_quality_discriminator_reads_each_keyframes_audio(tiny_model, tmp_path):
    """`train --conditional-quality 1`: the discriminator's verdict on the same motion
    depends on the audio under it (an unconditioned one cannot tell a pause from speech),
    the run trains with it, and `evaluate` reads it back from the checkpoint."""
    import argparse

    from gesturestream.training import config as train_config
    from gesturestream.training import evaluate, train
    from gesturestream.training.model import QualityDiscriminator
    from tests.conftest import TINY_TRAINING_ARGS

    torch.manual_seed(0)
    conditional = QualityDiscriminator(12, d=16, audio_dim=8).eval()
    keyframes = torch.randn(1, 10, 12)
    speech, pause = torch.randn(1, 10, 8), torch.zeros(1, 10, 8)
    with torch.no_grad():
        assert float(conditional(keyframes, speech)) != float(conditional(keyframes, pause))
        plain = QualityDiscriminator(12, d=16).eval()
        assert float(plain(keyframes, speech)) == float(plain(keyframes, pause))  # the thesis's: motion only
    with pytest.raises(ValueError, match="audio"):
        conditional(keyframes)

    parser = argparse.ArgumentParser()
    train_config.add_arguments(parser)
    run = tmp_path / "run"
    args = [str(tiny_model["store"]), "-o", str(run), *TINY_TRAINING_ARGS, "--threads", "1", "--conditional-quality", "1"]
    args += ["--adversarial-from", "0.1"]
    train.main(parser.parse_args(args))
    state = torch.load(run / "best.pt", weights_only=False)
    assert state["train_config"]["conditional_quality"] == 1 and "audio.weight" in state["quality"]
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("quality_d" in row for row in metrics)  # the adversarial steps ran with it
    evaluate_parser = argparse.ArgumentParser()
    evaluate.add_arguments(evaluate_parser)
    out = tmp_path / "eval"
    evaluate_args = [str(tiny_model["store"]), "--model", str(tiny_model["model"]), "--checkpoint", str(run / "best.pt")]
    assert evaluate.run(evaluate_parser.parse_args([*evaluate_args, "--seeds", "2", "--no-checks", "-o", str(out)])) == 0
    report = json.loads((out / "report.json").read_text())
    assert 0 <= report["methods"]["model"]["quality_real_probability"] <= 1


def test_pose_tokens_draw_what_the_noise_says_and_the_step_decoder_draws_what_trains():
    """`--pose-tokens K`: a keyframe's pose is a drawn token's (argmax of logits + the
    Gumbel noise given) plus a regressed detail. The step decoder and the parallel one
    draw the same tokens from the same noise (what trains is what streams); other noise
    draws other poses; a given token sets the pose (teacher forcing)."""
    config = replace(SMALL, pose_tokens=6)
    torch.manual_seed(0)
    model = GestureModel(config).eval()
    with torch.no_grad():  # tokens that matter: an untrained embedding is small beside the state
        model.decoder.token_in.weight.mul_(20)
    frames = 120
    features = torch.randn(2, frames, config.encoder_input_dim)
    count = keyframe_count(frames, config)
    style = torch.randn(2, config.style_dim)
    noise = gumbel_noise((2, count, 6), features, torch.Generator().manual_seed(1))
    free = generate_keyframes(model, features, style, count, noise)
    assert torch.equal(free, generate_keyframes(model, features, style, count, noise))
    previous = torch.cat([torch.zeros_like(free[:, :1]), free[:, :-1]], dim=1)
    memory = model.keyframe_memory(model.encode_window(features), count)
    with torch.no_grad():
        parallel = model.decoder.forward_parallel(previous, style, memory, token_noise=noise)
        hidden = model.decoder.hidden_parallel(previous, style, memory)
        drawn = torch.argmax(model.decoder.token_out(hidden) + noise, dim=-1)
        forced = model.decoder.forward_parallel(previous, style, memory, tokens=drawn)
        other_token = model.decoder.forward_parallel(previous, style, memory, tokens=(drawn + 1) % 6)
    assert torch.allclose(parallel, free, atol=1e-5) and torch.allclose(forced, free, atol=1e-5)
    assert (other_token - forced).abs().amax() > 0.1
    assert len(torch.unique(drawn)) > 1
    other_noise = generate_keyframes(model, features, style, count, noise.flip(-1))
    assert (other_noise - free).abs().amax() > 0.1


def test_training_with_pose_tokens_teaches_the_draw_and_exports_it(tiny_token_model):
    """A run with `--pose-tokens 4` (the fixture: trained, exported, parity-checked with
    the same draws on both sides): the checkpoint keeps the arms' clusters, the records
    the draw's loss and how often tokens change, the export draws from a seed's noise."""
    from gesturestream.training import train

    run = tiny_token_model["run"]
    state = torch.load(run / "best.pt", weights_only=False)
    assert state["model_config"]["pose_tokens"] == 4
    arm_channels = train.token_channels(state["store_meta"]["layout"])
    assert state["token_centers"].shape == (4, len(arm_channels))
    assert 0 < len(arm_channels) < state["model_config"]["motion_dim"]  # the arms' channels
    metrics = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert any("token" in row for row in metrics)
    validation = [row for row in metrics if "val_forced_token_accuracy" in row]
    assert validation and 0 <= validation[-1]["val_forced_token_accuracy"] <= 1
    assert 0 <= validation[-1]["val_free_token_changes"] <= 1
    model = OnnxGestureModel.load(tiny_token_model["model"])
    assert model.pose_tokens == 4 and model.token_draws(0) is not None
    features = np.random.default_rng(0).standard_normal((120, model.encoder_input_dim)).astype(np.float32)
    style = model.speaker_style(0, 0)
    same = model.generate_keyframes(features, style, seed=3)
    np.testing.assert_array_equal(same, model.generate_keyframes(features, style, seed=3))
    greedy = model.generate_keyframes(features, style, token_noise=np.zeros((same.shape[0], 4), np.float32))
    assert not np.array_equal(same, greedy)  # the draw matters
    model.token_temperature = 0.0  # export --token-temperature 0: always the likeliest token
    np.testing.assert_array_equal(model.generate_keyframes(features, style, seed=3), greedy)
    rows = TokenDraws(4, 3, 1.0, hold_keyframes=3).rows(7)  # export --token-hold-keyframes 3
    assert np.array_equal(rows[0], rows[2]) and not np.array_equal(rows[2], rows[3]) and np.array_equal(rows[3], rows[5])
