"""ASR word revisions on the audio timeline."""

import pytest

from gesturestream.models.speech.words import TimedWord, WordTimeline

pytestmark = pytest.mark.unit


def w(word: str, start_s: float, end_s: float) -> TimedWord:
    return TimedWord(start_s, end_s, word)


def test_a_later_batch_replaces_the_words_it_covers():
    timeline = WordTimeline()
    timeline.insert([w("hello", 0.0, 0.4), w("word", 0.5, 0.9)])
    timeline.insert([w("whirled", 0.45, 1.0), w("peace", 1.0, 1.4)])  # the recogniser revised "word"
    assert [x.word for x in timeline.words] == ["hello", "whirled", "peace"]
    timeline.insert([w("hullo", 0.0, 0.4)])
    assert [x.word for x in timeline.words] == ["hullo", "whirled", "peace"]


def test_words_touching_the_span_stay_and_order_is_by_time():
    timeline = WordTimeline()
    timeline.insert([w("b", 1.0, 2.0)])
    timeline.insert([w("a", 0.0, 1.0)])
    timeline.insert([w("c", 2.0, 3.0)])
    assert [x.word for x in timeline.words] == ["a", "b", "c"]
    assert [x.word for x in timeline.words_between(0.5, 1.5)] == ["a", "b"]


def test_bounded():
    timeline = WordTimeline(max_words=3)
    for n in range(10):
        timeline.insert([w(str(n), n, n + 0.5)])
    assert [x.word for x in timeline.words] == ["7", "8", "9"]
    timeline.forget_before(8.6)
    assert [x.word for x in timeline.words] == ["9"]
    timeline.insert([])
    assert len(timeline) == 1
