"""``gesturestream bench``: latency and capacity of the streaming server, measured from
real clients over loopback, with the server in its own process.

Scenario ``sessions`` (clip source): for each session count N, N real-time sessions run
side by side for ``--seconds``; per frame, lateness = arrival - (that session's first
arrival + n / fps). Reported per N: lateness p50/p95/p99/max, start-to-ready and
ready-to-first-frame latency, dropped frames, and the server's resident memory per
session (RSS with the sessions open minus RSS idle, over N). Results are printed and
written as JSON and as a Markdown table (``--markdown``), with the machine described.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from tools.client import clip_inputs, run_session


def _rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return 0


async def _start_server() -> tuple[asyncio.subprocess.Process, int]:
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "tools.cli", "serve", "--ws-port", "0", "--tcp-port", "off", "--max-sessions", "1000",
        "--log-level", "WARNING", stdout=asyncio.subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert process.stdout is not None
    line = (await asyncio.wait_for(process.stdout.readline(), 30)).decode()
    port = int(line.split("websocket on ")[1].split(",")[0].rsplit(":", 1)[1])
    return process, port


async def _sessions(url: str, count: int, seconds: float, pid: int) -> dict[str, Any]:
    start = {"type": "start", "version": 1, "duration_s": seconds}
    idle_kb = _rss_kb(pid)
    peak_kb = 0

    async def sample_memory() -> None:
        nonlocal peak_kb
        while True:
            peak_kb = max(peak_kb, _rss_kb(pid))
            await asyncio.sleep(0.25)

    sampler = asyncio.ensure_future(sample_memory())
    try:
        results = await asyncio.gather(
            *(run_session(url, start, clip_inputs(["wave_both_hands"], loop_last=True)) for _ in range(count))
        )
    finally:
        sampler.cancel()
    lateness_ms = np.concatenate(
        [
            1000 * (np.asarray(r.arrivals_s) - r.arrivals_s[0] - np.arange(len(r.arrivals_s)) / float(r.ready["fps"]))
            for r in results
        ]
    )
    ready_ms = [1000 * r.start_to_ready_s for r in results]
    first_ms = [1000 * (r.ready_to_first_frame_s or 0.0) for r in results]
    return {
        "sessions": count,
        "frames": int(sum(len(r.frames) for r in results)),
        "expected_frames": int(count * round(seconds * 30)),
        "dropped": int(sum(r.end["dropped"] for r in results if r.end)),
        "lateness_ms": {f"p{q}": round(float(np.percentile(lateness_ms, q)), 2) for q in (50, 95, 99)}
        | {"max": round(float(lateness_ms.max()), 2)},
        "start_to_ready_ms_p50": round(float(np.median(ready_ms)), 2),
        "ready_to_first_frame_ms_p50": round(float(np.median(first_ms)), 2),
        "server_rss_kb_idle": idle_kb,
        "server_rss_kb_peak": peak_kb,
        "server_kb_per_session": round((peak_kb - idle_kb) / count, 1),
    }


async def _bench(counts: list[int], seconds: float) -> list[dict[str, Any]]:
    process, port = await _start_server()
    try:
        rows = []
        for count in counts:
            rows.append(await _sessions(f"ws://127.0.0.1:{port}/", count, seconds, process.pid))
            print(json.dumps(rows[-1]), flush=True)
        return rows
    finally:
        process.terminate()
        await process.wait()


def machine() -> dict[str, Any]:
    return {
        "cpu_count": os.cpu_count(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor(),
    }


def markdown(rows: list[dict[str, Any]], seconds: float) -> str:
    header = (
        "| sessions | frames (expected) | dropped | lateness p50 / p95 / p99 / max (ms) "
        "| start→ready p50 (ms) | ready→first frame p50 (ms) | server KB per session |"
    )
    lines = [
        f"Clip-source real-time sessions, {seconds:g} s each, WebSocket over loopback.",
        f"Machine: {machine()}; measured {time.strftime('%Y-%m-%d')}.",
        "",
        header,
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        late = " / ".join(str(r["lateness_ms"][k]) for k in ("p50", "p95", "p99", "max"))
        cells = [
            str(r["sessions"]),
            f"{r['frames']} ({r['expected_frames']})",
            str(r["dropped"]),
            late,
            str(r["start_to_ready_ms_p50"]),
            str(r["ready_to_first_frame_ms_p50"]),
            str(r["server_kb_per_session"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sessions", default="1,10,50,100", help="comma-separated session counts")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each run")
    parser.add_argument("-o", "--output", type=Path, default=Path("bench-results/sessions.json"))
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table here")


def run(args: argparse.Namespace) -> int:
    counts = [int(c) for c in args.sessions.split(",") if c]
    rows = asyncio.run(_bench(counts, args.seconds))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"machine": machine(), "seconds": args.seconds, "rows": rows}, indent=2))
    table = markdown(rows, args.seconds)
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    return 0
