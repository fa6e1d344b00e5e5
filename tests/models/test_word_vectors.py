"""The shipped static word vectors: semantic neighbours and the OOV fallback."""

import numpy as np
import pytest

from gesturestream.models.speech.word_vectors import TABLE_DIR, TABLE_FILE, WordVectors

pytestmark = pytest.mark.unit

VECTORS = WordVectors.load()


def cosine(a: str, b: str) -> float:
    x, y = VECTORS.vector(a), VECTORS.vector(b)
    return float(x @ y / (np.linalg.norm(x) * np.linalg.norm(y)))


def test_table_size_and_shape():
    assert (TABLE_DIR / TABLE_FILE).stat().st_size < 25e6
    assert VECTORS.dim == 384 and len(VECTORS.tokens) == 30522


def test_related_words_are_closer_than_unrelated_ones():
    for word, near, far in [
        ("hello", "hi", "table"),
        ("goodbye", "bye", "banana"),
        ("thanks", "thank", "chair"),
        ("here", "there", "apple"),
    ]:
        assert cosine(word, near) > cosine(word, far) + 0.2, (word, near, far)


def test_normalisation_and_fallbacks():
    np.testing.assert_array_equal(VECTORS.vector("Hello!"), VECTORS.vector("hello"))
    oov = VECTORS.vector("snorkelling")
    assert [VECTORS.tokens[i] for i in VECTORS.wordpieces("snorkelling")] == ["s", "##nor", "##kell", "##ing"]
    assert abs(np.linalg.norm(oov) - 1) < 1e-5
    assert not np.allclose(oov, VECTORS.vector("snorkel"))
    assert np.all(VECTORS.vector("") == 0) and np.all(VECTORS.vector("...") == 0)
    assert np.all(VECTORS.vector("\u2603\u2603") == 0)  # no piece covers it: zero, like a frame with no word
