"""Word features on frames, as a server will compute them from a revised timeline, are
the store's: same frames, same vectors."""

import numpy as np
import pytest

from gesturestream.models.speech.word_vectors import WordVectors
from gesturestream.models.speech.words import TimedWord, WordTimeline, frame_span, frame_word_indices

pytestmark = pytest.mark.unit

VECTORS = WordVectors.load()


def store_style_ids(words: list[TimedWord], frame_count: int, fps: float) -> tuple[np.ndarray, list[str]]:
    """The feature store's assignment (models/dataset/feature_store.py), restated."""
    vocabulary: dict[str, int] = {}
    ids = np.full(frame_count, -1)
    for word in words:
        word_id = vocabulary.setdefault(word.word.lower(), len(vocabulary))
        first, stop = frame_span(word.start_s, word.end_s, fps)
        ids[first : min(stop, frame_count)] = word_id
    return ids, list(vocabulary)


def test_streamed_frame_words_equal_the_stores():
    rng = np.random.default_rng(4)
    words, t = [], 0.3
    for n in range(40):
        length = float(rng.uniform(0.02, 0.6))  # very short words included
        words.append(TimedWord(round(t, 3), round(t + length, 3), f"word{n % 7}"))
        t += length + float(rng.uniform(0.0, 0.4))
    frame_count = int(t * 30) + 5
    ids, vocabulary = store_style_ids(sorted(words), frame_count, 30.0)
    timeline = WordTimeline()
    timeline.insert(words)
    streamed = []
    position = 0
    while position < frame_count:  # frame ranges of any size, as keyframes come due
        stop = min(frame_count, position + int(rng.integers(1, 40)))
        streamed += frame_word_indices(timeline.words, position, stop, 30.0)
        position = stop
    expected = [vocabulary[i] if i >= 0 else None for i in ids]
    assert [w.word.lower() if w else None for w in streamed] == expected
    for frame in np.flatnonzero(ids >= 0)[:20]:
        word = streamed[frame]
        assert word is not None
        np.testing.assert_array_equal(VECTORS.vector(word.word), VECTORS.vector(vocabulary[ids[frame]]))
    # Every word reaches at least one frame, however short.
    assert {w.word for w in words} == {w.word for w in streamed if w}


def test_a_revision_changes_the_frames_it_covers_only():
    timeline = WordTimeline()
    timeline.insert([TimedWord(0.0, 0.5, "hello"), TimedWord(0.6, 1.0, "word")])
    before = frame_word_indices(timeline.words, 0, 30, 30.0)
    timeline.insert([TimedWord(0.6, 1.0, "world")])
    after = frame_word_indices(timeline.words, 0, 30, 30.0)
    assert before[:15] == after[:15]
    assert {w.word for w in after[18:30] if w} == {"world"}
