"""Static semantic word vectors, torch-free at run time.

The table (``models/word_vectors/``) holds one 384-d vector per WordPiece token of the
all-MiniLM-L6-v2 vocabulary, made by running the sentence-transformer on each token
alone (``training/build_word_vectors.py``), stored as int8 with a per-row scale.

Lookup of a word: lower-cased and stripped of surrounding punctuation; a whole-word
entry is used as it is; an out-of-vocabulary word falls back to the mean of its
WordPiece pieces (greedy longest match, BERT's own algorithm), re-normalised; a word
with no usable piece (empty, or only unknown characters) gets the zero vector, which is
also what frames without any word get.
"""

from __future__ import annotations

import string
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

TABLE_DIR = Path(__file__).parents[1] / "word_vectors"
TABLE_FILE = "minilm_wordpiece_int8.npz"
_STRIP = string.punctuation + string.whitespace + "“”‘’…"


@dataclass(frozen=True)
class WordVectors:
    tokens: tuple[str, ...]
    quantised: NDArray[np.int8]  # (V, D)
    scales: NDArray[np.float32]  # (V,)

    @classmethod
    def load(cls, directory: Path = TABLE_DIR) -> WordVectors:
        with np.load(directory / TABLE_FILE) as data:
            tokens = tuple(str(t) for t in data["tokens"])
            return cls(tokens, data["quantised"], data["scales"])

    @property
    def dim(self) -> int:
        return int(self.quantised.shape[1])

    @property
    def index(self) -> dict[str, int]:
        return _index(self.tokens)

    def token_vector(self, token_id: int) -> NDArray[np.float32]:
        return self.quantised[token_id].astype(np.float32) * self.scales[token_id]

    def wordpieces(self, word: str) -> list[int]:
        """BERT WordPiece: greedy longest match, continuation pieces prefixed with ##."""
        index = self.index
        pieces: list[int] = []
        start = 0
        while start < len(word):
            end = len(word)
            found = None
            while end > start:
                piece = word[start:end] if start == 0 else "##" + word[start:end]
                if piece in index:
                    found = index[piece]
                    break
                end -= 1
            if found is None:
                return []  # BERT maps the whole word to [UNK]
            pieces.append(found)
            start = end
        return pieces

    def vector(self, word: str) -> NDArray[np.float32]:
        key = word.lower().strip(_STRIP)
        index = self.index
        if key in index:
            return self.token_vector(index[key])
        pieces = self.wordpieces(key) if key else []
        if not pieces:
            return np.zeros(self.dim, dtype=np.float32)
        mean = np.mean([self.token_vector(p) for p in pieces], axis=0)
        return (mean / max(float(np.linalg.norm(mean)), 1e-8)).astype(np.float32)


@lru_cache(maxsize=4)
def _index(tokens: tuple[str, ...]) -> dict[str, int]:
    return {token: i for i, token in enumerate(tokens)}
