"""A deterministic, dependency-free text encoder for unit tests and offline fallbacks.

Character n-grams are hashed (BLAKE2) into signed buckets and L2-normalised: similar strings get
similar embeddings, and the same string always gets the same one, on every machine. It has no
semantics beyond spelling; the MiniLM encoder gives real sentence embeddings.
"""

from __future__ import annotations

import hashlib

import numpy as np

from uniffield.errors import ConfigError, InputError


class HashingTextEncoder:
    """Bag of hashed character n-grams.

    Args:
        dim: embedding size.
        ngram: the longest n-gram; n-grams of length ``ngram`` and ``ngram - 1`` are hashed.
    """

    def __init__(self, dim: int = 64, ngram: int = 3) -> None:
        if dim < 2 or ngram < 1:
            raise ConfigError(f"text_encoder: dim must be >= 2 and ngram >= 1, got {dim}, {ngram}")
        self.dim = int(dim)
        self.ngram = int(ngram)
        #: the embedding space: one per (dim, ngram)
        self.space = f"hashing-{self.dim}-{self.ngram}"

    def _grams(self, text: str) -> list[str]:
        t = f" {text.lower().strip()} "
        sizes = {max(1, self.ngram - 1), self.ngram}
        return [t[i : i + n] for n in sizes for i in range(max(1, len(t) - n + 1))]

    def encode(self, texts: list[str]) -> np.ndarray:
        """``(N, dim)`` float32, each row of unit length."""
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise InputError("text_encoder.encode expects a list of strings")
        out = np.zeros((len(texts), self.dim), dtype=np.float32)
        for row, text in enumerate(texts):
            for g in self._grams(text):
                h = int.from_bytes(hashlib.blake2b(g.encode(), digest_size=8).digest(), "little")
                out[row, h % self.dim] += 1.0 if (h >> 63) & 1 else -1.0
            n = np.linalg.norm(out[row])
            out[row] = out[row] / n if n > 0 else np.eye(self.dim, dtype=np.float32)[0]
        return out
