"""Instructions per speech session-second: a cost figure that does not swing with the
shared machine's speed (``gesturestream bench --scenario instructions``).

Wall-clock capacity on this VM swings about 3x by the hour for the same code (issue 18);
instruction counts do not: ``valgrind --tool=callgrind`` counts the instructions a
process executes, the same for the same code and inputs whatever else the machine does.
The inference side (audio in to motion frames: features, encoder, decoder, keyframes,
faces: ``models/speech/batch.BatchRunner`` driven as the stream scenario drives it, in one
process, no clocks, no threads of ours) runs under callgrind with collection off through
the imports and model load and on only around the workload (``callgrind_control``), for
two audio lengths; their difference over the extra session-seconds is the figure, so
start-up and the per-run constants cancel. ``--against REV`` measures that revision
(a git worktree, imported in its place) in the same run, alternating with this tree's.

Beside it: the model's own arithmetic per session-second (``arithmetic_report``), and a
native run of the same workload timed with ``time.process_time`` to give this machine's
instruction rate now, hence how many sessions one core would hold at that rate.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gesturestream.tools.errors import CommandError

# The workload, as a script that runs on any revision since the runner's typed inputs
# (it uses nothing newer than BatchRunner, BatchSession, AudioChunk and the inbox; either
# module layout; before the face, --face off only): one
# process, N sessions of speech-like audio fed in 20 ms chunks, passes until idle.
WORKLOAD = r"""
import os, subprocess, sys, time
import numpy as np
try:  # the layout since 3754914 (models/speech/, models/face/, tools/bench/)
    from gesturestream.models.speech.batch import AudioChunk, BatchRunner, BatchSession, CollectedMetrics, PipelineOptions
    from gesturestream.models.face.model import load_face_model
    from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.speech.word_vectors import WordVectors
    from gesturestream.tools.bench.speech import test_audio
except ImportError:  # a revision before it, measured with --against
    from gesturestream.models.batch import AudioChunk, BatchRunner, BatchSession, CollectedMetrics, PipelineOptions
    try:
        from gesturestream.models.face import load_face_model
    except ImportError:  # before the face (issue 29): --face off only
        load_face_model = None
    from gesturestream.models.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.models.word_vectors import WordVectors
    from gesturestream.tools.bench_speech import test_audio

sessions, seconds, face, toggle = int(sys.argv[1]), float(sys.argv[2]), sys.argv[3] == "1", sys.argv[4] == "1"
model = OnnxGestureModel.load(sys.argv[5] if len(sys.argv) > 5 and sys.argv[5] else DEFAULT_MODEL_DIR)
vectors = WordVectors.load()
faced = load_face_model is not None  # a revision with the face takes its model and option
if face and not faced:
    raise SystemExit("this revision has no face: measure it with --face off")
face_model = load_face_model() if face else None
audio = test_audio(seconds + 1.0, 16000)
chunk = 320
made = [0]
def deliver(session_id, work, frames):
    made[0] += len(frames)
def fail(session_id, work, error):
    raise error
runner = BatchRunner(model, vectors, max(1, sessions), CollectedMetrics(), deliver, fail, *([face_model] if faced else []))
works = []
for index in range(sessions):
    work = BatchSession(PipelineOptions(index % 8, index, 1.0, 16000, words_wait_s=0.0, **({"face": face} if faced else {})))
    runner.add(str(index), work)
    works.append(work)
ticks = int(seconds * 1000 / 20)
if toggle:
    subprocess.run(["callgrind_control", "--instr=on", str(os.getpid())], check=True, capture_output=True)
began = time.process_time()
for tick in range(ticks):
    for index in range(sessions):
        works[index].inbox.append(AudioChunk(audio[tick * chunk : (tick + 1) * chunk]))
    while runner.run_pass():
        pass
cpu_s = time.process_time() - began
if toggle:
    subprocess.run(["callgrind_control", "--instr=off", str(os.getpid())], check=True, capture_output=True)
print("RESULT", made[0], cpu_s, flush=True)
"""

# A callgrind file's ``totals:`` line is its count (its ``summary:`` line says 0 when
# collection starts off and is switched on later, as here); callgrind also prints the
# total it collected on stderr: the two must agree.
TOTALS = re.compile(rb"^totals: (\d+)", re.MULTILINE)
COLLECTED = re.compile(rb"Collected : (\d+)")


def require_callgrind() -> None:
    """Every side of the instructions scenario runs under valgrind's callgrind."""
    if shutil.which("valgrind") is None or shutil.which("callgrind_control") is None:
        raise CommandError("the instructions scenario needs valgrind (Debian: apt-get install valgrind)")


def collected_instructions(out: Path, stderr: bytes) -> int:
    """The instructions callgrind counted into ``out`` (and its per-thread files, which
    are then deleted), checked against the total it printed on ``stderr``."""
    files = list(out.parent.glob(out.name + "*"))
    counted = sum(int(m) for path in files for m in TOTALS.findall(path.read_bytes()))
    for path in files:
        path.unlink()
    collected = sum(int(m) for m in COLLECTED.findall(stderr))
    if counted != collected:
        raise CommandError(f"callgrind's files count {counted} instructions, its own summary {collected}")
    return counted


def _environment(import_root: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    # Everything that could make two runs of the same code differ: hash seeds, thread pools.
    env.update(PYTHONHASHSEED="0", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    if import_root is not None:
        env["PYTHONPATH"] = str(import_root)
    return env


def _workload_args(sessions: int, seconds: float, face: bool, toggle: bool, model_dir: Path | None) -> list[str]:
    flags = ["1" if face else "0", "1" if toggle else "0", str(model_dir or "")]
    return [sys.executable, "-c", WORKLOAD, str(sessions), str(seconds), *flags]


def count_instructions(
    sessions: int, seconds: float, face: bool, import_root: Path | None, scratch: Path, model_dir: Path | None = None
) -> int:
    """Instructions the workload's part after start-up executes, by callgrind."""
    out = scratch / f"callgrind-{time.monotonic_ns()}.out"
    command = [
        "valgrind",
        "--tool=callgrind",
        "--instr-atstart=no",
        f"--callgrind-out-file={out}",
        *_workload_args(sessions, seconds, face, toggle=True, model_dir=model_dir),
    ]
    done = subprocess.run(command, env=_environment(import_root), capture_output=True, cwd=scratch)
    if done.returncode != 0 or b"RESULT" not in done.stdout:
        raise CommandError(f"the workload under callgrind failed: {done.stderr.decode(errors='replace')[-2000:]}")
    return collected_instructions(out, done.stderr)


def native_cpu_s(
    sessions: int, seconds: float, face: bool, import_root: Path | None, scratch: Path, model_dir: Path | None = None
) -> float:
    done = subprocess.run(
        _workload_args(sessions, seconds, face, toggle=False, model_dir=model_dir),
        env=_environment(import_root),
        capture_output=True,
        cwd=scratch,
    )
    match = re.search(rb"RESULT (\d+) ([0-9.e+-]+)", done.stdout)
    if done.returncode != 0 or match is None:
        raise CommandError(f"the workload failed: {done.stderr.decode(errors='replace')[-2000:]}")
    return float(match.group(2))


def import_root_for(revision: str, scratch: Path) -> Path:
    """A checkout of ``revision`` (a git worktree of the repository in the current
    directory) laid out as the installed namespace (gesturestream.models -> models/
    ...), to put first on PYTHONPATH."""
    tree = scratch / "worktree"
    added = subprocess.run(["git", "worktree", "add", "--detach", str(tree), revision], capture_output=True, text=True)
    if added.returncode != 0:
        raise CommandError(f"--against {revision}: run from the repository ({added.stderr.strip()})")
    root = scratch / "imports"
    (root / "gesturestream").mkdir(parents=True)
    for package in ("models", "protocol", "server", "tools", "training"):
        (root / "gesturestream" / package).symlink_to(tree / package)
    return root


def remove_worktree(scratch: Path) -> None:
    subprocess.run(["git", "worktree", "remove", "--force", str(scratch / "worktree")], capture_output=True)


def measure(
    sessions: int, seconds: float, face: bool, against: str | None, repeats: int = 2, models: list[Path] | None = None
) -> dict[str, Any]:
    """Per version: the counts at ``seconds`` and ``2 * seconds`` (the longer one
    ``repeats`` times, to show the count repeats), the difference per session-second,
    and a native timing of the longer run. ``models``: this tree with each of these
    model directories instead (one version each), rather than the bundled model."""
    require_callgrind()
    from gesturestream.models.speech.onnx_model import DEFAULT_MODEL_DIR, OnnxGestureModel
    from gesturestream.tools.bench.flops import arithmetic_report

    with tempfile.TemporaryDirectory(prefix="gesturestream-instructions-") as name:
        scratch = Path(name)
        # version -> (the import root: None for this tree; the model directory: None for the bundled one)
        versions: dict[str, tuple[Path | None, Path | None]] = {"this tree": (None, None)}
        if models:
            versions = {f"this tree, model {path}": (None, path) for path in models}
        try:
            if against:
                versions[f"{against}"] = (import_root_for(against, scratch), None)
            counts: dict[str, dict[str, list[int]]] = {version: {"short": [], "long": []} for version in versions}
            for _ in range(repeats):  # alternating: version A, version B, A, B ...
                for version, (root, model_dir) in versions.items():
                    for length, audio_s in (("short", seconds), ("long", 2 * seconds)):
                        if length == "short" and counts[version]["short"]:
                            continue  # one short run suffices: the long ones show the repeatability
                        counts[version][length].append(count_instructions(sessions, audio_s, face, root, scratch, model_dir))
                        print(json.dumps({"version": version, "audio_s": audio_s, "instructions": counts[version][length][-1]}))
            cpu = {
                version: native_cpu_s(sessions, 2 * seconds, face, root, scratch, model_dir)
                for version, (root, model_dir) in versions.items()
            }
        finally:
            if against:
                remove_worktree(scratch)
    arithmetic = arithmetic_report(OnnxGestureModel.load(DEFAULT_MODEL_DIR))
    rows = []
    for version, runs in counts.items():
        long_runs, short = runs["long"], runs["short"][0]
        per_session_s = (min(long_runs) - short) / (sessions * seconds)
        rate = long_runs[0] / cpu[version]  # instructions per CPU second, natively, in this run
        rows.append(
            {
                "version": version,
                "sessions": sessions,
                "audio_s": [seconds, 2 * seconds],
                "face": face,
                "instructions_short": short,
                "instructions_long": long_runs,
                "long_runs_spread_percent": round(100 * (max(long_runs) - min(long_runs)) / min(long_runs), 4),
                "instructions_per_session_s": round(per_session_s),
                "native_cpu_s_long": round(cpu[version], 3),
                "instructions_per_cpu_s": round(rate),
                "sessions_per_core_at_that_rate": round(rate / per_session_s, 1),
            }
        )
    return {"rows": rows, "model_flop_per_session_s": arithmetic["flops_per_session_second"], "arithmetic": arithmetic}


def markdown(result: dict[str, Any]) -> str:
    flop = result.get("model_flop_per_session_s")
    lines = [
        "| version | sessions | audio (s) | instructions per session-second | long runs' spread | instructions/s natively "
        "| sessions per core at that rate |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        audio = " / ".join(f"{s:g}" for s in row["audio_s"])
        lines.append(
            f"| {row['version']} | {row['sessions']} | {audio} | {row['instructions_per_session_s'] / 1e6:.1f} M | "
            f"{row['long_runs_spread_percent']} % | {row['instructions_per_cpu_s'] / 1e9:.2f} G | "
            f"{row['sessions_per_core_at_that_rate']} |"
        )
    if flop:
        lines.append(f"\nThe model's own arithmetic: {flop / 1e6:.1f} MFLOP per session-second.")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------ the serving side

# A real server (no model: clip sessions) under callgrind, its clients in the bench's own
# process (not counted): each session streams a looping clip as JSON LiveLink frames over
# WebSocket, asap, for duration_s of session time. Collection is on from before the
# sessions start to after they end, so the difference of two durations is the frames'
# own cost: the clip player's pose, framing and sending.
SERVER = r"""
import asyncio, signal
from gesturestream.server.app import GestureServer
from gesturestream.server.config import ServerConfig

async def main():
    server = GestureServer(ServerConfig(ws_port=0, tcp_port=None, speech=False))
    await server.start()
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    print("PORT", server.ws_port, flush=True)
    await stop.wait()
    await server.stop()

asyncio.run(main())
"""
SERVING_CLIP = "wave_right_hand"
SERVER_START_TIMEOUT_S = 600.0  # imports under valgrind are slow


async def _clip_sessions(port: int, sessions: int, seconds: float) -> int:
    import websockets

    start = {"type": "start", "version": 1, "source": "clip", "format": "livelink", "encoding": "json"}
    start.update(pacing="asap", duration_s=seconds)

    async def one() -> int:
        async with websockets.connect(f"ws://127.0.0.1:{port}/", max_size=None, open_timeout=120) as ws:
            await ws.send(json.dumps(start))
            await ws.recv()  # ready
            await ws.send(json.dumps({"type": "play", "clip": SERVING_CLIP, "loop": True}))
            frames = 0
            async for message in ws:
                kind = json.loads(message).get("type")
                if kind == "frame":
                    frames += 1
                elif kind == "end":
                    return frames
                elif kind == "error":
                    raise CommandError(f"the serving workload's session failed: {message!r}")
        return frames

    return sum(await asyncio.gather(*(one() for _ in range(sessions))))


def count_serving(sessions: int, seconds: float, scratch: Path) -> tuple[int, int]:
    """Instructions the server executes while ``sessions`` clip sessions stream
    ``seconds`` each, and the frames the clients received."""
    import signal

    out = scratch / f"callgrind-serving-{time.monotonic_ns()}.out"
    command = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}", sys.executable, "-c", SERVER]
    server = subprocess.Popen(
        command, env=_environment(None), stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=scratch, text=True
    )
    try:
        began = time.monotonic()
        assert server.stdout is not None
        line = server.stdout.readline()  # blocks until the server listens (or exits)
        if not line.startswith("PORT") or time.monotonic() - began > SERVER_START_TIMEOUT_S:
            raise CommandError(f"the server under callgrind did not start: {line!r}")
        port = int(line.split()[1])
        subprocess.run(["callgrind_control", "--instr=on", str(server.pid)], check=True, capture_output=True)
        frames = asyncio.run(_clip_sessions(port, sessions, seconds))
        subprocess.run(["callgrind_control", "--instr=off", str(server.pid)], check=True, capture_output=True)
        server.send_signal(signal.SIGTERM)
        _, stderr = server.communicate(timeout=SERVER_START_TIMEOUT_S)
    finally:
        if server.poll() is None:
            server.kill()
            server.wait()
    counted = collected_instructions(out, stderr.encode())
    if counted == 0:
        raise CommandError("callgrind counted no instructions of the serving workload")
    return counted, frames


def measure_serving(sessions: int, seconds: float, repeats: int = 2) -> dict[str, Any]:
    """The serving side per session-second: the counts at ``seconds`` and ``2 * seconds``
    of session time (the longer ``repeats`` times), their difference over the extra
    session-seconds, and per frame sent."""
    require_callgrind()
    with tempfile.TemporaryDirectory(prefix="gesturestream-serving-") as name:
        scratch = Path(name)
        short, short_frames = count_serving(sessions, seconds, scratch)
        print(json.dumps({"side": "serving", "seconds": seconds, "instructions": short, "frames": short_frames}))
        long_runs, long_frames = [], 0
        for _ in range(repeats):
            count, long_frames = count_serving(sessions, 2 * seconds, scratch)
            long_runs.append(count)
            print(json.dumps({"side": "serving", "seconds": 2 * seconds, "instructions": count, "frames": long_frames}))
    extra_frames = long_frames - short_frames
    per_session_s = (min(long_runs) - short) / (sessions * seconds)
    return {
        "side": "serving",
        "sessions": sessions,
        "session_s": [seconds, 2 * seconds],
        "frames": [short_frames, long_frames],
        "instructions_short": short,
        "instructions_long": long_runs,
        "long_runs_spread_percent": round(100 * (max(long_runs) - min(long_runs)) / min(long_runs), 4),
        "instructions_per_session_s": round(per_session_s),
        "instructions_per_frame": round((min(long_runs) - short) / extra_frames) if extra_frames > 0 else None,
    }


def serving_markdown(row: dict[str, Any]) -> str:
    seconds = " / ".join(f"{s:g}" for s in row["session_s"])
    frames = " / ".join(str(f) for f in row["frames"])
    return (
        "| side | sessions | session time (s) | frames | instructions per session-second | per frame | long runs' spread |\n"
        "|---|---|---|---|---|---|---|\n"
        f"| serving (clip sessions, JSON LiveLink over WebSocket) | {row['sessions']} | {seconds} | {frames} | "
        f"{row['instructions_per_session_s'] / 1e6:.2f} M | {row['instructions_per_frame']} | "
        f"{row['long_runs_spread_percent']} % |\n"
    )
