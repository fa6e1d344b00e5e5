"""A seeded fuzzer for the server over both transports (``gesturestream bench --scenario fuzz``).

The server runs as its own process (``gesturestream serve``, the bundled clips and
model), as a user runs it, beside one healthy real-time clip session. Each *case* is
one connection: hostile bytes or messages (mutated starts, in-session messages with
wrong types and extreme numbers, msgpack maps with binary keys, odd audio, broken TCP
frames, and in 1 % of cases a flood: hundreds of valid small messages of one kind
back to back), then a probe message whose answer is certain (an unknown message type, or
``end`` before ``start``), read until that answer or the connection's end. Counted:

- crashes: the server process exited;
- hangs: a case's probe or ``/healthz`` unanswered within ``ANSWER_TIMEOUT_S``;
- closed without a code: the server closed a connection without a fatal ``error`` or
  ``end`` first (WebSocket close 1009 counts as the documented ``payload_too_large``);
- undocumented codes: an ``error`` whose code is not in ``protocol.errors.ERROR_CODES``;
- tracebacks: ``Traceback`` or ``ERROR`` lines in the server's log;
- the healthy session's largest gap between frames, and its dropped frames.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import random
import struct
import subprocess
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import websockets
from tqdm import tqdm

from gesturestream.protocol.errors import ERROR_CODES
from gesturestream.protocol.framing import HEADER, KIND_AUDIO, KIND_JSON, KIND_MSGPACK, FrameDecoder, encode_frame
from gesturestream.server.admission import MessageBudget
from gesturestream.server.config import ServerConfig
from gesturestream.tools.bench.measure import rss_mb_and_fds, start_server_logged

ANSWER_TIMEOUT_S = 5.0
HUGE: list[Any] = [10**400, -(10**400), 1e308, -1e308, 2**63, 2**64, -1, 0, 1e-320, 3.5, True, None, "1", [], {}]
START_FIELDS: dict[str, list[Any]] = {
    "version": [1, 2, "1", 1.0, None],
    "subject": ["Avatar", "", "x" * 100, "é", 5],
    "source": ["clip", "speech", "pose", "video", 3],
    "speaker": [0, 7, 10**7, -1, None, "a"],
    "sample_rate_hz": [16000, 22050, 11111, 16000.5, "16000"],
    "audio_format": ["pcm_s16le", "f32le", "mp3"],
    "format": ["livelink", "livelink-euler", "arrays", "fbx"],
    "encoding": ["json", "msgpack", "xml"],
    "pacing": ["realtime", "asap", "now"],
    "rotation_order": ["xyzw", "wxyz", "zyx"],
    "coordinates": ["authored", "unreal", "unity", "blender"],
    "duration_s": [0.2, 0.0, 1e308, 10**400, -1, "long"],
    "token": ["t", 5, None],
    "seed": [0, 2**63, -1, 1.5],
    "gain": [0, 1, 3, 3.01, 10**400],
    "words_wait_s": [0, 0.5, 5.1, 1e308],
}


@dataclass
class FuzzReport:
    cases: int = 0
    inputs: int = 0
    crashes: int = 0
    hangs: int = 0
    closed_without_code: int = 0
    undocumented_codes: int = 0
    tracebacks: int = 0
    codes: dict[str, int] = field(default_factory=dict)
    floods: int = 0  # cases that were floods of valid messages
    healthy_frames: int = 0
    healthy_max_gap_s: float = 0.0
    healthy_dropped: int = 0
    server_rss_mb_before: float = 0.0
    server_rss_mb_after: float = 0.0
    server_fds_before: int = 0
    server_fds_after: int = 0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)  # the first few escapes, for a report

    @property
    def escapes(self) -> int:
        return self.crashes + self.hangs + self.closed_without_code + self.undocumented_codes + self.tracebacks


# ------------------------------------------------------------------ inputs


def _value(rng: random.Random, choices: list[Any]) -> Any:
    return rng.choice(choices) if rng.random() < 0.7 else rng.choice(HUGE)


def _start(rng: random.Random, source: str | None = None, hostile: bool = True) -> dict[Any, Any]:
    start: dict[Any, Any] = {"type": "start", "version": 1, "duration_s": 5.0}
    if source:
        start["source"] = source
    if source == "speech":
        start["pacing"] = rng.choice(["asap", "realtime"])
        del start["duration_s"]
    for key, choices in START_FIELDS.items():
        if hostile and rng.random() < 0.25:
            start[key] = _value(rng, choices)
    if hostile and rng.random() < 0.05:
        start[rng.choice(["bogus", b"k", "type"])] = rng.choice(HUGE)
    return start


def _session_message(rng: random.Random, source: str) -> dict[Any, Any] | bytes:
    kind = rng.choice(["play", "words", "style", "audio", "bytes", "end", "start", "junk", "landmarks"])
    if kind == "landmarks":
        count = rng.choice([33, 33, 33, 0, 5, 34])
        point = [_value(rng, [0.1, -0.4, 0.0]) for _ in range(3)] if rng.random() < 0.8 else _value(rng, [[0, 0], "p"])
        message = {"type": "landmarks", "time_s": _value(rng, [0.0, 0.5, 1e308, -1]), "points": [point] * count}
        if rng.random() < 0.5:
            message["visibility"] = [_value(rng, [1.0, 0.2, 2.0, -1])] * rng.choice([33, 3])
        return message
    if kind == "play":
        return {"type": "play", "clip": rng.choice(["bye", "wave_right_hand", "nope", 3]), "loop": _value(rng, [False, True]),
                "blend_s": _value(rng, [0.3, 0, 10, 11]), "at_s": _value(rng, [None, 0.1, 1e308])}  # fmt: skip
    if kind == "words":
        words = [{"word": _value(rng, ["hello", "", "w" * 70]), "start_s": _value(rng, [0.0, 0.5, 1e308]),
                  "end_s": _value(rng, [0.4, 1.0, 1e308])} for _ in range(rng.randint(0, 3))]  # fmt: skip
        return {"type": "words", "words": words if rng.random() < 0.9 else _value(rng, [[], "x"])}
    if kind == "style":
        return {"type": "style", "speaker": _value(rng, [0, 3, None]), "gain": _value(rng, [0.5, 3, None])}
    if kind == "audio":
        return bytes(rng.getrandbits(8) for _ in range(rng.choice([1, 2, 3, 64, 641, 3200])))
    if kind == "bytes":
        return {"type": "audio", "data": rng.choice([b"\x00\x00" * 100, "text", 5])}
    if kind == "end":
        return {"type": "end"} if rng.random() < 0.5 else {"type": "end", "extra": 1}
    if kind == "start":
        return _start(rng, source)
    return {rng.choice(["type", "x", b"type"]): _value(rng, ["play", "dance", 5])}


FLOOD_SHARE = 0.01  # of cases
FLOOD_MESSAGES = (200, 800)


def _flood(rng: random.Random, source: str) -> list[dict[Any, Any] | bytes]:
    """Valid messages of one kind, back to back: each source's own."""
    count = rng.randint(*FLOOD_MESSAGES)
    if source == "clip":
        return [{"type": "play", "clip": "bye", "blend_s": 0.1}] * count
    if source == "pose":
        point = [0.1, -0.4, 0.0]
        return [{"type": "landmarks", "time_s": n / 30, "points": [point] * 33} for n in range(count)]
    kind = rng.choice(["style", "audio", "words"])
    if kind == "style":
        return [{"type": "style", "speaker": n % 7, "gain": (n % 30) / 10} for n in range(count)]
    if kind == "audio":
        return [b"\x00\x00"] * count
    per_message = rng.choice([1, 20, 100])  # 100 words (4.6 KB) cost the budget 17: fewer of them
    words = [{"word": "hi", "start_s": 0.0, "end_s": 0.1}] * per_message
    return [{"type": "words", "words": words}] * (count if per_message < 100 else count // 8)


def _encode(obj: dict[Any, Any], encoding: str) -> bytes | str:
    if encoding == "msgpack":
        try:
            return msgpack.packb(obj, use_bin_type=True)
        except OverflowError:  # msgpack has no 400-digit integers: the largest it has
            return msgpack.packb(_clamp_integers(obj), use_bin_type=True)
    try:
        return json.dumps(obj)
    except (TypeError, ValueError):  # bin keys or 10**400 as JSON: write what a client could
        return json.dumps({str(k): v for k, v in obj.items()}, default=str)


def _clamp_integers(value: Any) -> Any:
    if isinstance(value, bool):
        return value
    if isinstance(value, int):
        return max(-(2**63), min(2**64 - 1, value))
    if isinstance(value, dict):
        return {k: _clamp_integers(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_clamp_integers(v) for v in value]
    return value


def make_case(rng: random.Random) -> tuple[str, list[bytes | str]]:
    """(transport, payloads); TCP payloads are raw bytes on the stream."""
    transport = rng.choice(["ws", "tcp"])
    encoding = rng.choice(["json", "msgpack"])
    messages: list[dict[Any, Any] | bytes] = []
    mode = rng.random()
    if mode < FLOOD_SHARE:  # a valid session, then a burst of valid small messages (issue 32's floods)
        source = rng.choice(["clip", "speech", "pose"])
        start = _start(rng, source, hostile=False)
        start["encoding"] = encoding
        messages = [start, *_flood(rng, source)]
    elif mode < 0.3:  # hostile starts and garbage before any session
        messages = [_start(rng) if rng.random() < 0.7 else bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40)))
                    for _ in range(rng.randint(1, 3))]  # fmt: skip
    else:  # a valid session, then hostile input inside it
        source = rng.choice(["clip", "speech", "pose"])
        start = _start(rng, source, hostile=False)
        start["encoding"] = encoding
        messages = [start, *(_session_message(rng, source) for _ in range(rng.randint(1, 6)))]
    payloads: list[bytes | str] = []
    for message in messages:
        if isinstance(message, bytes):
            payloads.append(encode_frame(KIND_AUDIO, message) if transport == "tcp" else message)
            continue
        data = _encode(message, encoding if message.get("type") != "start" else rng.choice(["json", "msgpack"]))
        if transport == "tcp":
            kind = KIND_JSON if isinstance(data, str) else KIND_MSGPACK
            raw = data.encode() if isinstance(data, str) else data
            payloads.append(encode_frame(kind, raw))
        else:
            payloads.append(data)
    if transport == "tcp" and rng.random() < 0.1:  # a broken frame: the stream cannot go on
        payloads.append(rng.choice([HEADER.pack(2**40, KIND_JSON), struct.pack("!QB", 2, ord("Z")) + b"{}"]))
    return transport, payloads


# ------------------------------------------------------------------ one case


def _decode_ws(message: str | bytes) -> Any:
    return json.loads(message) if isinstance(message, str) else msgpack.unpackb(message, raw=False)


class _Case:
    def __init__(self, report: FuzzReport, description: str) -> None:
        self.report = report
        self.description = description
        self.ended = False  # a fatal error or end came first

    def seen(self, message: Any) -> bool:
        """Count one server message; True when it is the probe's answer."""
        if not isinstance(message, dict):
            return False
        kind = message.get("type")
        if kind == "error":
            code = message.get("code")
            self.report.codes[str(code)] = self.report.codes.get(str(code), 0) + 1
            if code not in ERROR_CODES:
                self._escape("undocumented_codes", f"code {code!r}")
            if message.get("fatal"):
                self.ended = True
                return True
            return code in ("unknown_message_type", "not_started")
        if kind == "end":
            self.ended = True
            return True
        return False

    def closed(self) -> None:
        if not self.ended:
            self._escape("closed_without_code", "closed without an error")

    def hung(self) -> None:
        self._escape("hangs", "no answer to the probe")

    def _escape(self, counter: str, what: str) -> None:
        setattr(self.report, counter, getattr(self.report, counter) + 1)
        if len(self.report.examples) < 10:
            self.report.examples.append(f"{counter}: {what} after {self.description[:300]}")


PROBE = {"type": "probe-unknown-type"}
_DEFAULTS = ServerConfig()  # the budget a served process has unless told


def _answer_timeout_s(payloads: list[bytes | str]) -> float:
    """ANSWER_TIMEOUT_S plus the time the server's message budget (its defaults) takes to
    read the case's messages: a flood is read slower by design, which is not a hang."""
    cost = sum(MessageBudget.cost(len(payload), text=True) for payload in payloads)  # text or not: at most this
    return ANSWER_TIMEOUT_S + max(0.0, cost - _DEFAULTS.message_burst) / _DEFAULTS.max_messages_per_s


async def _run_ws_case(url: str, payloads: list[bytes | str], case: _Case) -> None:
    async with websockets.connect(url, max_size=None, compression=None, open_timeout=ANSWER_TIMEOUT_S) as ws:
        for payload in payloads:
            await ws.send(payload)
        await ws.send(json.dumps(PROBE))  # text is JSON in any session
        try:
            async with asyncio.timeout(_answer_timeout_s(payloads)):
                while True:
                    if case.seen(_decode_ws(await ws.recv())):
                        return
        except websockets.ConnectionClosed as closed:
            if closed.rcvd is not None and closed.rcvd.code == 1009:  # documented: payload_too_large
                case.ended = True
            case.closed()
        except TimeoutError:
            case.hung()


async def _run_tcp_case(host: str, port: int, payloads: list[bytes | str], case: _Case, abort: bool) -> None:
    reader, writer = await asyncio.open_connection(host, port)
    try:
        for payload in payloads:
            writer.write(payload if isinstance(payload, bytes) else payload.encode())
        writer.write(encode_frame(KIND_JSON, json.dumps(PROBE).encode()))
        with contextlib.suppress(ConnectionError):
            await writer.drain()
        decoder = FrameDecoder(64 << 20)
        try:
            async with asyncio.timeout(_answer_timeout_s(payloads)):
                while True:
                    data = await reader.read(65536)
                    if not data:
                        case.closed()
                        return
                    for frame in decoder.receive_data(data):
                        if frame.kind == KIND_JSON:
                            message = json.loads(frame.payload)
                        else:
                            message = msgpack.unpackb(frame.payload, raw=False)
                        if case.seen(message):
                            return
        except ConnectionError:
            case.closed()
        except TimeoutError:
            case.hung()
    finally:
        if abort:  # some clients vanish with an RST
            writer.transport.abort()
        else:
            writer.close()


# ------------------------------------------------------------------ the run


async def _healthy(url: str, report: FuzzReport, stop: asyncio.Event) -> None:
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(json.dumps({"type": "start", "version": 1}))
        json.loads(await ws.recv())
        await ws.send(json.dumps({"type": "play", "clip": "wave_both_hands", "loop": True}))
        last = None
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.5):
                    message = json.loads(await ws.recv())
                    now = time.monotonic()
                    if message["type"] == "frame":
                        if last is not None:
                            report.healthy_max_gap_s = max(report.healthy_max_gap_s, now - last)
                        last = now
                        report.healthy_frames += 1
                    elif message["type"] == "dropped":
                        report.healthy_dropped += message["count"]


async def _healthz(host: str, port: int) -> bool:
    try:
        async with asyncio.timeout(ANSWER_TIMEOUT_S):
            reader, writer = await asyncio.open_connection(host, port)
            writer.write(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
            answer = await reader.read(4096)
            writer.close()
            return b" 200 " in answer
    except (TimeoutError, OSError):
        return False


async def fuzz(inputs: int, seed: int, log_path: Path, progress: bool = True) -> FuzzReport:
    rng = random.Random(seed)
    report = FuzzReport()
    process, ws_port, tcp_port = start_server_logged(log_path)
    url = f"ws://127.0.0.1:{ws_port}/"
    began = time.monotonic()
    stop = asyncio.Event()
    try:
        for _ in range(100):  # the inference child loads in the background
            if await _healthz("127.0.0.1", ws_port):
                break
            await asyncio.sleep(0.1)
        await asyncio.sleep(1.0)
        report.server_rss_mb_before, report.server_fds_before = rss_mb_and_fds(process.pid)
        healthy = asyncio.ensure_future(_healthy(url, report, stop))
        bar = tqdm(total=inputs, unit="input", disable=not progress, desc="fuzz")
        while report.inputs < inputs:
            transport, payloads = make_case(rng)
            case = _Case(report, f"{transport} {payloads!r}")
            report.cases += 1
            report.inputs += len(payloads)
            report.floods += len(payloads) > FLOOD_MESSAGES[0]
            bar.update(len(payloads))
            try:
                if transport == "ws":
                    await _run_ws_case(url, payloads, case)
                else:
                    await _run_tcp_case("127.0.0.1", tcp_port, payloads, case, abort=rng.random() < 0.3)
            except (OSError, websockets.InvalidHandshake, TimeoutError) as error:
                case._escape("hangs", f"could not connect: {error!r}")
            if process.poll() is not None:
                report.crashes += 1
                break
            if report.cases % 200 == 0 and not await _healthz("127.0.0.1", ws_port):
                case._escape("hangs", "/healthz unanswered")
        bar.close()
        await asyncio.sleep(1.0)  # let closed sessions finish
        report.server_rss_mb_after, report.server_fds_after = rss_mb_and_fds(process.pid)
        stop.set()
        await asyncio.gather(healthy, return_exceptions=True)
    finally:
        stop.set()
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
    report.seconds = round(time.monotonic() - began, 1)
    text = log_path.read_text(errors="replace")
    report.tracebacks = sum(1 for line in text.splitlines() if "Traceback" in line or " ERROR " in line)
    if report.tracebacks and len(report.examples) < 10:
        first = next(line for line in text.splitlines() if "Traceback" in line or " ERROR " in line)
        report.examples.append(f"tracebacks: {first[:300]}")
    return report


def run_fuzz(inputs: int, seed: int, output: Path) -> int:
    with tempfile.TemporaryDirectory() as scratch:
        report = asyncio.run(fuzz(inputs, seed, Path(scratch) / "server.log"))
    figures = {**asdict(report), "escapes": report.escapes}
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(figures, indent=2))
    print(json.dumps(figures, indent=2))
    return 0 if report.escapes == 0 else 1
