"""A soak: N real-time speech sessions for a long time against ``gesturestream serve``
(``gesturestream bench --scenario soak --sessions 50 --seconds 1800``).

Every ``SAMPLE_EVERY_S`` it records the server's memory (the serving process and its
inference child, RSS) and the p99 of the speech pacing lateness over the last window
(the server's reservoir holds the latest 65,536 frames: ~44 s at 50 sessions). At the
end: each session's drift (its last frame's arrival against its first frame's plus
n / fps), frames made and dropped. Writes the samples as JSON and, with the render
extra, a plot beside it (``<output>.png``).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

SAMPLE_EVERY_S = 15.0
FPS = 30.0


def _rss_mb(pid: int) -> float:
    """RSS of ``pid`` and its children (the inference process), MB."""
    from gesturestream.tools.bench.measure import child_pids, rss_kb

    total_kb = 0
    for one in [pid, *child_pids(pid)]:
        with contextlib.suppress(OSError):  # gone meanwhile
            total_kb += rss_kb(one)
    return round(total_kb / 1024, 1)


async def _sample(port: int, pid: int, began: float, samples: list[dict[str, float]]) -> None:
    """The server's memory and pacing lateness every SAMPLE_EVERY_S (cancel to stop)."""
    from gesturestream.tools.bench.speech import _metrics

    while True:
        metrics = await asyncio.to_thread(_metrics, port)
        lateness = metrics.get("speech_pacing_lateness_seconds", {})
        samples.append(
            {
                "t_s": round(time.monotonic() - began, 1),
                "rss_mb": _rss_mb(pid),
                "pacing_lateness_p99_ms": lateness.get("p99", 0.0),
                "pacing_lateness_max_ms": lateness.get("max", 0.0),
            }
        )
        print(json.dumps(samples[-1]), flush=True)
        await asyncio.sleep(SAMPLE_EVERY_S)


async def soak(sessions: int, seconds: float, event_loop: str = "auto") -> dict[str, Any]:
    from gesturestream.tools.bench.measure import start_server
    from gesturestream.tools.bench.speech import _inference_ready, _speech_client, test_audio, test_words

    process, port = await start_server("--event-loop", event_loop)
    samples: list[dict[str, float]] = []
    began = time.monotonic()
    try:
        await _inference_ready(port)
        url = f"ws://127.0.0.1:{port}/"
        pcm = (test_audio(seconds, 16000) * 32767).astype("<i2").tobytes()
        words = test_words(seconds)

        sampler = asyncio.ensure_future(_sample(port, process.pid, began, samples))
        try:
            outcomes = await asyncio.gather(
                *(
                    _speech_client(url, pcm, 16000, words, 20.0, seed, "realtime", start_after_s=seed / sessions * 5.0)
                    for seed in range(sessions)
                )
            )
        finally:
            sampler.cancel()
    finally:
        process.terminate()
        await process.wait()
    results = [(f, d, a) for f, d, a, _ in (o for o in outcomes if o is not None)]  # no load limit: none refused
    assert len(results) == sessions, "a soak session was refused"
    # Drift: the last frame's offset (arrival - n / fps) against the session's median
    # offset; a frame late at the start (sessions starting together) moves neither.
    drift_ms = []
    for _, _, arrivals in results:
        if len(arrivals) > 1:
            offsets = np.asarray(arrivals) - np.arange(len(arrivals)) / FPS
            drift_ms.append(1000 * float(offsets[-1] - np.median(offsets)))
    expected = int(len(pcm) // 2 * FPS // 16000)
    return {
        "sessions": sessions,
        "audio_s": seconds,
        "frames": sum(f for f, _, _ in results),
        "expected_frames": sessions * expected,
        "dropped": sum(d for _, d, _ in results),
        "drift_ms_min": round(min(drift_ms), 2) if drift_ms else None,
        "drift_ms_max": round(max(drift_ms), 2) if drift_ms else None,
        "samples": samples,
    }


def _plot(result: dict[str, Any], path: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("no plot: the render extra (matplotlib) is not installed")
        return
    samples = result["samples"]
    minutes = [s["t_s"] / 60 for s in samples]
    figure, (memory, lateness) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    memory.plot(minutes, [s["rss_mb"] for s in samples])
    memory.set_ylabel("server RSS (MB)")
    memory.set_ylim(bottom=0)
    lateness.plot(minutes, [s["pacing_lateness_p99_ms"] for s in samples], label="p99 (last ~65k frames)")
    lateness.axhline(1000 / FPS, color="grey", linestyle="--", label="one frame (33 ms)")
    lateness.set_ylabel("pacing lateness (ms)")
    lateness.set_xlabel("minutes")
    lateness.legend()
    figure.suptitle(f"soak: {result['sessions']} real-time speech sessions, {result['audio_s'] / 60:.1f} min")
    figure.tight_layout()
    figure.savefig(path, dpi=100)
    print(f"plot: {path}")


def run_soak(sessions: int, seconds: float, output: Path, event_loop: str = "auto") -> int:
    from gesturestream.server import event_loop as loops

    result = loops.run(soak(sessions, seconds, event_loop), event_loop)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2))
    _plot(result, output.with_suffix(".png"))
    summary = {k: v for k, v in result.items() if k != "samples"}
    print(json.dumps(summary))
    return 0
