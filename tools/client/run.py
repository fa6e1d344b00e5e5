"""``gesturestream client``: stream a wav + words + speaker, or play clips; save what
comes back as BVH and as a session recording; print latency and jitter."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time
import wave
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gesturestream.models.motion.bvh import write_bvh
from gesturestream.protocol import client as messages
from gesturestream.protocol.messages import MAX_WORDS_PER_MESSAGE
from gesturestream.protocol.target_skeleton import TARGET_SKELETON_PRESETS
from gesturestream.tools.client.frames import frame_curves, frames_to_bvh
from gesturestream.tools.client.gltf_rig import rig_from_gltf
from gesturestream.tools.client.recording import Recorder
from gesturestream.tools.client.speech_files import read_speech_file, read_word_file
from gesturestream.tools.client.wire import ClientConnection, check_url
from gesturestream.tools.errors import CommandError

Inputs = Callable[[ClientConnection, dict[str, Any]], Awaitable[None]]


class SessionRefused(RuntimeError):
    def __init__(self, error: dict[str, Any]) -> None:
        super().__init__(f"{error.get('code')}: {error.get('message')}")
        self.error = error


@dataclass
class SessionResult:
    ready: dict[str, Any]
    frames: list[dict[str, Any]] = field(default_factory=list)
    arrivals_s: list[float] = field(default_factory=list)  # monotonic arrival of each frame
    end: dict[str, Any] | None = None
    errors: list[dict[str, Any]] = field(default_factory=list)
    dropped_notices: list[dict[str, Any]] = field(default_factory=list)
    start_to_ready_s: float = 0.0
    ready_to_first_frame_s: float | None = None


async def run_session(
    url: str,
    start: dict[str, Any],
    inputs: Inputs,
    recorder: Recorder | None = None,
    on_frame: Callable[[dict[str, Any]], None] | None = None,
) -> SessionResult:
    """Open, start, feed ``inputs`` while collecting frames until the server's ``end``."""
    connection = await ClientConnection.open(url, recorder)
    try:
        sent_at = time.monotonic()
        await connection.send(start)
        ready = await connection.receive()
        if ready is None:
            raise ConnectionError("server closed before ready")
        if ready.get("type") != "ready":
            raise SessionRefused(ready)
        ready_at = time.monotonic()
        result = SessionResult(ready=ready, start_to_ready_s=ready_at - sent_at)
        sender = asyncio.ensure_future(inputs(connection, ready))
        try:
            while (message := await connection.receive()) is not None:
                kind = message.get("type")
                if kind == "frame":
                    now = time.monotonic()
                    if not result.frames:
                        result.ready_to_first_frame_s = now - ready_at
                    result.frames.append(message)
                    result.arrivals_s.append(now)
                    if on_frame:
                        on_frame(message)
                elif kind == "dropped":
                    result.dropped_notices.append(message)
                elif kind == "error":
                    result.errors.append(message)
                    if message.get("fatal"):
                        break
                elif kind == "end":
                    result.end = message
                    break
            if sender.done() and sender.exception() is not None:
                raise sender.exception()  # type: ignore[misc]
        finally:
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
        return result
    finally:
        await connection.close()
        if recorder:
            recorder.close()


# ------------------------------------------------------------ inputs


def clip_inputs(plays: list[str], loop_last: bool = False, blend_s: float = 0.3, send_end: bool = True) -> Inputs:
    """Play the clips one after another, each scheduled with ``at_s`` from the clip
    lengths in ``ready`` (so the result does not depend on network timing: a realtime
    clip session holds frame 0 for the first message), then end (unless the last loops, or
    ``send_end`` is off because a duration ends the session)."""

    async def send(connection: ClientConnection, ready: dict[str, Any]) -> None:
        lengths = {clip["name"]: clip["duration_s"] for clip in ready["clips"]}
        at_s = 0.0
        for index, name in enumerate(plays):
            last = index == len(plays) - 1
            await connection.send(messages.play(name, loop=loop_last and last, blend_s=blend_s, at_s=at_s))
            at_s += lengths.get(name, 0.0)
        if send_end and not loop_last:
            await connection.send(messages.end())

    return send


def read_speech_pcm16(path: Path) -> tuple[bytes, int]:
    """Any audio file the decoder reads (tools/client/speech_files.py) as mono 16-bit PCM bytes,
    the wire's audio, and the rate to stream it at."""
    audio = read_speech_file(path)
    return audio.pcm_s16le(), audio.sample_rate_hz


def write_wav_pcm16(path: Path, samples: np.ndarray, sample_rate_hz: int) -> None:
    """Mono float samples in [-1, 1] (clipped) as a 16-bit PCM WAV."""
    with wave.open(str(path), "wb") as writer:
        writer.setnchannels(1)
        writer.setsampwidth(2)
        writer.setframerate(sample_rate_hz)
        writer.writeframes((np.clip(samples, -1, 1) * 32767).astype("<i2").tobytes())


def read_words_tsv(path: Path) -> list[dict[str, Any]]:
    """GENEA word timings (``start<TAB>end<TAB>word``, seconds) as ``words`` items; a
    missing or malformed file is a CommandError."""
    return [{"word": w.word, "start_s": w.start_s, "end_s": w.end_s} for w in read_word_file(path)]


async def _send_words(connection: ClientConnection, words: list[dict[str, Any]]) -> None:
    """``words`` in messages of at most the server's MAX_WORDS_PER_MESSAGE."""
    for first in range(0, len(words), MAX_WORDS_PER_MESSAGE):
        await connection.send(messages.words(words[first : first + MAX_WORDS_PER_MESSAGE]))


def speech_inputs(pcm: bytes, sample_rate_hz: int, words: list[dict[str, Any]], chunk_ms: float, realtime: bool) -> Inputs:
    """Audio in ``chunk_ms`` chunks (paced at real time or as fast as possible); each
    word is sent once the audio has passed its end, as a streaming ASR would."""

    async def send(connection: ClientConnection, ready: dict[str, Any]) -> None:
        bytes_per_chunk = max(2, int(sample_rate_hz * chunk_ms / 1000) * 2)
        pending = sorted(words, key=lambda w: w["end_s"])
        origin = time.monotonic()
        for offset in range(0, len(pcm), bytes_per_chunk):
            chunk = pcm[offset : offset + bytes_per_chunk]
            audio_end_s = (offset + len(chunk)) / 2 / sample_rate_hz
            if realtime:
                delay = origin + audio_end_s - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            await connection.send_audio(chunk)
            ready_words = [w for w in pending if w["end_s"] <= audio_end_s]
            if ready_words:
                pending = pending[len(ready_words) :]
                await _send_words(connection, ready_words)
        await _send_words(connection, pending)
        await connection.send(messages.end())

    return send


# ------------------------------------------------------------ statistics


def timing_stats(arrivals_s: list[float], fps: float) -> dict[str, float]:
    """Lateness of frame n against the first frame's arrival plus n/fps, and jitter
    (|inter-arrival interval - 1/fps|), both in milliseconds."""
    if len(arrivals_s) < 2:
        return {}
    arrivals = np.asarray(arrivals_s)
    lateness_ms = 1000 * (arrivals - arrivals[0] - np.arange(len(arrivals)) / fps)
    jitter_ms = 1000 * np.abs(np.diff(arrivals) - 1 / fps)
    stats = {}
    for name, values in (("lateness_ms", lateness_ms), ("jitter_ms", jitter_ms)):
        for percentile in (50, 95, 99):
            stats[f"{name}_p{percentile}"] = round(float(np.percentile(values, percentile)), 3)
        stats[f"{name}_max"] = round(float(values.max()), 3)
    return stats


def summary(result: SessionResult) -> dict[str, Any]:
    fps = float(result.ready["fps"])
    summary = {
        "frames": len(result.frames),
        "end": result.end,
        "errors": [f"{e['code']}: {e['message']}" for e in result.errors],
        "frames_dropped": sum(n["count"] for n in result.dropped_notices),
        "start_to_ready_ms": round(1000 * result.start_to_ready_s, 3),
        "ready_to_first_frame_ms": None
        if result.ready_to_first_frame_s is None
        else round(1000 * result.ready_to_first_frame_s, 3),
    }
    if result.ready.get("pacing") == "realtime":
        summary.update(timing_stats(result.arrivals_s, fps))
    return summary


# ------------------------------------------------------------ command line


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--url", default="ws://127.0.0.1:8765/", help="ws://, wss://, tcp:// or tcps:// server address")
    parser.add_argument(
        "--wav", type=Path, metavar="AUDIO",
        help="speech to stream: WAV (any bit depth), FLAC, OGG, MP3; stereo is mixed down",
    )  # fmt: skip
    parser.add_argument("--words", type=Path, help="GENEA word timings TSV: start<TAB>end<TAB>word")
    parser.add_argument("--speaker", type=int, default=None, help="speaker id (unknown or none: the neutral style)")
    parser.add_argument("--seed", type=int, default=0, help="speech: style sample")
    parser.add_argument("--gain", type=float, default=1.0, help="speech: motion amount 0..3")
    parser.add_argument(
        "--words-wait",
        type=float,
        default=None,
        help="speech: seconds a word may arrive late and count (default: the server's, 0.5 s; 0 without --words)",
    )
    parser.add_argument(
        "--pcm-stdin", type=int, default=None, metavar="RATE",
        help="speech from stdin: raw mono s16le at RATE Hz (a microphone: arecord -f S16_LE -r 16000 -c 1 -t raw | ...)",
    )  # fmt: skip
    parser.add_argument("--play", action="append", default=[], metavar="CLIP", help="clip to play (repeat for a sequence)")
    parser.add_argument("--loop", action="store_true", help="loop the last clip (stop with Ctrl-C or --duration)")
    parser.add_argument("--duration", type=float, default=None, help="session length in seconds")
    parser.add_argument("--asap", action="store_true", help="as fast as the server can (default: real time)")
    parser.add_argument("--chunk-ms", type=float, default=20.0, help="audio chunk length")
    parser.add_argument("--subject", default=None, help="LiveLink subject (default: the server names one, in ready)")
    parser.add_argument("--format", default="livelink", choices=["livelink", "livelink-euler", "arrays"])
    parser.add_argument("--encoding", default="json", choices=["json", "msgpack"])
    parser.add_argument("--coordinates", default="authored", choices=["authored", "unreal", "unity"])
    parser.add_argument("--rotation-order", default="xyzw", choices=["xyzw", "wxyz"])
    parser.add_argument("--token", default=None, help="access token, if the server wants one")
    parser.add_argument(
        "--target-skeleton", default=None, metavar="PRESET|FILE",
        help=f"frames in this skeleton: a preset ({', '.join(TARGET_SKELETON_PRESETS)}), a JSON rig (docs/PROTOCOL.md, "
        "'Your own skeleton'), a VRM avatar (.vrm: its rig and humanoid), a glTF (.glb/.gltf, with --target-map) "
        "or a BVH file's hierarchy (with --target-map)",
    )  # fmt: skip
    parser.add_argument(
        "--target-map", type=Path, default=None, metavar="MAP.json",
        help="the humanoid map of a --target-skeleton BVH or glTF file (models/humanoid_maps/README.md's layout)",
    )  # fmt: skip
    parser.add_argument("--bvh", type=Path, help="write the received frames to this BVH file")
    parser.add_argument("--record", type=Path, help="write a session recording (JSON Lines) here")
    parser.add_argument("--curves", type=Path, help="write the session's face curves here (Live Link Face CSV)")
    parser.add_argument("--stats-json", type=Path, help="write the printed statistics here too")


def start_message(args: argparse.Namespace, source: str, sample_rate_hz: int = 16000) -> dict[str, Any]:
    message: dict[str, Any] = {
        "type": "start",
        "version": 1,
        **({"subject": args.subject} if args.subject else {}),
        "source": source,
        "speaker": args.speaker,
        "sample_rate_hz": sample_rate_hz,
        "audio_format": "pcm_s16le",
        "format": args.format,
        "encoding": args.encoding,
        "pacing": "asap" if args.asap else "realtime",
        "rotation_order": args.rotation_order,
        "coordinates": args.coordinates,
        "duration_s": args.duration if source == "clip" else None,
    }
    if source == "speech":
        # No words file: no words will come, so the words wait would be latency for nothing.
        words_wait = args.words_wait if args.words_wait is not None else (None if args.words else 0.0)
        message |= {"seed": args.seed, "gain": args.gain, "words_wait_s": words_wait}
    if args.token:
        message["token"] = args.token
    if args.target_skeleton is not None:
        message["target_skeleton"] = target_skeleton_option(args.target_skeleton, args.target_map)
    return message


def target_skeleton_option(value: str, map_path: Path | None = None) -> str | dict[str, Any]:
    """``start.target_skeleton`` from ``--target-skeleton``: a preset's name as it is, a
    ``.json`` rig as written, a VRM or glTF avatar's nodes (tools/client/gltf_rig.py), a
    ``.bvh`` file's hierarchy and first frame with the map file's bones."""
    if value in TARGET_SKELETON_PRESETS:
        if map_path is not None:
            raise CommandError("--target-map goes with a --target-skeleton BVH or glTF file, not a preset")
        return value
    path = Path(value)
    if path.suffix.lower() in (".glb", ".gltf", ".vrm"):
        return rig_from_gltf(path, map_path)
    if path.suffix.lower() not in (".json", ".bvh"):
        raise CommandError(
            f"--target-skeleton {value}: not a preset ({', '.join(TARGET_SKELETON_PRESETS)}) nor a .json or .bvh file"
        )
    try:
        text = path.read_text()
        if path.suffix.lower() == ".json":
            rig: dict[str, Any] = json.loads(text)
        else:
            if map_path is None:
                raise CommandError("--target-skeleton FILE.bvh needs --target-map MAP.json (which joint each humanoid bone is)")
            humanoid = json.loads(map_path.read_text())
            rig = {"name": str(humanoid.get("name", path.stem)), "bones": humanoid["bones"], "bvh": _rest_of_bvh(text)}
            rig |= {key: humanoid[key] for key in ("units_per_metre",) if key in humanoid}
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise CommandError(f"--target-skeleton {value}: {error}") from None
    return rig


def _rest_of_bvh(text: str) -> str:
    """A BVH file's hierarchy and first frame (its rest pose): what a start carries of it."""
    hierarchy, motion_word, motion = text.partition("MOTION")
    lines = [line for line in motion.splitlines() if line.strip()]
    if not motion_word or len(lines) < 3:
        return hierarchy
    return f"{hierarchy}MOTION\nFrames: 1\n{lines[1].strip()}\n{lines[2].strip()}\n"


def stdin_inputs(sample_rate_hz: int, chunk_ms: float) -> Inputs:
    """Raw PCM from stdin as it comes (a live microphone paces itself); end at EOF."""

    async def send(connection: ClientConnection, ready: dict[str, Any]) -> None:
        loop = asyncio.get_running_loop()
        size = max(2, int(sample_rate_hz * chunk_ms / 1000) * 2)
        pending = b""
        while chunk := await loop.run_in_executor(None, os.read, sys.stdin.fileno(), size):
            pending += chunk
            whole = len(pending) - len(pending) % 2
            if whole:
                await connection.send_audio(pending[:whole])
                pending = pending[whole:]
        await connection.send(messages.end())

    return send


def refuse_conflicting_options(args: argparse.Namespace) -> None:
    """One session has one source: options for another are refused, not silently dropped."""
    sources = [name for name, given in (("--wav", args.wav), ("--pcm-stdin", args.pcm_stdin), ("--play", args.play)) if given]
    if len(sources) > 1:
        raise CommandError(f"{' and '.join(sources)} are two sources; a session streams one (speech or clips)")
    if args.words is not None and args.wav is None:
        raise CommandError("--words goes with --wav (the word timings of that file)")
    if args.loop and not args.play:
        raise CommandError("--loop loops the last --play clip; give --play CLIP")
    if not sources and args.duration is None:
        raise CommandError("give --wav AUDIO, --pcm-stdin RATE, --play CLIP or --duration S")


def save_curves(path: Path, result: SessionResult) -> None:
    from gesturestream.tools.client.face_csv import write_face_csv

    names = tuple(result.ready.get("curves", ()))
    if not names:
        raise CommandError("--curves: the session has no curves (a speech session of a server with a face model has)")
    rows = [(float(frame["time_s"]), values) for frame in result.frames if (values := frame_curves(frame, result.ready))]
    write_face_csv(path, rows, float(result.ready["fps"]), names)


def run(args: argparse.Namespace) -> int:
    check_url(args.url)
    refuse_conflicting_options(args)
    if args.pcm_stdin is not None:
        inputs = stdin_inputs(args.pcm_stdin, args.chunk_ms)
        start = start_message(args, "speech", args.pcm_stdin)
    elif args.wav is not None:
        pcm, rate = read_speech_pcm16(args.wav)
        words = read_words_tsv(args.words) if args.words else []
        inputs = speech_inputs(pcm, rate, words, args.chunk_ms, realtime=not args.asap)
        start = start_message(args, "speech", rate)
    else:
        inputs = clip_inputs(args.play, loop_last=args.loop, send_end=args.duration is None)
        start = start_message(args, "clip")
    recorder = Recorder(args.record, args.url) if args.record else None
    try:
        result = asyncio.run(run_session(args.url, start, inputs, recorder))
    except SessionRefused as refusal:
        raise CommandError(f"the server refused the session: {refusal}") from None
    except KeyboardInterrupt:
        return 130
    except ConnectionError as error:
        if isinstance(error, CommandError):
            raise
        raise CommandError(f"the connection to {args.url} was lost: {error or type(error).__name__}") from None
    if args.bvh is not None and result.frames:
        write_bvh(args.bvh, frames_to_bvh(result.ready, result.frames))
    if args.curves is not None:
        save_curves(args.curves, result)
    stats = summary(result)
    text = json.dumps(stats, indent=2)
    print(text)
    if args.stats_json:
        args.stats_json.write_text(text + "\n")
    return 0 if result.end is not None and not result.errors else 1
