"""A short run of the fuzzer (tools/bench/fuzz.py) against a real ``gesturestream serve``
process: every hostile input gets a documented code or a documented close, nothing
crashes, hangs or logs a traceback, and the healthy session beside it keeps its pace."""

import pytest

from gesturestream.tools.bench.fuzz import fuzz

pytestmark = pytest.mark.sockets


@pytest.mark.slow
async def test_two_thousand_hostile_inputs_escape_nothing(tmp_path):
    report = await fuzz(2000, seed=7, log_path=tmp_path / "server.log", progress=False)
    assert report.inputs >= 2000 and report.cases > 300 and report.floods >= 1  # seeded: 3 floods of valid messages
    assert report.escapes == 0, report.examples
    assert {"invalid_message", "malformed_message", "unknown_message_type", "bad_audio"} <= set(report.codes)
    assert report.healthy_frames > 30 and report.healthy_dropped == 0  # the run lasts a few seconds
    assert report.healthy_max_gap_s < 0.5
    assert report.server_fds_after <= report.server_fds_before + 2
