"""A per-frame disk cache of teacher features.

Teacher features cost far more than reading them back (a ViT per frame for MaskCLIP), and
training visits every frame many times, so each frame's features are stored once as an ``.npz``
(float16) under::

    <root>/teachers/<teacher key[:16]>/<scene>/<frame id>.npz

``root`` defaults to ``$UNIFFIELD_CACHE`` or ``~/.cache/uniffield``. The teacher key is a hash of
everything that changes a teacher's output (:func:`settings_key`); each file also records a
fingerprint of the frame's pixels, so a scene regenerated under the same name is recomputed rather
than served stale. Files are written atomically (:func:`uniffield.io_utils.atomic_write`) and read
with ``allow_pickle=False``.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.errors import ConfigError, InputError
from uniffield.io_utils import atomic_write, cache_root
from uniffield.types import RGBDFrame

_SIMPLE = (bool, int, float, str, type(None))


def describe(obj: Any) -> dict[str, Any]:
    """The settings of a component, for hashing: its class and its public simple attributes.

    Attributes that are numbers, strings, booleans, ``None`` or tuples/lists of those are kept;
    private (``_``-prefixed) attributes, models and caches are left out.
    """
    out: dict[str, Any] = {"class": f"{type(obj).__module__}.{type(obj).__qualname__}"}
    for k, v in sorted(vars(obj).items()) if hasattr(obj, "__dict__") else []:
        if k.startswith("_"):
            continue
        if isinstance(v, _SIMPLE):
            out[k] = v
        elif isinstance(v, tuple | list) and all(isinstance(x, _SIMPLE) for x in v):
            out[k] = list(v)
    return out


def settings_key(settings: dict[str, Any]) -> str:
    """A stable hex digest (SHA-1) of a JSON-serialisable settings mapping."""
    text = json.dumps(settings, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha1(text.encode()).hexdigest()


def frame_fingerprint(frame: RGBDFrame) -> str:
    """A short digest of what a teacher sees of ``frame``: its colour image and labels."""
    h = hashlib.blake2b(digest_size=12)
    for arr in (frame.rgb, frame.labels):
        if arr is None:
            h.update(b"none")
            continue
        a = np.ascontiguousarray(arr)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name).strip(".") or "_"


class TeacherCache:
    """Teacher features per frame, on disk.

    Args:
        root: cache base folder; files go to ``<root>/teachers/``. ``None``: ``$UNIFFIELD_CACHE``
            or ``~/.cache/uniffield``.
        teacher_key: a string identifying the teacher and all its settings (a teacher's
            ``cache_key()``); two teachers that may give different features must differ here.

    >>> cache = TeacherCache(tmp, teacher.cache_key())  # doctest: +SKIP
    >>> feats = cache.get(frame, teacher.features)      # computed once, then read back
    """

    def __init__(self, root: str | Path | None, teacher_key: str) -> None:
        if not isinstance(teacher_key, str) or not teacher_key:
            raise ConfigError(
                f"TeacherCache: teacher_key must be a non-empty string, got {teacher_key!r}"
            )
        self.teacher_key = teacher_key
        base = Path(root) if root is not None else cache_root()
        self.folder = base / "teachers" / _safe(settings_key({"teacher": teacher_key})[:16])
        self.hits = 0
        self.misses = 0

    @classmethod
    def for_teacher(cls, teacher: Any, root: str | Path | None = None) -> TeacherCache:
        """A cache keyed by ``teacher.cache_key()`` (or, lacking one, :func:`describe`)."""
        key_fn = getattr(teacher, "cache_key", None)
        key = key_fn() if callable(key_fn) else settings_key(describe(teacher))
        return cls(root, key)

    def path(self, frame: RGBDFrame, scene: str | None = None) -> Path:
        """Where ``frame``'s features are stored (``scene``: the scene's name, if known)."""
        name = frame.frame_id or frame_fingerprint(frame)
        return self.folder / _safe(scene or "_") / f"{_safe(name)}.npz"

    def load(self, frame: RGBDFrame, scene: str | None = None) -> np.ndarray | None:
        """The cached ``(C, h, w)`` float32 features of ``frame``, or ``None`` when absent/stale."""
        p = self.path(frame, scene)
        if not p.exists():
            return None
        try:
            with np.load(p, allow_pickle=False) as z:
                if str(z["teacher_key"]) != self.teacher_key:
                    return None
                if str(z["fingerprint"]) != frame_fingerprint(frame):
                    return None
                return z["features"].astype(np.float32)
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            return None  # unreadable (e.g. written by another version): recompute

    def store(self, frame: RGBDFrame, features: np.ndarray, scene: str | None = None) -> Path:
        """Write ``features`` ``(C, h, w)`` for ``frame`` (float16, or float32 if out of range)."""
        f = np.asarray(features)
        if f.ndim != 3:
            raise InputError(
                f"TeacherCache: features of frame {frame.frame_id!r} must be (C, h, w), "
                f"got shape {f.shape}"
            )
        half = f.astype(np.float16)
        stored = half if np.array_equal(np.isfinite(half), np.isfinite(f)) else f.astype(np.float32)
        arrays = {
            "features": stored,
            "teacher_key": np.array(self.teacher_key),
            "fingerprint": np.array(frame_fingerprint(frame)),
        }

        def write(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)

        return atomic_write(self.path(frame, scene), write)

    def get(
        self,
        frame: RGBDFrame,
        compute_fn: Callable[[RGBDFrame], np.ndarray],
        scene: str | None = None,
    ) -> np.ndarray:
        """``frame``'s features from the cache, or ``compute_fn(frame)`` (then stored).

        Args:
            frame: the frame.
            compute_fn: the teacher's ``features``; returns ``(C, h, w)``.
            scene: the scene's name (part of the file path; frame ids repeat across scenes).

        Returns:
            ``(C, h, w)`` float32. A value just computed is returned as computed; one read back
            went through float16 (about 3 significant digits).
        """
        cached = self.load(frame, scene)
        if cached is not None:
            self.hits += 1
            return cached
        self.misses += 1
        features = np.asarray(compute_fn(frame), dtype=np.float32)
        self.store(frame, features, scene)
        return features
