"""The instruction-count bench (tools/bench/instructions.py) under real valgrind: the
count of the same workload repeats within 1 %, a longer run counts more, and the figure
per session-second is their difference; and neither the inference side's figure nor the
serving side's grows more than 10 % past the counts committed in
instruction_reference.json (issue 34: a count, so the guard holds on a loaded machine).
Skipped where valgrind is not installed, except where GESTURESTREAM_REQUIRE_VALGRIND=1
(.ci/run sets it): there it fails."""

from __future__ import annotations

import importlib.metadata
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import pytest

from gesturestream.tools.bench import framing as bench_framing
from gesturestream.tools.bench import instructions as bench_instructions

pytestmark = [pytest.mark.slow, pytest.mark.system]  # callgrind runs the model ~50x slower than it runs


def _require_valgrind() -> None:
    if shutil.which("valgrind") and shutil.which("callgrind_control"):
        return
    reason = "valgrind is not installed (apt-get install valgrind)"
    if os.environ.get("GESTURESTREAM_REQUIRE_VALGRIND") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


REFERENCE = Path(__file__).with_name("instruction_reference.json")
# GESTURESTREAM_RECORD_INSTRUCTIONS=1 writes the measured counts as the new reference
# (after a change that is meant to cost more, or new numpy / onnxruntime releases: say why
# in the commit).
RECORD = os.environ.get("GESTURESTREAM_RECORD_INSTRUCTIONS") == "1"


def _environment() -> dict[str, str]:
    versions = {name: importlib.metadata.version(name) for name in ("numpy", "onnxruntime")}
    return {"python": platform.python_version(), **versions, "machine": platform.machine()}


def _within_reference(figure: str, workload: dict[str, Any], measured: float) -> None:
    """The figure against the committed count: at most ``tolerance`` times it."""
    reference = json.loads(REFERENCE.read_text(encoding="utf-8"))
    if RECORD:
        reference["figures"][figure] = {**workload, "instructions": round(measured)}
        reference["environment"] = _environment()
        REFERENCE.write_text(json.dumps(reference, indent=2) + "\n", encoding="utf-8")
        return
    entry = reference["figures"][figure]
    assert {k: entry[k] for k in workload} == workload, (entry, workload)
    limit = reference["tolerance"] * entry["instructions"]
    assert measured <= limit, (
        f"{figure}: {measured:,.0f} instructions, the reference {entry['instructions']:,} "
        f"(+{100 * (measured / entry['instructions'] - 1):.1f} %, at most +{100 * (reference['tolerance'] - 1):.0f} %); "
        f"recorded with {reference['environment']}, measured with {_environment()}"
    )


def test_the_count_repeats_and_grows_with_the_audio():
    _require_valgrind()
    result = bench_instructions.measure(sessions=1, seconds=0.4, face=True, against=None, repeats=2)
    (row,) = result["rows"]
    assert len(row["instructions_long"]) == 2
    assert row["long_runs_spread_percent"] < 1.0, row
    assert min(row["instructions_long"]) > 1.5 * row["instructions_short"], row
    # Per session-second: tens of millions (the model's own arithmetic is 75 MFLOP, done
    # eight wide), not the ~8e9 of a start-up that the difference leaves out.
    assert 5e6 < row["instructions_per_session_s"] < 1e9, row
    assert row["sessions_per_core_at_that_rate"] > 1
    assert "instructions per session-second" in bench_instructions.markdown(result)
    workload = {"sessions": 1, "seconds": [0.4, 0.8], "face": True}
    _within_reference("inference_per_session_s", workload, row["instructions_per_session_s"])


def test_the_serving_side_counts_a_real_servers_frames_and_repeats():
    """A real server under callgrind streams clip sessions to real WebSocket clients in
    the test's process: every frame of the session time arrives, the count repeats
    within 1 %, and the longer sessions' extra frames are what the figure divides."""
    _require_valgrind()
    # 2 and 4 s of session time: a real server paced by the wall clock groups its socket
    # reads and writes a little differently each run, so the count moves by ~0.1-0.4 M
    # instructions whatever the length (0.5 / 1 s sessions spread 0.2-1.2 %, over the
    # 1 % bar in a CI run; 2 / 4 s sessions 0.17 %).
    row = bench_instructions.measure_serving(sessions=2, seconds=2.0, repeats=2)
    assert row["frames"] == [2 * 60, 2 * 120]  # 30 fps of session time, each session
    assert row["long_runs_spread_percent"] < 1.0, row
    assert min(row["instructions_long"]) > 1.2 * row["instructions_short"], row
    # Per frame: framing and sending JSON and the clip player's pose, not a server's start-up.
    assert 1e4 < row["instructions_per_frame"] < 1e8, row
    assert "serving" in bench_instructions.serving_markdown(row)
    _within_reference("serving_per_frame", {"sessions": 2, "seconds": [2.0, 4.0]}, row["instructions_per_frame"])


def test_the_framing_side_counts_the_faces_share_per_frame():
    """A speech session's frames framed as JSON under callgrind: every frame of three
    repeats is framed, the count per frame (three repeats less one) is a framing's, not
    a start-up's, and frames with the face's curves cost more than those without."""
    _require_valgrind()
    with tempfile.TemporaryDirectory() as name:
        scratch = Path(name)
        counts = {}
        for face in (False, True):
            once, frames = bench_framing.count_framing(0.5, face, 1, None, scratch)
            thrice, framed = bench_framing.count_framing(0.5, face, 3, None, scratch)
            assert framed == 3 * frames and frames == 15, (frames, framed)  # 30 fps
            counts[face] = (thrice - once) / (2 * frames)
            assert 1e4 < counts[face] < 1e7, counts
    assert counts[True] > counts[False], counts  # the curves cost something to write
