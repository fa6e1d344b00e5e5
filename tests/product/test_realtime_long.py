"""Pacing over minutes, and a real process stopped by SIGTERM (twice: drain, then now)."""

import asyncio
import gc
import json
import os
import signal
import sys
import time

import pytest
import websockets

from gesturestream.protocol import client as messages
from gesturestream.tools.client.run import clip_inputs, run_session, timing_stats
from tests.conftest import scaled

pytestmark = [pytest.mark.slow, pytest.mark.sockets]  # two minutes of real time

START = messages.start()


async def _serve(*extra: str) -> tuple[asyncio.subprocess.Process, int]:
    """``gesturestream serve`` in a process of its own, as deployed; (process, WebSocket port)."""
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "gesturestream.tools.cli", "serve", "--ws-port", "0", "--tcp-port", "0", *extra,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    line = (await asyncio.wait_for(process.stdout.readline(), scaled(20))).decode()
    assert "websocket on" in line, line
    return process, int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])


async def test_two_minute_realtime_session_is_exact_and_on_time():
    """The server in its own process (clips only), the client here: the pacing measured
    is the server's, not this test process's pauses (it holds torch and the suite's
    fixtures; a half-second pause of an in-process server dropped 2 frames of 3600 once)."""
    duration_s, fps = 120.0, 30.0
    process, port = await _serve("--no-speech")
    # This process holds the whole suite's heap (torch, MediaPipe, fixtures): a full
    # garbage collection of it mid-session paused the client for over a second once and
    # its arrivals read as the server's lateness. Frozen, the measurement is the server's.
    gc.collect()
    gc.freeze()
    try:
        result = await run_session(
            f"ws://127.0.0.1:{port}/",
            {**START, "duration_s": duration_s},
            clip_inputs(["wave_both_hands", "bye", "call"], loop_last=True),
        )
    finally:
        gc.unfreeze()
        process.terminate()
        await process.wait()
    expected_frames = int(duration_s * fps)
    assert len(result.frames) == expected_frames
    assert result.end == {"type": "end", "frames": expected_frames, "dropped": 0, "reason": "complete"}
    assert [f["seq"] for f in result.frames] == list(range(expected_frames))
    # Frame n is due at session start + n/fps. The session starts as ready is sent; we
    # see ready at result.arrivals_s[0] - ready_to_first_frame_s (frame 0 is due at once).
    started_at = result.arrivals_s[0] - result.ready_to_first_frame_s
    last_due = started_at + (expected_frames - 1) / fps
    lateness_s = result.arrivals_s[-1] - last_due
    assert -0.005 < lateness_s < 1 / fps, f"last frame {1000 * lateness_s:.1f} ms from its due time"
    stats = timing_stats(result.arrivals_s, fps)
    assert stats["lateness_ms_p99"] < 1000 / fps


async def test_a_second_sigterm_ends_a_drain_with_end_and_the_process_exits_cleanly():
    """The first SIGTERM drains (the looping session goes on: tests/tools/test_replicas.py), a
    second one stops at once: the session gets ``end`` (shutdown), the process exits 0."""
    process, port = await _serve("--drain-grace-s", "600")
    try:
        async with websockets.connect(f"ws://127.0.0.1:{port}/") as ws:
            await ws.send(json.dumps({**START, "subject": "Term"}))
            assert json.loads(await ws.recv())["type"] == "ready"
            await ws.send(json.dumps(messages.play("call", loop=True)))
            for _ in range(5):
                assert json.loads(await ws.recv())["type"] == "frame"
            process.send_signal(signal.SIGTERM)
            for _ in range(30):  # a second of frames while draining
                assert json.loads(await ws.recv())["type"] == "frame"
            signalled_at = time.monotonic()
            process.send_signal(signal.SIGTERM)
            last = None
            async for message in ws:
                last = json.loads(message)
            assert last is not None and last["type"] == "end" and last["reason"] == "shutdown"
        code = await asyncio.wait_for(process.wait(), scaled(10))
        assert code == 0
        assert time.monotonic() - signalled_at < 5
    finally:
        if process.returncode is None:
            process.kill()
            await process.wait()
