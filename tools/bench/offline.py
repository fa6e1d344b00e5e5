"""``gesturestream bench --scenario offline`` and ``stream`` (in process, no sockets):
the cost of one decoder step and one encoder block at several batch sizes (per call and
per session), offline generation speed over audio lengths and sample rates (times real
time), memory per session (traced allocations of N live pipelines mid-stream, over N),
and the inference side of N streaming sessions driven as the server's runner drives
them (``streaming_cost``)."""

from __future__ import annotations

import json
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.tools.bench.speech import percentiles, test_audio, test_words


def offline(model_dir: Path | None, repeats: int = 5) -> dict[str, Any]:
    from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.speech.word_vectors import WordVectors
    from gesturestream.tools.bench.flops import arithmetic_report

    model = OnnxGestureModel.load(model_dir or DEFAULT_MODEL_DIR)
    vectors = WordVectors.load()
    result: dict[str, Any] = {"model_version": model.version, **_model_call_times(model)}
    result["offline_generation"] = _offline_speed(model, vectors, repeats)
    result["offline_batch"] = _batch_generation(model.directory)
    result["memory_per_session_kb"] = _memory_per_session_kb(model, vectors)
    result["arithmetic"] = arithmetic_report(model)
    return result


def _model_call_times(model: Any) -> dict[str, list[dict[str, Any]]]:
    """The decoder step's and the encoder block's call times at batches of 1 to 100."""
    rng = np.random.default_rng(0)
    result: dict[str, list[dict[str, Any]]] = {"decoder_step": [], "encoder_block": []}
    for batch in (1, 8, 32, 100):
        states = [model.empty_state() for _ in range(batch)]
        pose = rng.standard_normal((batch, model.motion_dim)).astype(np.float32)
        style = rng.standard_normal((batch, model.style_dim)).astype(np.float32)
        memory = rng.standard_normal((batch, model.cross_window, model.d_model)).astype(np.float32)
        block = rng.standard_normal((batch, model.keyframe_interval, model.encoder_input_dim)).astype(np.float32)
        encoder_state = np.repeat(model.initial_encoder_state[None], batch, axis=0)
        step_times, block_times = [], []
        for _ in range(max(20, 400 // batch)):
            began = time.perf_counter()
            _, states = model.decode_steps(pose, style, memory, states)
            step_times.append(time.perf_counter() - began)
            began = time.perf_counter()
            model.encode(block, encoder_state)
            block_times.append(time.perf_counter() - began)
        for key, times in (("decoder_step", step_times), ("encoder_block", block_times)):
            per_session_ms = round(1000 * float(np.median(times)) / batch, 4)
            result[key].append({"batch": batch, "call_ms": percentiles(times), "per_session_ms_p50": per_session_ms})
    return result


def _offline_speed(model: Any, vectors: Any, repeats: int) -> list[dict[str, Any]]:
    """``generate``'s speed on 5 s to 2 min of test speech at three sample rates."""
    from gesturestream.models.speech.words import TimedWord
    from gesturestream.tools.commands.generate import generate_frames

    speed = []
    for seconds in (5.0, 30.0, 120.0):
        for rate in (16000, 44100, 48000):
            audio = test_audio(seconds, rate)
            words = [TimedWord(w["start_s"], w["end_s"], w["word"]) for w in test_words(seconds)]
            times = []
            for _ in range(repeats if seconds < 100 else 2):
                began = time.perf_counter()
                frames = generate_frames(model, vectors, audio, rate, words, speaker=0, seed=0)
                times.append(time.perf_counter() - began)
            median = float(np.median(times))
            speed.append(
                {
                    "audio_s": seconds,
                    "sample_rate_hz": rate,
                    "frames": len(frames),
                    "seconds_p50": round(median, 3),
                    "times_real_time": round(seconds / median, 1),
                }
            )
            print(json.dumps(speed[-1]), flush=True)
    return speed


def _memory_per_session_kb(model: Any, vectors: Any, count: int = 50) -> float:
    """Memory per live session: ``count`` pipelines holding 5 s of streamed state each."""
    from gesturestream.models.speech.pipeline import SpeechPipeline

    audio = test_audio(5.0, 16000)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    pipelines = []
    for index in range(count):
        pipeline = SpeechPipeline(model, vectors, speaker=index % 8, seed=index)
        pipeline.push_audio(audio)
        pipeline.run_until_blocked()
        pipeline.take_frames()
        pipelines.append(pipeline)
    after = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    return round((after - before) / count / 1024, 1)


def streaming_cost(
    model_dir: Path | None,
    counts: list[int],
    seconds: float,
    chunk_ms: float,
    passes_per_chunk: int = 1,
    face: bool = False,
) -> list[dict[str, Any]]:
    """The inference side alone, in this process, no sockets: N sessions each pushing a
    ``chunk_ms`` chunk per tick, their starts spread over a second (as independent users
    start), then passes until no work. ``passes_per_chunk`` 1: every session's chunk of a
    tick, then passes (as ``--inference-pass-ms`` = chunk_ms); P > 1: P rounds of passes
    per tick, each after a 1/P share of the sessions' chunks (passes chunk_ms / P apart;
    P = N: a pass per arrival). CPU seconds per second of audio: a quieter measure of a
    lever than the socket bench's totals. ``face``: every session with the bundled face too."""
    from gesturestream.models.face.model import load_face_model
    from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.speech.word_vectors import WordVectors

    model = OnnxGestureModel.load(model_dir or DEFAULT_MODEL_DIR)
    vectors = WordVectors.load()
    face_model = load_face_model() if face else None
    rows = []
    for count in counts:
        made, decoder_batch, cpu_s = _stream_sessions(model, vectors, face_model, count, seconds, chunk_ms, passes_per_chunk)
        rows.append(
            {
                "sessions": count,
                "audio_s": seconds,
                "chunk_ms": chunk_ms,
                "passes_per_chunk": passes_per_chunk,
                "face": face,
                "frames": made,
                "cpu_percent_of_a_core": round(100 * cpu_s / seconds, 1),
                "per_session_percent": round(100 * cpu_s / seconds / count, 3),
                "decoder_batch_p50": decoder_batch,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


def _stream_sessions(
    model: Any, vectors: Any, face_model: Any, count: int, seconds: float, chunk_ms: float, passes_per_chunk: int
) -> tuple[int, float, float]:
    """``count`` sessions streamed through one BatchRunner: frames made, the decoder's
    median batch, CPU seconds."""
    from gesturestream.models.speech.batch import AudioChunk, BatchRunner, BatchSession, CollectedMetrics, PipelineOptions

    audio = test_audio(seconds + 1.0, 16000)
    chunk = max(1, round(chunk_ms * 16))
    ticks = int(seconds * 1000 / chunk_ms)
    made = [0]

    def deliver(session_id: str, work: BatchSession, frames: list[Any]) -> None:
        made[0] += len(frames)

    def fail(session_id: str, work: BatchSession, error: BaseException) -> None:
        raise error

    metrics = CollectedMetrics()
    runner = BatchRunner(model, vectors, max(1, count), metrics, deliver, fail, face_model)
    works = []
    for index in range(count):
        work = BatchSession(PipelineOptions(index % 8, index, 1.0, 16000, words_wait_s=0.0, face=face_model is not None))
        runner.add(str(index), work)
        works.append(work)
    first_tick = [int(i / count * 1000 / chunk_ms) for i in range(count)]  # session i starts i / N s late
    sent = [0] * count
    cpu_began = time.process_time()
    for tick in range(ticks):
        for share in range(passes_per_chunk):
            for index in range(share, count, passes_per_chunk):
                if tick >= first_tick[index]:
                    works[index].queue(AudioChunk(audio[sent[index] * chunk : (sent[index] + 1) * chunk]))
                    sent[index] += 1
            while runner.run_pass():
                pass
    cpu_s = time.process_time() - cpu_began
    decoder_batch = float(np.median(metrics.decoder_batch.values)) if metrics.decoder_batch.values else 0.0
    return made[0], decoder_batch, cpu_s


_WORKER: dict[str, Any] = {}


def _load_worker(model_dir: str) -> None:
    from gesturestream.models.speech.onnx_model import OnnxGestureModel
    from gesturestream.models.speech.word_vectors import WordVectors

    _WORKER["model"] = OnnxGestureModel.load(Path(model_dir))
    _WORKER["vectors"] = WordVectors.load()


def _generate_in_worker(jobs: list[Any]) -> int:
    from gesturestream.tools.commands.generate import generate_many

    return sum(len(frames) for frames in generate_many(_WORKER["model"], _WORKER["vectors"], jobs))


def _batch_generation(model_dir: Path, clips: int = 16, seconds: float = 30.0) -> list[dict[str, Any]]:
    """Many clips at once (``generate_many``: their steps batched): in this process; in
    two worker processes that have loaded the model (a generation service); and
    ``gesturestream generate`` on as many WAVs with two processes, wall time of the
    whole command (process start-up, WAV reading, BVH writing included)."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from gesturestream.models.speech.words import TimedWord
    from gesturestream.tools.client.run import write_wav_pcm16
    from gesturestream.tools.commands.generate import GenerateJob, generate_files

    words = tuple(TimedWord(w["start_s"], w["end_s"], w["word"]) for w in test_words(seconds))
    jobs = [GenerateJob(np.roll(test_audio(seconds, 16000), 997 * i), 16000, words, i % 8, i) for i in range(clips)]
    audio_s = clips * seconds
    rows: list[dict[str, Any]] = []

    def row(kind: str, processes: int, elapsed: float) -> None:
        rows.append({"kind": kind, "clips": clips, "audio_s_each": seconds, "processes": processes, "seconds": round(elapsed, 3)})
        rows[-1]["times_real_time"] = round(audio_s / elapsed, 1)
        print(json.dumps(rows[-1]), flush=True)

    _load_worker(str(model_dir))
    began = time.perf_counter()
    _generate_in_worker(jobs)
    row("in memory", 1, time.perf_counter() - began)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(2, mp_context=context, initializer=_load_worker, initargs=(str(model_dir),)) as pool:
        list(pool.map(_generate_in_worker, [jobs[:1], jobs[1:2]]))  # both workers up and warm
        began = time.perf_counter()
        list(pool.map(_generate_in_worker, [jobs[0::2], jobs[1::2]]))
        row("in memory, workers started", 2, time.perf_counter() - began)
    with tempfile.TemporaryDirectory() as folder:
        paths = []
        for index, job in enumerate(jobs):
            path = Path(folder) / f"clip{index:02d}.wav"
            write_wav_pcm16(path, job.samples, job.sample_rate_hz)
            lines = [f"{w.start_s}\t{w.end_s}\t{w.word}" for w in words]
            path.with_suffix(".tsv").write_text("\n".join(lines) + "\n")
            paths.append(path)
        began = time.perf_counter()
        generate_files(paths, Path(folder) / "out", model_dir, speaker=0, processes=2)
        row("generate command, WAV to BVH", 2, time.perf_counter() - began)
    return rows
