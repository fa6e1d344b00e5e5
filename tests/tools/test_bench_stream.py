"""`gesturestream bench --scenario stream` runs, prints its table and writes its figures."""

import json

import pytest

from gesturestream.tools.cli import main

pytestmark = pytest.mark.sockets


def test_stream_bench_writes_a_row_per_session_count(tmp_path, capsys):
    output = tmp_path / "stream.json"
    code = main(
        ["bench", "--scenario", "stream", "--sessions", "1,3", "--seconds", "1", "--passes-per-chunk", "3", "-o", str(output)]
    )
    assert code == 0
    rows = json.loads(output.read_text())["rows"]
    assert [r["sessions"] for r in rows] == [1, 3] and all(r["passes_per_chunk"] == 3 for r in rows)
    # The later-starting sessions send fewer chunks; every one made frames at 30 fps of what it sent.
    assert 0 < rows[0]["frames"] <= 30 and rows[0]["frames"] < rows[1]["frames"] <= 3 * 30
    assert all(r["cpu_percent_of_a_core"] > 0 for r in rows)
    assert "| 3 | 1.0 | 20.0 | 3 |" in capsys.readouterr().out
