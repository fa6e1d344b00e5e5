"""``gesturestream bench``: latency and capacity of the streaming server, measured from
real clients over loopback, with the server in its own process.

Scenario ``sessions`` (clip source): for each session count N, a fresh server and N
real-time sessions side by side for ``--seconds``. Reported per N: the server's own
send lateness (send time minus due time start + n / fps, from its /metrics summary),
the clients' arrival lateness (arrival minus first arrival + n / fps), start-to-ready
and ready-to-first-frame latency, dropped frames, and the server's resident memory per
session (peak RSS with the sessions open minus RSS idle, over N; coarse). Results are printed and
written as JSON and as a Markdown table (``--markdown``), with the machine described.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.protocol import client as messages
from gesturestream.protocol.client import ClientProtocol
from gesturestream.server import event_loop
from gesturestream.tools.bench import runs as bench_runs
from gesturestream.tools.bench.measure import PeakRss, start_server
from gesturestream.tools.bench.runs import machine, sessions_cell


async def _light_session(url: str, seconds: float) -> tuple[list[float], float, float, int]:
    """A client that costs little: it parses only the messages that are not frames,
    so the bench measures the server rather than JSON decoding in the clients."""
    import websockets

    client = ClientProtocol("websocket")
    async with websockets.connect(url, compression=None) as ws:
        sent = time.monotonic()
        await ws.send(client.encode(messages.start(duration_s=seconds)))
        client.receive_websocket(await ws.recv())
        ready_at = time.monotonic()
        await ws.send(client.encode(messages.play("wave_both_hands", loop=True)))
        arrivals: list[float] = []
        dropped = 0
        async for message in ws:
            if isinstance(message, str) and message.startswith('{"type":"frame"'):
                arrivals.append(time.monotonic())
                continue
            parsed = client.receive_websocket(message)
            if parsed["type"] == "end":
                dropped = int(parsed["dropped"])
                break
        return arrivals, ready_at - sent, (arrivals[0] - ready_at) if arrivals else 0.0, dropped


def _server_lateness(port: int) -> dict[str, float]:
    import urllib.request

    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10).read().decode()
    found = {}
    for line in text.splitlines():
        if line.startswith("gesturestream_frame_send_lateness_seconds{"):
            quantile = line.split('quantile="')[1].split('"')[0]
            key = {"0.5": "p50", "0.9": "p90", "0.95": "p95", "0.99": "p99", "1": "max"}[quantile]
            found[key] = round(1000 * float(line.split()[-1]), 2)
    return found


async def _sessions(count: int, seconds: float, event_loop: str) -> dict[str, Any]:
    process, port = await start_server("--event-loop", event_loop)
    try:
        url = f"ws://127.0.0.1:{port}/"
        memory = PeakRss(process.pid)
        sampler = asyncio.ensure_future(memory.sample())
        try:
            results = await asyncio.gather(*(_light_session(url, seconds) for _ in range(count)))
        finally:
            sampler.cancel()
        server_lateness_ms = await asyncio.to_thread(_server_lateness, port)
    finally:
        process.terminate()
        await process.wait()
    lateness_ms = np.concatenate([1000 * (np.asarray(a) - a[0] - np.arange(len(a)) / 30.0) for a, _, _, _ in results if a])
    return {
        "sessions": count,
        "frames": int(sum(len(a) for a, _, _, _ in results)),
        "expected_frames": int(count * round(seconds * 30)),
        "dropped": int(sum(d for _, _, _, d in results)),
        "server_send_lateness_ms": server_lateness_ms,
        "client_arrival_lateness_ms": {f"p{q}": round(float(np.percentile(lateness_ms, q)), 2) for q in (50, 95, 99)}
        | {"max": round(float(lateness_ms.max()), 2)},
        "start_to_ready_ms_p50": round(float(np.median([1000 * r for _, r, _, _ in results])), 2),
        "ready_to_first_frame_ms_p50": round(float(np.median([1000 * f for _, _, f, _ in results])), 2),
        "server_rss_kb_idle": memory.idle_kb,
        "server_rss_kb_peak": memory.peak_kb,
        "server_kb_per_session": round((memory.peak_kb - memory.idle_kb) / count, 1),
    }


async def _bench(counts: list[int], seconds: float, event_loop: str) -> list[dict[str, Any]]:
    rows = []
    for count in counts:  # a fresh server for each count: its lateness summary is that run's
        rows.append(await _sessions(count, seconds, event_loop))
        print(json.dumps(rows[-1]), flush=True)
    return rows


def markdown(rows: list[dict[str, Any]], seconds: float, loop: str = "auto") -> str:
    header = (
        "| sessions | frames (expected) | dropped | server send lateness p50 / p90 / p99 / max (ms) "
        "| client arrival lateness p50 / p99 (ms) "
        "| start→ready p50 (ms) | ready→first frame p50 (ms) | server KB per session |"
    )
    lines = [
        f"Clip-source real-time sessions, {seconds:g} s each, WebSocket over loopback.",
        f"Machine: {machine(loop)}; measured {time.strftime('%Y-%m-%d')}.",
        "",
        header,
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        server = " / ".join(str(r["server_send_lateness_ms"].get(k, "-")) for k in ("p50", "p90", "p99", "max"))
        client = " / ".join(str(r["client_arrival_lateness_ms"][k]) for k in ("p50", "p99"))
        cells = [
            sessions_cell(r),
            f"{r['frames']} ({r['expected_frames']})",
            str(r["dropped"]),
            server,
            client,
            str(r["start_to_ready_ms_p50"]),
            str(r["ready_to_first_frame_ms_p50"]),
            str(r["server_kb_per_session"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    _scenario_arguments(parser)
    _scenario_option_arguments(parser)


def _scenario_arguments(parser: argparse.ArgumentParser) -> None:
    """The scenario, its sessions, length, model and output."""
    parser.add_argument(
        "--scenario",
        choices=["clip", "speech", "offline", "stream", "instructions", "fuzz", "soak", "track", "flood", "replicas", "churn"],
        default="clip",
    )
    parser.add_argument(
        "--haproxy-config",
        type=Path,
        default=Path("deploy/haproxy/haproxy.cfg"),
        help="replicas: the HAProxy configuration to run (its addresses are set from the environment)",
    )
    parser.add_argument(
        "--floods",
        default="style,audio,words,bigwords,play,landmarks",
        help="flood: the message kinds one client floods with, one run each",
    )
    parser.add_argument("--tls", action="store_true", help="churn: over TLS (a certificate from the test extra's trustme)")
    parser.add_argument("--inputs", type=int, default=5000, help="fuzz: hostile inputs to send (seeded, both transports)")
    parser.add_argument("--seed", type=int, default=0, help="fuzz: the generator's seed")
    parser.add_argument("--model", type=Path, default=None, help="speech/offline: model directory (default: bundled)")
    parser.add_argument(
        "--models",
        default=None,
        help="speech: comma-separated model directories, one row each (1 session); instructions: one version each",
    )
    parser.add_argument("--chunk-ms", type=float, default=20.0, help="speech: client audio chunk")
    parser.add_argument(
        "--face", choices=["on", "off"], default="on", help="speech/stream: sessions with the face (the server's default) or not"
    )
    parser.add_argument("--realtime-sessions", default="", help="speech: also these counts with realtime pacing (jitter rows)")
    parser.add_argument(
        "--wire",
        choices=["livelink-json", "arrays-msgpack"],
        default="livelink-json",
        help="speech: frame format and encoding the clients ask for",
    )
    parser.add_argument(
        "--stagger-s", type=float, default=0.0, help="speech: spread the clients' starts over this long (0: all at once)"
    )
    parser.add_argument("--inference", choices=["process", "thread"], default="process", help="speech: the server's mode")


def _scenario_option_arguments(parser: argparse.ArgumentParser) -> None:
    """Each scenario's own options."""
    parser.add_argument("--inference-processes", type=int, default=1, help="speech: the server's inference processes")
    parser.add_argument("--margin-ms", type=float, default=None, help="speech: the server's --speech-margin-ms")
    parser.add_argument("--pass-ms", type=float, default=None, help="speech: the server's --inference-pass-ms")
    parser.add_argument(
        "--max-load",
        type=float,
        default=0.0,
        metavar="PERCENT",
        help="speech: the server's --max-inference-load (0, the default here: off, so each row runs every session)",
    )
    parser.add_argument(
        "--shed-late-s",
        type=float,
        default=None,
        help="speech: the server's --shed-late-s (with --max-load; 0: never shed; default: the server's)",
    )
    parser.add_argument(
        "--side",
        choices=["inference", "serving", "both", "framing"],
        default="inference",
        help="instructions: the inference side (audio to frames), the serving side (clip sessions' frames framed and "
        "sent over WebSocket by a real server), or both; framing: a speech session's frames framed as JSON with and "
        "without the face (its share of the serving side)",
    )
    parser.add_argument(
        "--against",
        default=None,
        metavar="REV",
        help="instructions: also measure this git revision (a worktree), alternating with this tree",
    )
    parser.add_argument(
        "--passes-per-chunk",
        type=int,
        default=1,
        help="stream: rounds of passes per chunk period (1: a chunk period apart; the session count: one per arrival)",
    )
    parser.add_argument(
        "--event-loop",
        choices=event_loop.EVENT_LOOPS,
        default="auto",
        help="the server's event loop and the clients' (auto: uvloop where installed)",
    )
    parser.add_argument("--sessions", default="1,10,50,100", help="comma-separated session counts")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each run")
    parser.add_argument("-o", "--output", type=Path, default=Path("bench-results/sessions.json"))
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table here")


def run(args: argparse.Namespace) -> int:
    counts = [int(c) for c in args.sessions.split(",") if c]
    args.output.parent.mkdir(parents=True, exist_ok=True)
    if args.scenario == "fuzz":
        from gesturestream.tools.bench.fuzz import run_fuzz

        return run_fuzz(args.inputs, args.seed, args.output)
    if args.scenario == "flood":
        from gesturestream.tools.bench.flood import FLOODS, run_flood
        from gesturestream.tools.errors import CommandError

        kinds = [kind for kind in args.floods.split(",") if kind]
        if not kinds or set(kinds) - set(FLOODS):
            raise CommandError(f"--floods takes {', '.join(FLOODS)} (comma-separated)")
        return run_flood(kinds, args.seconds, args.output, args.model)
    if args.scenario == "churn":
        from gesturestream.tools.bench.churn import run_churn

        return run_churn(counts[-1] if counts else 100, args.tls, args.output, args.event_loop)
    if args.scenario == "soak":
        from gesturestream.tools.bench.soak import run_soak

        return run_soak(counts[0] if counts else 50, args.seconds, args.output, args.event_loop)
    if args.scenario != "clip":
        tables = {
            "replicas": lambda: bench_runs.replicas(args),
            "track": lambda: bench_runs.track(args),
            "stream": lambda: bench_runs.stream(args, counts),
            "instructions": lambda: bench_runs.instructions(args, counts),
            "offline": lambda: bench_runs.offline(args),
            "speech": lambda: bench_runs.speech(args, counts),
        }
        table = f"Machine: {machine(args.event_loop)}; measured {time.strftime('%Y-%m-%d')}.\n\n" + tables[args.scenario]()
        print(table)
        if args.markdown:
            args.markdown.write_text(table)
        return 0
    rows = event_loop.run(_bench(counts, args.seconds, args.event_loop), args.event_loop)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps({"machine": machine(args.event_loop), "seconds": args.seconds, "rows": rows}, indent=2))
    table = markdown(rows, args.seconds, args.event_loop)
    print(table)
    if args.markdown:
        args.markdown.write_text(table)
    return 0
