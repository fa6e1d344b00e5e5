"""The garbage collector for a long-running serving process (the loop process under
``serve`` and each inference child).

What starting made (imports, the model, the clip library) lives for good: frozen, the
collector's full passes skip it (they took 34-78 ms of the loop, one every ~6 s, at 150
sessions). Young collections run every 10,000 net allocations instead of 700 (objects
that live a while, such as frames queued ~0.5 s for their due time, are then traversed
far less often -- the reasoning; the total is what was measured). Summed gc.callbacks
time in a 100-session run (loop + child), 5 alternating pairs: default 210-956 ms, these
67-163 ms. Cycles are rare here; reference counting frees the rest at once either way.
"""

from __future__ import annotations

import gc

YOUNG_COLLECTION_THRESHOLD = 10_000


def settle_after_start() -> None:
    gc.collect()
    gc.freeze()
    _, middle, old = gc.get_threshold()
    gc.set_threshold(YOUNG_COLLECTION_THRESHOLD, middle, old)
