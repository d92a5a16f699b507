"""CLIP's text tower from an ONNX file (``text_encoder=onnx_clip_text``).

``contrib/export_maskclip_onnx.py`` exports it beside the MaskCLIP image model: the graph takes
``(N, context_length)`` int64 token ids and returns ``(N, D)`` text embeddings (the tower's
end-of-text pooling and projection inside); the tokenizer is written beside it as a Hugging Face
``tokenizers`` file (CLIP's byte-level BPE, checked by the script against open_clip's tokenizer),
so queries are encoded here without open_clip or torch. Embeddings are L2-normalised and cached
per text.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.errors import ConfigError, InputError
from uniffield.teachers.onnx_teacher import EXPORT_HINT, open_session, read_sidecar


class OnnxClipTextEncoder:
    """Text embeddings from an exported CLIP text tower.

    Args:
        path: the text tower's ``.onnx`` file (required on first use).
        tokenizer: its ``tokenizer.json``; ``None``: the file named in the model's sidecar
            metadata (``<model>.json``), else ``tokenizer.json`` beside the model.
        prompt: template with ``{}`` where the query goes (CLIP's ``"a photo of a {}."``).
        threads: onnxruntime intra-op threads (``None``: its default).
        providers: onnxruntime execution providers (``None``: CUDA when available, else CPU).
        space: the embedding space; ``None``: the sidecar's (the image tower's space).
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None = None,
        tokenizer: str | os.PathLike[str] | None = None,
        prompt: str = "a photo of a {}.",
        threads: int | None = None,
        providers: list[str] | None = None,
        space: str | None = None,
    ) -> None:
        if not isinstance(prompt, str) or prompt.count("{}") != 1:
            raise ConfigError(
                f"text_encoder=onnx_clip_text: prompt must contain '{{}}' exactly once, got "
                f"{prompt!r}"
            )
        self.path = None if path is None else str(path)
        self._tokenizer_path = None if tokenizer is None else str(tokenizer)
        self.prompt = prompt
        self.threads = None if threads is None else int(threads)
        self.providers = None if providers is None else list(providers)
        self._space = space
        self._session: Any = None
        self._tokenizer: Any = None
        self._memo: dict[str, np.ndarray] = {}
        self._lock = threading.Lock()

    # -- files -------------------------------------------------------------------------------
    def _file(self) -> Path:
        if self.path is None:
            raise ConfigError(
                "text_encoder=onnx_clip_text: no model file set (text_encoder.path is null); "
                f"{EXPORT_HINT}"
            )
        p = Path(self.path).expanduser()
        if not p.is_file():
            raise InputError(
                f"text_encoder=onnx_clip_text: ONNX model file {str(p)!r} does not exist; "
                f"{EXPORT_HINT}"
            )
        return p

    @property
    def metadata(self) -> dict[str, Any]:
        """The export's sidecar ``<model>.json`` (``{}`` without one)."""
        return read_sidecar(self.path)

    @property
    def space(self) -> str:
        """The embedding space (the image tower's, from the export's metadata)."""
        return str(self._space or self.metadata.get("space") or "clip")

    @property
    def context_length(self) -> int:
        return int(self.metadata.get("context_length", 77))

    def tokenizer_file(self) -> Path:
        if self._tokenizer_path is not None:
            p = Path(self._tokenizer_path).expanduser()
        else:
            name = self.metadata.get("tokenizer", "tokenizer.json")
            p = self._file().parent / str(name)
        if not p.is_file():
            raise InputError(
                f"text_encoder=onnx_clip_text: tokenizer {str(p)!r} does not exist (the export "
                "script writes it beside the text model; set text_encoder.tokenizer)"
            )
        return p

    def _load(self) -> tuple[Any, Any]:
        with self._lock:
            if self._session is None:
                p = self._file()
                try:
                    from tokenizers import Tokenizer
                except ImportError as e:
                    raise ConfigError(
                        f"text_encoder=onnx_clip_text needs tokenizers ({e})"
                    ) from None
                sess = open_session(p, self.threads, self.providers, "text_encoder=onnx_clip_text")
                ins, outs = sess.get_inputs(), sess.get_outputs()
                if len(ins) != 1 or len(ins[0].shape) != 2 or "int" not in ins[0].type:
                    has = ", ".join(f"{i.name} {i.type} {list(i.shape)}" for i in ins)
                    raise InputError(
                        f"text_encoder=onnx_clip_text: {str(p)!r} must take one (N, "
                        f"{self.context_length}) integer token array; it takes {has}"
                    )
                if len(outs[0].shape) != 2:
                    raise InputError(
                        f"text_encoder=onnx_clip_text: {str(p)!r} must return (N, D) "
                        f"embeddings; it returns {list(outs[0].shape)}"
                    )
                tp = self.tokenizer_file()
                try:
                    self._tokenizer = Tokenizer.from_file(str(tp))
                except Exception as e:
                    raise InputError(
                        f"text_encoder=onnx_clip_text: cannot read tokenizer {str(tp)!r}: {e}"
                    ) from None
                self._session = sess
            return self._session, self._tokenizer

    @property
    def dim(self) -> int:
        """The embedding size (the sidecar's, else the model's output shape)."""
        if "dim" in self.metadata:
            return int(self.metadata["dim"])
        sess, _ = self._load()
        d = sess.get_outputs()[0].shape[1]
        return int(d) if isinstance(d, int) else int(self.encode(["x"]).shape[1])

    def tokenize(self, texts: list[str]) -> np.ndarray:
        """``(N, context_length)`` int64 token ids: start, the text's tokens, end, zeros after
        (open_clip's layout; texts too long are cut, keeping the end token last)."""
        _, tok = self._load()
        n = self.context_length
        out = np.zeros((len(texts), n), dtype=np.int64)
        for row, text in enumerate(texts):
            ids = tok.encode(text).ids
            if len(ids) > n:
                ids = [*ids[: n - 1], ids[-1]]
            out[row, : len(ids)] = ids
        return out

    def encode(self, texts: list[str]) -> np.ndarray:
        """``(N, D)`` float32 unit vectors of ``prompt`` applied to each text.

        Raises:
            InputError: when ``texts`` is not a list of strings.
        """
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise InputError("text_encoder.encode expects a list of strings")
        todo = list(dict.fromkeys(t for t in texts if t not in self._memo))
        if todo:
            sess, _ = self._load()
            tokens = self.tokenize([self.prompt.format(t) for t in todo])
            emb = np.asarray(
                sess.run(None, {sess.get_inputs()[0].name: tokens})[0], dtype=np.float32
            )
            emb /= np.maximum(np.linalg.norm(emb, axis=1, keepdims=True), 1e-12)
            for t, e in zip(todo, emb, strict=True):
                e.setflags(write=False)
                self._memo[t] = e
        if not texts:
            return np.zeros((0, self.dim), np.float32)
        return np.stack([self._memo[t] for t in texts]).astype(np.float32)

    def cache_key(self) -> str:
        from uniffield.teachers.cache import settings_key

        st = self._file().stat()
        return settings_key(
            {"text_encoder": "onnx_clip_text", "path": str(self._file().resolve()),
             "size": st.st_size, "mtime_ns": st.st_mtime_ns, "prompt": self.prompt}
        )  # fmt: skip

    def __repr__(self) -> str:
        return f"OnnxClipTextEncoder(path={self.path!r}, prompt={self.prompt!r})"
