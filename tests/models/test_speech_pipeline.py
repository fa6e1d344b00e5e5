"""The per-session streaming pipeline on a real exported model (onnxruntime)."""

import numpy as np
import pytest

pytest.importorskip("torch")  # the tiny model is trained in the suite

from gesturestream.models.motion.rotations import quat_conjugate, quat_multiply
from gesturestream.models.speech.pipeline import SpeechPipeline, samples_needed_for_frame
from gesturestream.models.speech.pipeline_phases import KEYFRAMES
from gesturestream.models.speech.words import TimedWord
from gesturestream.tools.client.speech_files import read_word_file
from gesturestream.tools.commands.generate import generate_frames
from tests.corpus_helpers import speechlike

pytestmark = pytest.mark.unit

WORDS = [TimedWord(0.4, 0.8, "hello"), TimedWord(0.9, 1.3, "there"), TimedWord(2.6, 3.1, "thanks")]


def _run(model, vectors, audio, chunks, rate=16000, words=WORDS, late_words=(), **options):
    pipeline = SpeechPipeline(model, vectors, input_rate_hz=rate, **options)
    pipeline.push_words(words)
    frames, position = [], 0
    pending_late = sorted(late_words, key=lambda w: w[0])
    for size in chunks:
        pipeline.push_audio(audio[position : position + size])
        position += size
        while pending_late and pending_late[0][0] <= position / rate:
            pipeline.push_words([pending_late.pop(0)[1]])
        pipeline.run_until_blocked()
        frames += pipeline.take_frames()
    pipeline.push_audio(audio[position:])
    pipeline.finish()
    pipeline.run_until_blocked()
    return frames + pipeline.take_frames()


def _same(a, b):
    return len(a) == len(b) and all(
        np.array_equal(x.rotations, y.rotations) and np.array_equal(x.translations, y.translations)
        for x, y in zip(a, b, strict=True)
    )


@pytest.mark.parametrize("model_fixture", ["onnx_model", "token_onnx_model", "paced_onnx_model", "stance_onnx_model"])
def test_random_chunking_gives_identical_frames_and_matches_generate(request, model_fixture, word_vectors):
    """Also for a model with pose tokens: a session's draws are its seed's, keyframe by
    keyframe, whatever the chunking; with voice pacing (its loudness and held joints run
    frame by frame, whatever the pieces); and with a stance (its feet and shifts too)."""
    onnx_model = request.getfixturevalue(model_fixture)
    audio = speechlike(6.2, 16000, 4).astype(np.float32)
    rng = np.random.default_rng(1)
    chunks = rng.integers(16, 32_000, size=400)  # 1 ms .. 2 s
    reference = _run(onnx_model, word_vectors, audio, [len(audio)], speaker=1, seed=5)
    chunked = _run(onnx_model, word_vectors, audio, chunks.tolist(), speaker=1, seed=5)
    assert _same(reference, chunked)
    offline = generate_frames(onnx_model, word_vectors, audio, 16000, WORDS, speaker=1, seed=5)
    assert _same(reference, offline)
    assert [f.seq for f in offline] == list(range(len(offline)))
    assert offline[10].time_s == pytest.approx(10 / 30)


@pytest.mark.parametrize("words_wait_s", [0.0, 0.5])
def test_a_frame_is_made_once_the_samples_it_needs_have_arrived_and_not_before(onnx_model, word_vectors, words_wait_s):
    """``samples_needed_for_frame`` (what ``ready.model`` reports as latency) is tight,
    streaming 20 ms chunks: encoder blocks end where a keyframe's look-ahead ends (a
    zero lead row shifts them), and the frames are exactly the whole clip's."""
    audio = speechlike(3.0, 16000, 3).astype(np.float32)
    whole = _run(onnx_model, word_vectors, audio, [len(audio)], words=(), words_wait_s=words_wait_s)
    interval = onnx_model.keyframe_interval
    assert (onnx_model.lookahead_frames + 1) % interval, "this model's blocks would start at frame 0 anyway"
    for frame in range(1, 3 * interval + 1):
        needed = samples_needed_for_frame(onnx_model, frame, words_wait_s)
        made = []
        for count in (needed - 1, needed):
            pipeline = SpeechPipeline(onnx_model, word_vectors, words_wait_s=words_wait_s)
            frames = []
            for start in range(0, count, 320):  # 20 ms chunks, as a microphone sends
                pipeline.push_audio(audio[start : min(start + 320, count)])
                pipeline.run_until_blocked()
                frames += pipeline.take_frames()
            made.append(len(frames) > frame)
            assert _same(frames, whole[: len(frames)])
        assert made == [False, True], (frame, needed)


@pytest.mark.parametrize(("seconds", "rate"), [(3.0, 16000), (2.71, 44100), (1.33, 8000), (0.05, 22050)])
def test_frame_count_is_fps_times_duration(onnx_model, word_vectors, seconds, rate):
    audio = speechlike(seconds, rate, 2).astype(np.float32)
    frames = _run(onnx_model, word_vectors, audio, [rate // 3] * 20, rate=rate)
    assert len(frames) == int(len(audio) * 30 // rate)


def test_late_words_within_the_wait_count_and_missing_words_do_not_stall(onnx_model, word_vectors):
    audio = speechlike(4.0, 16000, 1).astype(np.float32)
    chunk = [320] * 400  # 20 ms, like a live microphone
    upfront = _run(onnx_model, word_vectors, audio, chunk, words_wait_s=1.0, speaker=0)
    # each word arrives 0.3 s after it ends: within 1 s of its start, the wait
    late_words = [(w.end_s + 0.3, w) for w in WORDS]
    late = _run(onnx_model, word_vectors, audio, chunk, words=[], late_words=late_words, words_wait_s=1.0, speaker=0)
    assert _same(upfront, late)
    too_late = _run(onnx_model, word_vectors, audio, chunk, words=[], late_words=late_words, words_wait_s=0.0, speaker=0)
    assert not _same(too_late, upfront)  # with no wait they come too late to count
    none = _run(onnx_model, word_vectors, audio, chunk, words=[], words_wait_s=1.0, speaker=0)
    assert len(none) == len(upfront)
    assert not _same(none, upfront)  # the words did change the motion


def _angles(frames):
    rotations = np.stack([f.rotations for f in frames])
    relative = quat_multiply(quat_conjugate(rotations[:-1]), rotations[1:])
    return 2 * np.arccos(np.clip(np.abs(relative[..., 3]), 0, 1))  # (F-1, J) per-frame angle steps


def test_speaker_and_gain_changes_glide_without_a_pop(onnx_model, word_vectors):
    audio = speechlike(6.0, 16000, 3).astype(np.float32)
    steady_a = _run(onnx_model, word_vectors, audio, [16000] * 6, speaker=0, seed=2)
    steady_b = _run(onnx_model, word_vectors, audio, [16000] * 6, speaker=1, seed=2, gain=2.0)
    pipeline = SpeechPipeline(onnx_model, word_vectors, speaker=0, seed=2)
    frames = []
    for second in range(6):
        if second == 3:
            pipeline.set_style(speaker=1, gain=2.0)
        pipeline.push_audio(audio[second * 16000 : (second + 1) * 16000])
        pipeline.run_until_blocked()
        frames += pipeline.take_frames()
    pipeline.finish()
    pipeline.run_until_blocked()
    frames += pipeline.take_frames()
    switched = _angles(frames).max(axis=1)
    ceiling = max(_angles(steady_a).max(), _angles(steady_b).max())
    assert switched.max() <= 1.05 * ceiling  # no step larger than steady motion of either style
    assert not _same(frames, steady_a)


def test_gain_zero_holds_the_mean_pose(onnx_model, word_vectors):
    audio = speechlike(2.0, 16000, 3).astype(np.float32)
    frames = _run(onnx_model, word_vectors, audio, [8000] * 4, gain=0.0)
    rotations = np.stack([f.rotations for f in frames])
    assert np.abs(np.abs(np.sum(rotations * rotations[:1], axis=-1)) - 1).max() < 1e-6


@pytest.mark.parametrize("model_fixture", ["onnx_model", "stance_onnx_model"])
def test_keyframes_framed_as_a_batch_equal_one_session_at_a_time(request, model_fixture, word_vectors):
    """The runner's keyframes phase turns the new keyframes of many sessions into frames
    in one vectorised call; each session (own gain glide, own history; with a stance its
    own feet and shifts) must get exactly the frames it gets alone, keyframe by keyframe."""
    onnx_model = request.getfixturevalue(model_fixture)

    def frame_together(pipelines):
        rows = [(p, row) for p in pipelines if (row := KEYFRAMES.take(p)) is not None]
        if not rows:
            return
        for (pipeline, _), result in zip(rows, KEYFRAMES.compute(onnx_model, [r for _, r in rows]), strict=True):
            KEYFRAMES.accept(pipeline, result)

    rng = np.random.default_rng(1)
    options = [dict(speaker=0, gain=1.0), dict(speaker=1, gain=2.5), dict(speaker=None, gain=0.4)]
    alone = [SpeechPipeline(onnx_model, word_vectors, **o) for o in options]
    together = [SpeechPipeline(onnx_model, word_vectors, **o) for o in options]
    together[1].set_style(gain=0.0)  # one of them mid-glide
    alone[1].set_style(gain=0.0)
    alone_frames: list[list] = [[] for _ in alone]
    for _ in range(8):
        poses = rng.standard_normal((3, onnx_model.motion_dim)).astype(np.float32)
        states = [onnx_model.empty_state() for _ in range(3)]
        for pipeline, pose, state in zip(together, poses, states, strict=True):
            pipeline.accept_decoded(pose, state)
        if rng.random() < 0.5:  # sometimes several keyframes pile up before framing
            frame_together(together)
        for pipeline, pose, state, frames in zip(alone, poses, states, alone_frames, strict=True):
            pipeline.accept_decoded(pose, state)
            frames += pipeline.take_frames()
    frame_together(together)
    for frames, pipeline in zip(alone_frames, together, strict=True):
        framed_together = pipeline.take_frames()
        assert len(framed_together) == 1 + 7 * onnx_model.keyframe_interval
        assert _same(frames, framed_together)


def test_unknown_speaker_is_neutral_and_seeds_differ(onnx_model, word_vectors):
    audio = speechlike(2.0, 16000, 3).astype(np.float32)
    neutral = _run(onnx_model, word_vectors, audio, [16000] * 2, speaker=None, seed=0)
    assert _same(neutral, _run(onnx_model, word_vectors, audio, [16000] * 2, speaker=4242, seed=0))
    assert not _same(neutral, _run(onnx_model, word_vectors, audio, [16000] * 2, speaker=None, seed=1))


def test_batched_model_calls_give_the_same_numbers_as_single_ones(onnx_model):
    """The scheduler stacks sessions; a session's result must not depend on its company."""
    rng = np.random.default_rng(0)
    features = rng.standard_normal((6, onnx_model.keyframe_interval, onnx_model.encoder_input_dim)).astype(np.float32)
    encoder_states = rng.standard_normal((6, *onnx_model.encoder_state_shape)).astype(np.float32)
    together = onnx_model.encode(features, encoder_states)
    for i in range(6):
        alone = onnx_model.encode(features[i : i + 1], encoder_states[i : i + 1])
        assert np.array_equal(together[0][i], alone[0][0]) and np.array_equal(together[1][i], alone[1][0])
    states = [onnx_model.empty_state() for _ in range(6)]
    args = (
        rng.standard_normal((6, onnx_model.motion_dim)).astype(np.float32),
        rng.standard_normal((6, onnx_model.style_dim)).astype(np.float32),
        rng.standard_normal((6, onnx_model.cross_window, onnx_model.d_model)).astype(np.float32),
    )
    poses, _ = onnx_model.decode_steps(*args, states)
    for i in range(6):
        single, _ = onnx_model.decode_steps(args[0][i : i + 1], args[1][i : i + 1], args[2][i : i + 1], [states[i]])
        assert np.array_equal(single[0], poses[i])


@pytest.mark.slow
@pytest.mark.parametrize("trained", ["tiny_model", "tiny_token_model"])
def test_batched_generation_of_many_files_equals_one_at_a_time(request, trained, word_vectors, tmp_path):
    """`gesturestream generate A.wav B.wav C.wav -o DIR --processes 2`: each BVH is
    byte-identical to the file's own one-clip run (words from each <stem>.tsv); with
    pose tokens too (each session draws its own)."""
    import argparse

    from gesturestream.models.motion.bvh import write_bvh
    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.tools.commands import generate
    from tests.corpus_helpers import write_wav

    tiny_model = request.getfixturevalue(trained)
    onnx_model = OnnxGestureModel.load(tiny_model["model"])
    wavs = []
    for index, (seconds, rate) in enumerate([(2.0, 16000), (3.1, 22050), (1.2, 48000)]):
        path = tmp_path / f"clip{index}.wav"
        write_wav(path, speechlike(seconds, rate, 10 + index), rate)
        wavs.append(path)
    (tmp_path / "clip1.tsv").write_text("0.4\t0.9\thello\n1.5\t2.0\tthanks\n")
    parser = argparse.ArgumentParser()
    generate.add_arguments(parser)
    out_dir = tmp_path / "out"
    argv = [*map(str, wavs), "-o", str(out_dir), "--model", str(tiny_model["model"]), "--speaker", "1", "--processes", "2"]
    assert generate.run(parser.parse_args(argv)) == 0
    for path in wavs:
        samples, rate = generate.read_speech_float(path)
        words = read_word_file(path.with_suffix(".tsv")) if path.with_suffix(".tsv").exists() else ()
        alone = generate.generate_frames(onnx_model, word_vectors, samples, rate, words, speaker=1, seed=0)
        write_bvh(tmp_path / "alone.bvh", generate.frames_to_bvh(onnx_model, alone))
        assert (out_dir / f"{path.stem}.bvh").read_bytes() == (tmp_path / "alone.bvh").read_bytes()
    assert len(alone) == int(1.2 * 30)


@pytest.mark.parametrize("model_fixture", ["onnx_model", "paced_onnx_model"])
def test_features_computed_for_many_sessions_in_one_call_equal_each_alone(request, model_fixture, word_vectors):
    """The batch runner defers every session's feature windows and computes them in one
    call per pass (models/speech/pipeline_phases.FEATURES): each session's frames must be
    exactly those of the same audio through a pipeline on its own (with voice pacing
    too: its loudness arrives with the batch's features)."""
    onnx_model = request.getfixturevalue(model_fixture)
    from gesturestream.models.speech.batch import (
        AudioChunk,
        BatchRunner,
        BatchSession,
        CollectedMetrics,
        EndOfInput,
        PipelineOptions,
    )
    from gesturestream.models.speech.pipeline import generate_offline

    rates = (16000, 22050, 48000)
    audio = [speechlike(2.5 + index, rate, seed=index).astype(np.float32) for index, rate in enumerate(rates)]
    delivered: dict[str, list] = {str(i): [] for i in range(len(rates))}
    runner = BatchRunner(onnx_model, word_vectors, 8, CollectedMetrics(), lambda sid, w, f: delivered[sid].extend(f),
                         lambda sid, w, e: pytest.fail(f"{sid}: {e!r}"))  # fmt: skip
    works = {}
    for index, rate in enumerate(rates):
        works[str(index)] = BatchSession(
            PipelineOptions(speaker=index, seed=index, gain=1.0, input_rate_hz=rate, words_wait_s=0.0)
        )
        runner.add(str(index), works[str(index)])
    chunks = [np.array_split(a, 7) for a in audio]
    for step in range(7):  # interleaved, as sessions' audio arrives
        for index in range(len(rates)):
            works[str(index)].queue(AudioChunk(chunks[index][step]))
        while runner.run_pass():
            pass
    for index in range(len(rates)):
        works[str(index)].queue(EndOfInput())
    while runner.run_pass():
        pass
    for index, rate in enumerate(rates):
        alone = generate_offline(onnx_model, word_vectors, audio[index], rate, speaker=index, seed=index)
        assert len(delivered[str(index)]) == len(alone)
        assert _same(delivered[str(index)], alone)


@pytest.mark.parametrize("share_s", [None, 0.05])
def test_a_backlog_is_taken_a_bounded_share_a_pass_with_the_same_frames(onnx_model, word_vectors, monkeypatch, share_s):
    """A server that fell behind finds seconds of a session's audio waiting: a pass takes
    at most MAX_AUDIO_PER_PASS_S of it (one huge pass cost more per second of audio and
    made it fall further behind), reports that input waits even when it could do no model
    work yet (0.05 s shares: so its caller runs another pass), and the frames are those of
    the clip alone."""
    from gesturestream.models.speech import batch
    from gesturestream.models.speech.batch import (
        AudioChunk,
        BatchRunner,
        BatchSession,
        CollectedMetrics,
        EndOfInput,
        PipelineOptions,
    )
    from gesturestream.models.speech.pipeline import generate_offline

    if share_s is not None:
        monkeypatch.setattr(batch, "MAX_AUDIO_PER_PASS_S", share_s)
    share = batch.MAX_AUDIO_PER_PASS_S

    rate = 16000
    audio = speechlike(3.0, rate, seed=7).astype(np.float32)
    delivered: list = []
    runner = BatchRunner(onnx_model, word_vectors, 8, CollectedMetrics(), lambda sid, w, f: delivered.extend(f),
                         lambda sid, w, e: pytest.fail(f"{sid}: {e!r}"))  # fmt: skip
    work = BatchSession(PipelineOptions(speaker=1, seed=2, gain=1.0, input_rate_hz=rate, words_wait_s=0.0))
    runner.add("s", work)
    chunk = rate // 50
    for start in range(0, len(audio), chunk):
        work.queue(AudioChunk(audio[start : start + chunk]))
    work.queue(EndOfInput())
    passes = 0
    while True:
        waiting_before = sum(item.samples for item in work.inbox)
        more = runner.run_pass()
        passes += 1
        taken = waiting_before - sum(item.samples for item in work.inbox)
        assert taken <= share * rate + chunk
        if not more:
            break
    assert not work.inbox
    assert passes >= len(audio) / (share * rate + chunk)
    alone = generate_offline(onnx_model, word_vectors, audio, rate, speaker=1, seed=2)
    assert _same(delivered, alone)
