"""The face's share of the serving side, in instructions (``gesturestream bench --scenario
instructions --side framing``): a speech session's real frames (the bundled model's, with
and without its face, on the bench's speech-like audio) framed as JSON LiveLink in calls
of a pass's frames, under callgrind with collection on around the framing only; two
repeat counts, so their difference per frame is the framing's own cost. The serving
side's clip sessions (``instructions.measure_serving``) carry no curves.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from gesturestream.tools.bench.instructions import (
    _environment,
    collected_instructions,
    import_root_for,
    remove_worktree,
    require_callgrind,
)
from gesturestream.tools.errors import CommandError

FRAMING = r"""
import os, subprocess, sys
from gesturestream.models.face.model import ARKIT_CURVES, load_face_model
from gesturestream.models.speech.onnx_model import OnnxGestureModel
from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.server.framer import Framer
from gesturestream.tools.bench.speech import test_audio
from gesturestream.tools.commands.generate import generate_frames

seconds, face, repeats, burst = float(sys.argv[1]), sys.argv[2] == "1", int(sys.argv[3]), int(sys.argv[4])
model = OnnxGestureModel.load()
frames = generate_frames(model, WordVectors.load(), test_audio(seconds, 16000), 16000, face=load_face_model() if face else None)
framer = Framer(model.layout.skeleton, "livelink", "xyzw", "unreal", "json", tuple(ARKIT_CURVES) if face else ())
subprocess.run(["callgrind_control", "--instr=on", str(os.getpid())], check=True, capture_output=True)
framed = 0
for _ in range(repeats):
    for at in range(0, len(frames), burst):
        framed += len(framer.motion_frames(frames[at : at + burst]))
subprocess.run(["callgrind_control", "--instr=off", str(os.getpid())], check=True, capture_output=True)
print("RESULT", framed, flush=True)
"""
FRAMING_BURST = 5  # frames a call: a speech session's frames of a pass


def count_framing(seconds: float, face: bool, repeats: int, import_root: Path | None, scratch: Path) -> tuple[int, int]:
    """Instructions of framing the frames of ``seconds`` of audio ``repeats`` times, and
    the frames framed."""
    out = scratch / f"callgrind-framing-{time.monotonic_ns()}.out"
    command = ["valgrind", "--tool=callgrind", "--instr-atstart=no", f"--callgrind-out-file={out}", sys.executable]
    command += ["-c", FRAMING, str(seconds), "1" if face else "0", str(repeats), str(FRAMING_BURST)]
    done = subprocess.run(command, env=_environment(import_root), capture_output=True, cwd=scratch)
    match = re.search(rb"RESULT (\d+)", done.stdout)
    if done.returncode != 0 or match is None:
        raise CommandError(f"the framing workload under callgrind failed: {done.stderr.decode(errors='replace')[-2000:]}")
    return collected_instructions(out, done.stderr), int(match.group(1))


def measure_framing(seconds: float, against: str | None, fps: float = 30.0) -> dict[str, Any]:
    """Per version and face off / on: instructions a frame of framing (the difference of
    3 and 1 repeats), twice each to show it repeats, and the face's share."""
    require_callgrind()
    rows = []
    with tempfile.TemporaryDirectory(prefix="gesturestream-framing-") as name:
        scratch = Path(name)
        versions: dict[str, Path | None] = {"this tree": None}
        try:
            if against:
                versions[against] = import_root_for(against, scratch)
            for version, root in versions.items():
                per_frame: dict[str, list[int]] = {}
                for face in (False, True):
                    once, frames = count_framing(seconds, face, 1, root, scratch)
                    runs = [count_framing(seconds, face, 3, root, scratch)[0] - once for _ in range(2)]
                    per_frame["on" if face else "off"] = [round(run / (2 * frames)) for run in runs]
                    print(json.dumps({"side": "framing", "version": version, "face": face, "per_frame": per_frame}))
                off, on = min(per_frame["off"]), min(per_frame["on"])
                rows.append(
                    {
                        "version": version,
                        "audio_s": seconds,
                        "frames_a_call": FRAMING_BURST,
                        "instructions_per_frame_face_off": per_frame["off"],
                        "instructions_per_frame_face_on": per_frame["on"],
                        "face_per_frame": on - off,
                        "face_per_session_s": round((on - off) * fps),
                        "per_session_s_face_off": round(off * fps),
                        "per_session_s_face_on": round(on * fps),
                    }
                )
        finally:
            if against:
                remove_worktree(scratch)
    return {"side": "framing", "rows": rows}


def framing_markdown(result: dict[str, Any]) -> str:
    lines = [
        "| version | framing a frame, face off | face on | the face's share | per session-second (30 fps), off / on |",
        "|---|---|---|---|---|",
    ]
    for row in result["rows"]:
        off, on = min(row["instructions_per_frame_face_off"]), min(row["instructions_per_frame_face_on"])
        lines.append(
            f"| {row['version']} | {off / 1e3:.1f} k | {on / 1e3:.1f} k | +{row['face_per_frame'] / 1e3:.1f} k "
            f"({100 * row['face_per_frame'] / off:.0f} %) | {row['per_session_s_face_off'] / 1e6:.2f} M / "
            f"{row['per_session_s_face_on'] / 1e6:.2f} M |"
        )
    return "\n".join(lines) + "\n"
