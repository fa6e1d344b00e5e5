"""Speech benchmarks for ``gesturestream bench --scenario speech|offline``, after NVIDIA's
Audio2Face-3D performance test: percentiles over audio lengths, sample rates and
session counts.

``offline`` (in process): cost of one decoder step and one encoder block at several
batch sizes (per call and per session), offline generation speed over audio lengths and
sample rates (times real time), and memory per session (traced allocations of N live
pipelines mid-stream, over N).

``speech`` (a fresh server process per row, real WebSocket clients in this process
streaming a WAV at real time in ``chunk_ms`` chunks with its words): per session count,
from the server's /metrics: end-to-end latency (frame departure minus the arrival of the
audio sample at the frame's instant) and compute latency (minus the arrival of the last
sample the frame needed; the rest is algorithmic: look-ahead + keyframe interval +
feature window), first-frame latency, frames and drops, server RSS per session. With
``--models`` the single-session latency is measured for each model (one per look-ahead).
"""

from __future__ import annotations

import asyncio
import json
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.protocol import client as messages
from gesturestream.protocol.client import ClientProtocol

QUANTILE_KEYS = {"0.5": "p50", "0.9": "p90", "0.95": "p95", "0.99": "p99", "1": "max"}


def test_audio(seconds: float, rate: int, seed: int = 0) -> np.ndarray:
    """Speech-like audio: voiced bursts with pauses (harmonics under a syllable envelope)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * rate)) / rate
    pitch = 120 + 30 * np.sin(2 * np.pi * 0.3 * t)
    voice = sum(np.sin(2 * np.pi * k * np.cumsum(pitch) / rate) / k for k in range(1, 6))
    syllables = np.clip(np.sin(2 * np.pi * 4.0 * t), 0, None) * (np.sin(2 * np.pi * 0.25 * t) > -0.3)
    return (0.3 * voice * syllables + 0.003 * rng.standard_normal(t.size)).astype(np.float32)


def test_words(seconds: float) -> list[dict[str, Any]]:
    vocabulary = ["hello", "there", "this", "is", "a", "test", "of", "the", "system", "thanks"]
    words, t, i = [], 0.2, 0
    while t + 0.3 < seconds:
        words.append({"word": vocabulary[i % len(vocabulary)], "start_s": round(t, 3), "end_s": round(t + 0.25, 3)})
        t += 0.35 if i % 8 != 7 else 1.2
        i += 1
    return words


def _percentiles(values: list[float], scale: float = 1000.0) -> dict[str, float]:
    array = np.asarray(values) * scale
    return {f"p{q}": round(float(np.percentile(array, q)), 3) for q in (50, 95, 99)} | {"max": round(float(array.max()), 3)}


# ------------------------------------------------------------ offline (in process)


def offline(model_dir: Path | None, repeats: int = 5) -> dict[str, Any]:
    from gesturestream.models.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.pipeline import SpeechPipeline
    from gesturestream.models.word_vectors import WordVectors
    from gesturestream.models.words import TimedWord
    from gesturestream.tools.flops import arithmetic_report
    from gesturestream.tools.generate import generate_frames

    model = OnnxGestureModel.load(model_dir or DEFAULT_MODEL_DIR)
    vectors = WordVectors.load()
    rng = np.random.default_rng(0)
    result: dict[str, Any] = {"model_version": model.version, "decoder_step": [], "encoder_block": []}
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
            result[key].append({"batch": batch, "call_ms": _percentiles(times), "per_session_ms_p50": per_session_ms})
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
    result["offline_generation"] = speed
    result["offline_batch"] = _batch_generation(model.directory)
    # Memory per live session: N pipelines holding 5 s of streamed state each.
    audio = test_audio(5.0, 16000)
    count = 50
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
    result["memory_per_session_kb"] = round((after - before) / count / 1024, 1)
    result["arithmetic"] = arithmetic_report(model)
    return result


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
    from gesturestream.models.batch import AudioChunk, BatchRunner, BatchSession, CollectedMetrics, PipelineOptions
    from gesturestream.models.face import load_face_model
    from gesturestream.models.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.word_vectors import WordVectors

    model = OnnxGestureModel.load(model_dir or DEFAULT_MODEL_DIR)
    vectors = WordVectors.load()
    audio = test_audio(seconds + 1.0, 16000)
    chunk = max(1, round(chunk_ms * 16))
    ticks = int(seconds * 1000 / chunk_ms)
    rows = []
    for count in counts:
        made = [0]

        def deliver(session_id: str, work: BatchSession, frames: list[Any], made: list[int] = made) -> None:
            made[0] += len(frames)

        def fail(session_id: str, work: BatchSession, error: BaseException) -> None:
            raise error

        metrics = CollectedMetrics()
        runner = BatchRunner(model, vectors, max(1, count), metrics, deliver, fail, load_face_model() if face else None)
        works = []
        for index in range(count):
            work = BatchSession(PipelineOptions(index % 8, index, 1.0, 16000, words_wait_s=0.0, face=face))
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
        rows.append(
            {
                "sessions": count,
                "audio_s": seconds,
                "chunk_ms": chunk_ms,
                "passes_per_chunk": passes_per_chunk,
                "face": face,
                "frames": made[0],
                "cpu_percent_of_a_core": round(100 * cpu_s / seconds, 1),
                "per_session_percent": round(100 * cpu_s / seconds / count, 3),
                "decoder_batch_p50": float(np.median(metrics.decoder_batch.values)) if metrics.decoder_batch.values else 0.0,
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    return rows


_WORKER: dict[str, Any] = {}


def _load_worker(model_dir: str) -> None:
    from gesturestream.models.onnx_model import OnnxGestureModel
    from gesturestream.models.word_vectors import WordVectors

    _WORKER["model"] = OnnxGestureModel.load(Path(model_dir))
    _WORKER["vectors"] = WordVectors.load()


def _generate_in_worker(jobs: list[Any]) -> int:
    from gesturestream.tools.generate import generate_many

    return sum(len(frames) for frames in generate_many(_WORKER["model"], _WORKER["vectors"], jobs))


def _batch_generation(model_dir: Path, clips: int = 16, seconds: float = 30.0) -> list[dict[str, Any]]:
    """Many clips at once (``generate_many``: their steps batched): in this process; in
    two worker processes that have loaded the model (a generation service); and
    ``gesturestream generate`` on as many WAVs with two processes, wall time of the
    whole command (process start-up, WAV reading, BVH writing included)."""
    import multiprocessing
    import tempfile
    from concurrent.futures import ProcessPoolExecutor

    from gesturestream.models.words import TimedWord
    from gesturestream.tools.client import write_wav_pcm16
    from gesturestream.tools.generate import GenerateJob, generate_files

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


# ------------------------------------------------------------ server (real sockets)


MSGPACK_FRAME_PREFIX = b"\xa4type\xa5frame"  # msgpack of the "type": "frame" entry


async def _speech_client(
    url: str,
    pcm: bytes,
    rate: int,
    words: list[dict[str, Any]],
    chunk_ms: float,
    seed: int,
    pacing: str,
    wire: str = "livelink-json",
    start_after_s: float = 0.0,
) -> tuple[int, int, list[float], bool] | None:
    """Streams at real time; counts frames without parsing them (a light client).
    ``wire``: ``livelink-json`` (JSONLiveLink records, text) or ``arrays-msgpack``.
    None: the server refused the session (``server_busy``, or ``server_full`` while
    ``--max-pending-connections`` starts waited for room); the last item says whether
    load shedding ended it (``server_busy`` mid-stream)."""
    import websockets

    await asyncio.sleep(start_after_s)
    client = ClientProtocol("websocket")
    async with websockets.connect(url, compression=None, max_queue=None) as ws:
        wire_options = {"format": "arrays", "encoding": "msgpack"} if wire == "arrays-msgpack" else {}
        # Rows stay comparable with the earlier ones (and measure the model's own latency):
        # no words wait (words sent at their end are then late for a few frames: counted).
        start = messages.start(
            source="speech", speaker=seed % 8, seed=seed, sample_rate_hz=rate, pacing=pacing, words_wait_s=0.0, **wire_options
        )
        try:
            await ws.send(client.encode(start))
            ready = client.receive_websocket(await ws.recv())
        except websockets.ConnectionClosed:  # refused before the start was read (server_full: too many waiting)
            return None
        if ready["type"] == "error" and ready["code"] in ("server_busy", "server_full"):
            return None  # refused by the load limit (--max-load) or while too many waited for it
        assert ready["type"] == "ready", ready
        frames = 0
        dropped = 0
        shed = False
        arrivals: list[float] = []
        done = asyncio.Event()

        async def read() -> None:
            nonlocal frames, dropped, shed
            async for message in ws:
                if (isinstance(message, str) and message.startswith('{"type":"frame"')) or (
                    isinstance(message, bytes) and MSGPACK_FRAME_PREFIX in message[:16]
                ):
                    frames += 1
                    arrivals.append(time.monotonic())
                    continue
                parsed = client.receive_websocket(message)
                if parsed["type"] == "end" or (parsed["type"] == "error" and parsed.get("code") == "server_busy"):
                    dropped = int(parsed.get("dropped", 0))
                    shed = parsed["type"] == "error"  # load shedding ended it (--shed-late-s)
                    done.set()
                    return

        reader = asyncio.ensure_future(read())
        step = max(2, int(rate * chunk_ms / 1000) * 2)
        pending = sorted(words, key=lambda w: w["end_s"])
        origin = time.monotonic()
        for offset in range(0, len(pcm), step):
            if shed:
                break
            chunk = pcm[offset : offset + step]
            end_s = (offset + len(chunk)) / 2 / rate
            delay = origin + end_s - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            try:
                await ws.send(client.encode_audio(chunk))  # in a msgpack session, msgpack too
                ready_words = [w for w in pending if w["end_s"] <= end_s]
                if ready_words:
                    pending = pending[len(ready_words) :]
                    await ws.send(client.encode(messages.words(ready_words)))
            except websockets.ConnectionClosed:
                break  # shed (the reader saw why) or gone
        if not shed:
            await ws.send(client.encode(messages.end()))
        await asyncio.wait_for(done.wait(), 60)
        await reader
        return frames, dropped, arrivals, shed


async def _inference_ready(port: int, timeout_s: float = 60.0) -> None:
    """Wait for /healthz to say the inference process is up: the rows measure a
    running server, not the model load (sessions started during it wait for it)."""
    import urllib.request

    url = f"http://127.0.0.1:{port}/healthz"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        health = await asyncio.to_thread(lambda: json.loads(urllib.request.urlopen(url, timeout=10).read()))
        if health.get("inference") in ("ready", "off"):
            return
        if health.get("inference") == "broken":
            raise RuntimeError("the server's inference process did not start")
        await asyncio.sleep(0.1)
    raise TimeoutError(f"inference not ready after {timeout_s} s")


async def _sample_load(port: int, samples: list[tuple[int, float, float]], every_s: float = 0.5) -> None:
    """/healthz's inference load every ``every_s`` while a row runs (cancel to stop):
    (sessions, busy share, one session's share) once both are measured. /healthz, not
    /metrics: its quantiles cost the loop milliseconds."""
    import urllib.request

    url = f"http://127.0.0.1:{port}/healthz"
    while True:
        health = await asyncio.to_thread(lambda: json.loads(urllib.request.urlopen(url, timeout=10).read()))
        share, cost = health.get("inference_busy_share"), health.get("speech_session_share")
        if share is not None and cost is not None:
            samples.append((int(health["sessions"]), float(share), float(cost)))
        await asyncio.sleep(every_s)


def _load_summary(samples: list[tuple[int, float, float]]) -> dict[str, float | None]:
    """Busy share (median and largest) and a session's share, over the readings taken
    while the most sessions were live."""
    if not samples:
        return {"busy_share_p50": None, "busy_share_max": None, "session_share_p50": None}
    most = max(n for n, _, _ in samples)
    full = [(share, cost) for n, share, cost in samples if n == most]
    return {
        "sessions": most,
        "busy_share_p50": round(float(np.median([s for s, _ in full])), 3),
        "busy_share_max": round(max(s for s, _ in full), 3),
        "session_share_p50": round(float(np.median([c for _, c in full])), 4),
    }


def _metrics(port: int) -> dict[str, dict[str, float]]:
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    found: dict[str, dict[str, float]] = {}
    for line in text.splitlines():
        if line.startswith("gesturestream_") and "quantile=" in line:
            name = line.split("{")[0].removeprefix("gesturestream_")
            quantile = line.split('quantile="')[1].split('"')[0]
            found.setdefault(name, {})[QUANTILE_KEYS.get(quantile, quantile)] = round(1000 * float(line.split()[-1]), 2)
    return found


async def speech_row(
    count: int,
    seconds: float,
    chunk_ms: float,
    model_dir: Path | None,
    rate: int = 16000,
    pacing: str = "asap",
    wire: str = "livelink-json",
    stagger_s: float = 0.0,
    inference: str = "process",
    inference_processes: int = 1,
    event_loop: str = "auto",
    margin_ms: float | None = None,
    pass_ms: float | None = None,
    max_load_pct: float = 0.0,
    shed_late_s: float | None = None,
    face: bool = True,
) -> dict[str, Any]:
    """``face`` False: the server runs with ``--no-face``.
    ``stagger_s``: client i starts at i / count * stagger_s (0: all at once, so all
    sessions reach their keyframes in the same instant: the worst case).
    ``max_load_pct``: the server's ``--max-inference-load`` (0, the default here: off, so
    a row measures what ``count`` sessions do; else refused sessions are counted)."""
    from gesturestream.tools.measure import CpuUse, PeakRss, start_server

    mode = ["--inference", inference, "--inference-processes", str(inference_processes), "--event-loop", event_loop]
    mode += ["--max-inference-load", str(max_load_pct)]
    if not face:
        mode += ["--no-face"]
    if shed_late_s is not None:
        mode += ["--shed-late-s", str(shed_late_s)]
    if margin_ms is not None:
        mode += ["--speech-margin-ms", str(margin_ms)]
    if pass_ms is not None:
        mode += ["--inference-pass-ms", str(pass_ms)]
    process, port = await start_server(*mode, *(["--model", str(model_dir)] if model_dir else []))
    try:
        await _inference_ready(port)
        url = f"ws://127.0.0.1:{port}/"
        pcm = (test_audio(seconds, rate) * 32767).astype("<i2").tobytes()
        words = test_words(seconds)
        memory = PeakRss(process.pid)
        sampler = asyncio.ensure_future(memory.sample())
        load_samples: list[tuple[int, float, float]] = []
        load_sampler = asyncio.ensure_future(_sample_load(port, load_samples))
        cpu = CpuUse(process.pid)
        try:
            outcomes = await asyncio.gather(
                *(
                    _speech_client(url, pcm, rate, words, chunk_ms, seed, pacing, wire, seed / count * stagger_s)
                    for seed in range(count)
                )
            )
        finally:
            sampler.cancel()
            load_sampler.cancel()
        cpu_percent = cpu.stop()
        metrics = await asyncio.to_thread(_metrics, port)
    finally:
        process.terminate()
        await process.wait()
    admitted = [outcome for outcome in outcomes if outcome is not None]
    results = [(frames, dropped, arrivals) for frames, dropped, arrivals, shed in admitted if not shed]
    expected = int(len(pcm) // 2 * 30 // rate)
    jitter = np.concatenate([np.abs(np.diff(a) - 1 / 30) for _, _, a in results if len(a) > 1] or [np.zeros(0)])
    return {
        "pacing": pacing,
        "wire": wire,
        "stagger_s": stagger_s,
        "margin_ms": margin_ms,
        "pass_ms": pass_ms,
        "inference": inference if inference_processes == 1 else f"{inference} x{inference_processes}",
        "event_loop": event_loop,
        "client_jitter_ms": _percentiles(list(jitter)) if jitter.size else {},
        "sessions": count,
        "max_load_pct": max_load_pct,
        "refused_busy": count - len(admitted),
        "shed": len(admitted) - len(results),
        "shed_late_s": shed_late_s,
        "face": face,
        "audio_s": seconds,
        "chunk_ms": chunk_ms,
        "sample_rate_hz": rate,
        "model": str(model_dir) if model_dir else "default",
        "frames": sum(f for f, _, _ in results),
        "expected_frames": len(results) * expected,
        "dropped": sum(d for _, d, _ in results),
        "end_to_end_latency_ms": metrics.get("speech_frame_latency_seconds", {}),
        "pacing_lateness_ms": metrics.get("speech_pacing_lateness_seconds", {}),
        "ready_lateness_ms": metrics.get("speech_frame_ready_lateness_seconds", {}),
        "inference_pass_ms": metrics.get("inference_pass_seconds", {}),
        "compute_latency_ms": metrics.get("speech_frame_compute_latency_seconds", {}),
        "first_frame_latency_ms": metrics.get("speech_first_frame_latency_seconds", {}),
        "decoder_step_ms": metrics.get("decoder_step_seconds", {}),
        "decoder_batch_sessions": {k: v / 1000 for k, v in metrics.get("decoder_batch_sessions", {}).items()},
        "server_rss_kb_idle": memory.idle_kb,
        "server_kb_per_session": round((memory.peak_kb - memory.idle_kb) / max(1, len(results)), 1),
        "cpu_percent": cpu_percent,
        "inference_load": _load_summary(load_samples),
    }
