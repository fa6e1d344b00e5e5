"""The instruction-count bench (tools/bench_instructions.py) under real valgrind: the
count of the same workload repeats within 1 %, a longer run counts more, and the figure
per session-second is their difference. Skipped where valgrind is not installed, except
where GESTURESTREAM_REQUIRE_VALGRIND=1 (.ci/run sets it): there it fails."""

from __future__ import annotations

import os
import shutil

import pytest

from gesturestream.tools import bench_instructions

pytestmark = pytest.mark.slow  # callgrind runs the model ~50x slower than it runs


def _require_valgrind() -> None:
    if shutil.which("valgrind") and shutil.which("callgrind_control"):
        return
    reason = "valgrind is not installed (apt-get install valgrind)"
    if os.environ.get("GESTURESTREAM_REQUIRE_VALGRIND") == "1":
        pytest.fail(reason)
    pytest.skip(reason)


def test_the_count_repeats_and_grows_with_the_audio():
    _require_valgrind()
    result = bench_instructions.measure(sessions=1, seconds=0.4, face=False, against=None, repeats=2)
    (row,) = result["rows"]
    assert len(row["instructions_long"]) == 2
    assert row["long_runs_spread_percent"] < 1.0, row
    assert min(row["instructions_long"]) > 1.5 * row["instructions_short"], row
    # Per session-second: tens of millions (the model's own arithmetic is 75 MFLOP, done
    # eight wide), not the ~8e9 of a start-up that the difference leaves out.
    assert 5e6 < row["instructions_per_session_s"] < 1e9, row
    assert row["sessions_per_core_at_that_rate"] > 1
    assert "instructions per session-second" in bench_instructions.markdown(result)
