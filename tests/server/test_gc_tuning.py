"""server/gc_tuning: what a serving process does to its collector after start (run in a
fresh interpreter: it changes the process's collector for good)."""

from __future__ import annotations

import subprocess
import sys

import pytest

pytestmark = pytest.mark.sockets


def test_settle_after_start_freezes_and_raises_the_young_threshold() -> None:
    code = (
        "import gc; from gesturestream.server.gc_tuning import settle_after_start, YOUNG_COLLECTION_THRESHOLD;"
        "kept = [[i] for i in range(1000)]; before = gc.get_threshold(); settle_after_start();"
        "print(gc.get_freeze_count() >= 1000, gc.get_threshold() == (YOUNG_COLLECTION_THRESHOLD, *before[1:]), before[0])"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["True", "True", "700"]
