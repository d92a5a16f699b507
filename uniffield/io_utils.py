"""Atomic file writing: a temporary file in the same folder, fsync, then ``os.replace``.

A write killed half-way leaves the previous file intact.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any


def cache_root() -> Path:
    """Where generated data is cached: ``$UNIFFIELD_CACHE`` or ``~/.cache/uniffield``."""
    env = os.environ.get("UNIFFIELD_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "uniffield"


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)``, then move the temporary file onto ``path``.

    ``write`` receives a path in the same folder with the same suffix (libraries that pick the
    format by suffix keep working).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.stem}.", suffix=f".tmp{p.suffix}", dir=p.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    try:
        write(tmp_path)
        os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp's 0600 is for the temporary file only
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, p)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return p


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda t: t.write_text(text))


def _jsonable(v: Any) -> Any:
    if hasattr(v, "item"):  # numpy / torch scalars
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None if math.isnan(v) else ("inf" if v > 0 else "-inf")
    return v


def write_metrics(path: str | Path, metrics: dict[str, Any]) -> Path:
    """Write a flat ``metrics.json`` (sorted keys; non-finite floats as null / "inf")."""
    flat = {str(k): _jsonable(v) for k, v in sorted(metrics.items())}
    for k, v in flat.items():
        if isinstance(v, dict | list):
            raise ValueError(f"metrics must be flat; {k!r} holds a {type(v).__name__}")
    return atomic_write_text(path, json.dumps(flat, indent=2) + "\n")
