# Deterministic hashed character n-grams (tests, offline fallback; no semantics).
name: hashing
dim: 64
ngram: 3
