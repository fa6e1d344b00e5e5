"""Speech benchmarks for ``gesturestream bench --scenario speech|offline``, after NVIDIA's
Audio2Face-3D performance test: percentiles over audio lengths, sample rates and
session counts.

(``offline`` and ``stream``, in process: tools/bench/offline.py.)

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
from dataclasses import dataclass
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


def percentiles(values: list[float], scale: float = 1000.0) -> dict[str, float]:
    array = np.asarray(values) * scale
    return {f"p{q}": round(float(np.percentile(array, q)), 3) for q in (50, 95, 99)} | {"max": round(float(array.max()), 3)}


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
        counter = _FrameCounter(client)
        reader = asyncio.ensure_future(counter.read(ws))
        await _stream_audio(ws, client, pcm, rate, words, chunk_ms, counter)
        if not counter.shed:
            await ws.send(client.encode(messages.end()))
        await asyncio.wait_for(counter.done.wait(), 60)
        await reader
        return counter.frames, counter.dropped, counter.arrivals, counter.shed


class _FrameCounter:
    """A light client's reader: frames counted (and their arrival times kept) without
    parsing them; the end's dropped count, or whether load shedding ended the session."""

    def __init__(self, client: ClientProtocol) -> None:
        self.client = client
        self.frames = 0
        self.dropped = 0
        self.shed = False
        self.arrivals: list[float] = []
        self.done = asyncio.Event()

    async def read(self, ws: Any) -> None:
        async for message in ws:
            if (isinstance(message, str) and message.startswith('{"type":"frame"')) or (
                isinstance(message, bytes) and MSGPACK_FRAME_PREFIX in message[:16]
            ):
                self.frames += 1
                self.arrivals.append(time.monotonic())
                continue
            parsed = self.client.receive_websocket(message)
            if parsed["type"] == "end" or (parsed["type"] == "error" and parsed.get("code") == "server_busy"):
                self.dropped = int(parsed.get("dropped", 0))
                self.shed = parsed["type"] == "error"  # load shedding ended it (--shed-late-s)
                self.done.set()
                return


async def _stream_audio(
    ws: Any, client: ClientProtocol, pcm: bytes, rate: int, words: list[dict[str, Any]], chunk_ms: float, counter: _FrameCounter
) -> None:
    """The audio at real time in ``chunk_ms`` chunks, each word once the audio has passed its end."""
    import websockets

    step = max(2, int(rate * chunk_ms / 1000) * 2)
    pending = sorted(words, key=lambda w: w["end_s"])
    origin = time.monotonic()
    for offset in range(0, len(pcm), step):
        if counter.shed:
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


@dataclass(frozen=True)
class SpeechRowOptions:
    """How a speech row's server runs and its clients stream.
    ``face`` False: the server runs with ``--no-face``.
    ``stagger_s``: client i starts at i / count * stagger_s (0: all at once, so all
    sessions reach their keyframes in the same instant: the worst case).
    ``max_load_pct``: the server's ``--max-inference-load`` (0, the default here: off, so
    a row measures what ``count`` sessions do; else refused sessions are counted)."""

    rate: int = 16000
    pacing: str = "asap"
    wire: str = "livelink-json"
    stagger_s: float = 0.0
    inference: str = "process"
    inference_processes: int = 1
    event_loop: str = "auto"
    margin_ms: float | None = None
    pass_ms: float | None = None
    max_load_pct: float = 0.0
    shed_late_s: float | None = None
    face: bool = True

    def server_flags(self, model_dir: Path | None) -> list[str]:
        flags = ["--inference", self.inference, "--inference-processes", str(self.inference_processes)]
        flags += ["--event-loop", self.event_loop, "--max-inference-load", str(self.max_load_pct)]
        if not self.face:
            flags += ["--no-face"]
        if self.shed_late_s is not None:
            flags += ["--shed-late-s", str(self.shed_late_s)]
        if self.margin_ms is not None:
            flags += ["--speech-margin-ms", str(self.margin_ms)]
        if self.pass_ms is not None:
            flags += ["--inference-pass-ms", str(self.pass_ms)]
        return flags + (["--model", str(model_dir)] if model_dir else [])


@dataclass
class _RowMeasures:
    outcomes: list[tuple[int, int, list[float], bool] | None]
    memory: Any  # tools/bench/measure.PeakRss
    load_samples: list[tuple[int, float, float]]
    cpu_percent: dict[str, float]
    metrics: dict[str, dict[str, float]]


async def _measure_row(
    process_pid: int, port: int, pcm: bytes, words: list[dict[str, Any]], count: int, chunk_ms: float, options: SpeechRowOptions
) -> _RowMeasures:
    """``count`` clients against a running server, its memory, load and CPU sampled meanwhile."""
    from gesturestream.tools.bench.measure import CpuUse, PeakRss

    url = f"ws://127.0.0.1:{port}/"
    memory = PeakRss(process_pid)
    sampler = asyncio.ensure_future(memory.sample())
    load_samples: list[tuple[int, float, float]] = []
    load_sampler = asyncio.ensure_future(_sample_load(port, load_samples))
    cpu = CpuUse(process_pid)
    o = options
    try:
        outcomes = await asyncio.gather(
            *(
                _speech_client(url, pcm, o.rate, words, chunk_ms, seed, o.pacing, o.wire, seed / count * o.stagger_s)
                for seed in range(count)
            )
        )
    finally:
        sampler.cancel()
        load_sampler.cancel()
    cpu_percent = cpu.stop()
    metrics = await asyncio.to_thread(_metrics, port)
    return _RowMeasures(list(outcomes), memory, load_samples, cpu_percent, metrics)


async def speech_row(
    count: int, seconds: float, chunk_ms: float, model_dir: Path | None, options: SpeechRowOptions = SpeechRowOptions()
) -> dict[str, Any]:
    """One row: a server started with ``options``, ``count`` sessions of ``seconds`` of
    test speech streamed in ``chunk_ms`` chunks, what they received and what the server's
    /metrics, memory and CPU said."""
    from gesturestream.tools.bench.measure import start_server

    process, port = await start_server(*options.server_flags(model_dir))
    try:
        await _inference_ready(port)
        pcm = (test_audio(seconds, options.rate) * 32767).astype("<i2").tobytes()
        measured = await _measure_row(process.pid, port, pcm, test_words(seconds), count, chunk_ms, options)
    finally:
        process.terminate()
        await process.wait()
    return _row_record(count, seconds, chunk_ms, model_dir, options, len(pcm), measured)


def _row_record(
    count: int, seconds: float, chunk_ms: float, model_dir: Path | None, o: SpeechRowOptions, pcm_bytes: int, m: _RowMeasures
) -> dict[str, Any]:
    admitted = [outcome for outcome in m.outcomes if outcome is not None]
    results = [(frames, dropped, arrivals) for frames, dropped, arrivals, shed in admitted if not shed]
    expected = int(pcm_bytes // 2 * 30 // o.rate)
    jitter = np.concatenate([np.abs(np.diff(a) - 1 / 30) for _, _, a in results if len(a) > 1] or [np.zeros(0)])
    metrics, memory = m.metrics, m.memory
    return {
        "pacing": o.pacing,
        "wire": o.wire,
        "stagger_s": o.stagger_s,
        "margin_ms": o.margin_ms,
        "pass_ms": o.pass_ms,
        "inference": o.inference if o.inference_processes == 1 else f"{o.inference} x{o.inference_processes}",
        "event_loop": o.event_loop,
        "client_jitter_ms": percentiles(list(jitter)) if jitter.size else {},
        "sessions": count,
        "max_load_pct": o.max_load_pct,
        "refused_busy": count - len(admitted),
        "shed": len(admitted) - len(results),
        "shed_late_s": o.shed_late_s,
        "face": o.face,
        "audio_s": seconds,
        "chunk_ms": chunk_ms,
        "sample_rate_hz": o.rate,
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
        "cpu_percent": m.cpu_percent,
        "inference_load": _load_summary(m.load_samples),
    }
