"""``gesturestream bench --scenario churn``: many short sessions opened and closed
against a ``gesturestream serve --no-speech`` process, over WebSocket and TCP in turn
(and both over TLS when the test extra's ``trustme`` is installed to make a
certificate), 10 at a time, each a clip session to its ``end``; the server's resident
memory and open files every ``--sessions / 30`` sessions, to see whether they level off
(issue 32, item 11). Figures: docs/BENCHMARKS.md."""

from __future__ import annotations

import asyncio
import json
import ssl
import tempfile
from pathlib import Path
from typing import Any

from tqdm import tqdm

from gesturestream.tools.bench.measure import local_tls, rss_mb_and_fds, start_server_with_ports
from gesturestream.tools.client.wire import ClientConnection

CONCURRENT = 10
START = {"type": "start", "version": 1, "pacing": "asap", "duration_s": 0.05}


def _tls_files(folder: Path) -> tuple[list[str], ssl.SSLContext] | None:
    """serve's TLS arguments and a client context trusting them, or None without trustme."""
    try:
        cert_path, key_path, context = local_tls(folder)
    except ImportError:
        return None
    return ["--tls-cert", str(cert_path), "--tls-key", str(key_path)], context


async def _one_session(url: str, context: ssl.SSLContext | None) -> None:
    connection = await ClientConnection.open(url, ssl_context=context)
    try:
        await connection.send(START)
        while True:
            message = await asyncio.wait_for(connection.receive(), 30)
            if message is None or message["type"] == "error":
                raise RuntimeError(f"the session did not run to its end: {message}")
            if message["type"] == "end":
                return
    finally:
        await connection.close()


async def churn(sessions: int, tls: bool, event_loop: str = "auto") -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as folder:
        tls_setup = _tls_files(Path(folder)) if tls else None
        extra = ["--no-speech", "--tcp-port", "0", "--event-loop", event_loop, *(tls_setup[0] if tls_setup else [])]
        process, ws_port, tcp_port = await start_server_with_ports(*extra)
        context = tls_setup[1] if tls_setup else None
        scheme = ("wss", "tcps") if context else ("ws", "tcp")
        urls = [f"{scheme[0]}://localhost:{ws_port}/", f"{scheme[1]}://localhost:{tcp_port}"]
        every = max(1, sessions // 30)
        samples: list[dict[str, float]] = []
        done = 0

        def sample() -> None:
            rss_mb, fds = rss_mb_and_fds(process.pid)
            samples.append({"sessions": done, "rss_mb": round(rss_mb, 1), "fds": fds})

        try:
            await asyncio.sleep(1.0)
            sample()
            bar = tqdm(total=sessions, unit="session", desc="churn")
            next_sample = every
            while done < sessions:
                batch = min(CONCURRENT, sessions - done)
                await asyncio.gather(*(_one_session(urls[(done + n) % 2], context) for n in range(batch)))
                done += batch
                bar.update(batch)
                if done >= next_sample:
                    sample()
                    next_sample += every
            bar.close()
        finally:
            process.terminate()
            await process.wait()
    report = {"sessions": sessions, "transports": urls, "tls": context is not None, "event_loop": event_loop}
    return {**report, "samples": samples}


def run_churn(sessions: int, tls: bool, output: Path, event_loop: str = "auto") -> int:
    report = asyncio.run(churn(sessions, tls, event_loop))
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(report, indent=2) + "\n")
    print(f"churn over {', '.join(report['transports'])} (TLS: {report['tls']}, serve's loop: {event_loop}):")
    for row in report["samples"]:
        print(f"  {row['sessions']:>7} sessions: RSS {row['rss_mb']:>6} MB, {row['fds']} fds")
    return 0
