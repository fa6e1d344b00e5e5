"""ASR words on a session's audio timeline, with revisions.

A streaming recogniser sends words more than once: a partial hypothesis, then its
correction. Rule (docs/PROTOCOL.md): a later batch replaces every earlier word that
overlaps the time span it covers, from its first start to its last end; words that
only touch the span's edges stay. The timeline is bounded: ``forget_before`` drops words
that ended before a time, and at most ``max_words`` are kept (oldest dropped first).
"""

from __future__ import annotations

import bisect
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, order=True)
class TimedWord:
    start_s: float
    end_s: float
    word: str


class WordTimeline:
    def __init__(self, max_words: int = 4096) -> None:
        self.max_words = max_words
        self._words: list[TimedWord] = []  # sorted by (start_s, end_s, word)

    def __len__(self) -> int:
        return len(self._words)

    def insert(self, batch: Iterable[TimedWord]) -> None:
        new = sorted(batch)
        if not new:
            return
        span_start = new[0].start_s
        span_end = max(w.end_s for w in new)
        if span_end == span_start:  # zero-length words: replace exact matches in time only
            kept = [w for w in self._words if not (w.start_s == span_start and w.end_s == span_end)]
        else:
            kept = [w for w in self._words if w.end_s <= span_start or w.start_s >= span_end]
        for word in new:
            bisect.insort(kept, word)
        self._words = kept[-self.max_words :]

    def words_between(self, start_s: float, end_s: float) -> list[TimedWord]:
        """Words overlapping [start_s, end_s)."""
        return [w for w in self._words if w.start_s < end_s and w.end_s > start_s]

    def forget_before(self, time_s: float) -> None:
        self._words = [w for w in self._words if w.end_s >= time_s]

    @property
    def words(self) -> tuple[TimedWord, ...]:
        return tuple(self._words)


def frame_span(start_s: float, end_s: float, fps: float) -> tuple[int, int]:
    """Motion frames ``[first, stop)`` a word fills (thesis eq. 4.2/4.3): those whose
    centre ``(k + 0.5) / fps`` lies in ``[start_s, end_s)``, and at least the frame that
    holds the word's midpoint, so a very short word is never lost."""
    first = int(np.ceil(start_s * fps - 0.5))
    stop = int(np.ceil(end_s * fps - 0.5))
    if stop <= first:
        first = int(np.floor(0.5 * (start_s + end_s) * fps))
        stop = first + 1
    return max(first, 0), max(stop, 0)


def frame_word_indices(words: Iterable[TimedWord], first_frame: int, stop_frame: int, fps: float) -> list[TimedWord | None]:
    """For frames ``[first_frame, stop_frame)``, the word that fills each (or None),
    by the same rule and order as the feature store: words in time order, each filling
    its ``frame_span``, a later word overwriting an earlier one where they meet."""
    out: list[TimedWord | None] = [None] * max(0, stop_frame - first_frame)
    for word in sorted(words):
        first, stop = frame_span(word.start_s, word.end_s, fps)
        for frame in range(max(first, first_frame), min(stop, stop_frame)):
            out[frame - first_frame] = word
    return out
