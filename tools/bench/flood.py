"""``gesturestream bench --scenario flood``: one client floods a server with small valid
messages while a real-time clip session and a real-time speech session run beside it;
reports the healthy sessions' worst gap between frames (their nominal gap: 1/fps).

The server runs in this process (the bundled model unless ``--model``, inference in its
child); the flooder is a process of its own, so its sending does not share this loop:
a speech session that sends ``style`` messages, 1-sample audio messages, ``words``
messages of the most words one may hold (500) or of 20,000 (``bigwords``: refused, each
parsed first) as fast as one websockets client can, ``play`` messages on a clip session,
``landmarks`` on a pose session, or ``rigs``: start after start on one connection, each
with another 256-joint ``target_skeleton`` that the server must build all the way before
it finds the rig lying down (``unmappable_skeleton``, and the connection stays open).
Figures: docs/BENCHMARKS.md (sessions 15, 24 and 26).
"""

from __future__ import annotations

import asyncio
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.tools.bench.measure import rss_kb

FLOODS = ("style", "audio", "words", "bigwords", "play", "landmarks", "rigs")
LEAD_S = 1.0  # the healthy sessions run alone this long first, and after the flood


async def _healthy(url: str, start: dict[str, Any], speech: bool, seconds: float) -> dict[str, Any]:
    import websockets

    gaps: list[float] = []
    frames, dropped, errors = 0, 0, []
    last: float | None = None
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(json.dumps(start))
        json.loads(await ws.recv())

        async def feed() -> None:
            if not speech:
                await ws.send(json.dumps({"type": "play", "clip": "wave_both_hands", "loop": True}))
                return
            chunk = (np.sin(np.arange(320) / 5.0) * 3000).astype("<i2").tobytes()  # 20 ms at 16 kHz
            origin = time.monotonic()
            for index in range(int(seconds * 50)):
                await asyncio.sleep(max(0.0, origin + index * 0.02 - time.monotonic()))
                await ws.send(chunk)
            await ws.send(json.dumps({"type": "end"}))

        feeder = asyncio.ensure_future(feed())
        async for message in ws:
            now = time.monotonic()
            kind = json.loads(message)["type"]
            if kind == "frame":
                frames += 1
                if last is not None and frames > 5:  # past the start-up
                    gaps.append(now - last)
                last = now
            elif kind == "dropped":
                dropped = json.loads(message)["total"]
            elif kind == "error":
                errors.append(json.loads(message)["code"])
            elif kind == "end":
                break
        feeder.cancel()
    return {"frames": frames, "worst_gap_s": round(max(gaps), 4) if gaps else None, "dropped": dropped, "errors": errors}


async def flood(kind: str, seconds: float, model_dir: Path | None = None) -> dict[str, Any]:
    from gesturestream.server.app import GestureServer
    from gesturestream.server.config import ServerConfig

    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, model_dir=model_dir))
    await server.start()
    try:
        while server.scheduler is not None and server.scheduler.state == "starting":
            await asyncio.sleep(0.05)
        url = f"ws://127.0.0.1:{server.ws_port}/"
        total_s = seconds + 2 * LEAD_S
        clip = asyncio.ensure_future(_healthy(url, {"type": "start", "version": 1, "duration_s": total_s}, False, total_s))
        speech_start = {"type": "start", "version": 1, "source": "speech", "words_wait_s": 0}
        speech = asyncio.ensure_future(_healthy(url, speech_start, True, total_s))
        await asyncio.sleep(LEAD_S)
        rss_before_mb = rss_kb(os.getpid()) / 1024  # the server is in this process
        flooder = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "gesturestream.tools.bench.flood", kind, url, str(seconds), stdout=asyncio.subprocess.PIPE
        )
        sent, _ = await flooder.communicate()
        rss_after_mb = rss_kb(os.getpid()) / 1024
        clip_result, speech_result = await clip, await speech
    finally:
        await server.stop()
    return {
        "flood": kind,
        "seconds": seconds,
        **json.loads(sent.decode() or "{}"),
        "clip": clip_result,
        "speech": speech_result,
        "process_rss_mb": {"before": round(rss_before_mb, 1), "after": round(rss_after_mb, 1)},
    }


async def _flooder(kind: str, url: str, seconds: float) -> dict[str, Any]:
    """The flooding client: as fast as it can for ``seconds``; what it sent and was told."""
    import websockets

    sent, errors = 0, dict[str, int]()
    from gesturestream.protocol.messages import MAX_WORDS_PER_MESSAGE

    word = {"word": "hi", "start_s": 0.0, "end_s": 0.1}
    words = json.dumps({"type": "words", "words": [word] * MAX_WORDS_PER_MESSAGE})
    bigwords = json.dumps({"type": "words", "words": [word] * 20_000})
    points = np.random.default_rng(0).normal(0.0, 0.3, (33, 3)).round(4).tolist()
    start: dict[str, Any] = {"type": "start", "version": 1, "source": "speech", "words_wait_s": 0}
    if kind == "play":
        start = {"type": "start", "version": 1, "duration_s": 60}
    elif kind == "landmarks":
        start = {"type": "start", "version": 1, "source": "pose"}
    try:
        # No keepalive: its pings would wait behind the flood in the server's socket.
        async with websockets.connect(url, max_size=None, ping_interval=None) as ws:
            if kind != "rigs":
                await ws.send(json.dumps(start))
                await ws.recv()

            async def read() -> None:
                async for message in ws:
                    if isinstance(message, str) and '"type":"error"' in message.replace(" ", ""):
                        code = json.loads(message)["code"]
                        errors[code] = errors.get(code, 0) + 1

            reader = asyncio.ensure_future(read())
            try:
                # A send waits while the server reads this client slower: the flood ends on
                # time even then (a 20,000-word message costs the budget ~3.6 s).
                async with asyncio.timeout(seconds):
                    while True:
                        for n in range(100):
                            if kind == "style":
                                await ws.send(json.dumps({"type": "style", "speaker": n % 7, "gain": (n % 30) / 10}))
                            elif kind == "audio":
                                await ws.send(b"\x00\x00")
                            elif kind == "words":
                                await ws.send(words)
                            elif kind == "bigwords":
                                await ws.send(bigwords)
                            elif kind == "landmarks":
                                await ws.send(json.dumps({"type": "landmarks", "time_s": sent / 30, "points": points}))
                            elif kind == "rigs":
                                await ws.send(json.dumps({"type": "start", "version": 1, "target_skeleton": _lying_rig(sent)}))
                            else:
                                await ws.send(json.dumps({"type": "play", "clip": "bye", "blend_s": 0.1}))
                            sent += 1
                        await asyncio.sleep(0)
            except TimeoutError:
                pass
            reader.cancel()
            ws.transport.abort()  # no closing handshake behind the flood still in flight
    except (OSError, websockets.ConnectionClosed) as error:
        errors[f"closed: {error}"[:80]] = 1
    return {"flood_messages": sent, "flood_rate_per_s": round(sent / seconds), "flood_errors": errors}


def _lying_rig(serial: int) -> dict[str, Any]:
    """The VRM preset's rig with a chain of joints under its spine to 256 joints, laid on
    its back (the server builds its T-pose and reference pose before it finds the hips
    not above the feet); ``serial`` makes each rig new to the server's cache."""
    from gesturestream.models.motion.skeleton_map import PRESET_DIR

    preset = json.loads((PRESET_DIR / "vrm.json").read_text())
    kept = [j for j in preset["joints"] if not any(f in j["name"] for f in ("Thumb", "Index", "Middle", "Ring", "Little"))]
    chain_length = 256 - len(kept)
    chain = [
        {"name": f"c{i}", "parent": "spine" if i == 0 else f"c{i - 1}", "offset": [0, 12.0 / chain_length, 0]}
        for i in range(chain_length)
    ]
    joints = [{**j, "parent": f"c{chain_length - 1}" if j["parent"] == "spine" else j["parent"]} for j in kept]
    lying = [{**j, "offset": [j["offset"][0], j["offset"][2], -j["offset"][1] - 1e-6 * serial]} for j in joints + chain]
    bones = {k: v for k, v in preset["bones"].items() if v in {j["name"] for j in kept}}
    return {"name": "lying", "bones": bones, "joints": lying}


def run_flood(kinds: list[str], seconds: float, output: Path, model_dir: Path | None = None) -> int:
    rows = [asyncio.run(flood(kind, seconds, model_dir)) for kind in kinds]
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(rows, indent=2) + "\n")
    for row in rows:
        clip, speech = row["clip"], row["speech"]
        print(
            f"{row['flood']:>5} flood {row.get('flood_rate_per_s', 0):>6}/s {row.get('flood_errors')}: worst frame gap"
            f" clip {clip['worst_gap_s']} s ({clip['dropped']} dropped), speech {speech['worst_gap_s']} s;"
            f" RSS {row['process_rss_mb']['before']} -> {row['process_rss_mb']['after']} MB"
        )
    return 0


if __name__ == "__main__":  # the flooder's own process
    print(json.dumps(asyncio.run(_flooder(sys.argv[1], sys.argv[2], float(sys.argv[3])))))
