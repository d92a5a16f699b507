"""Small, validated readers for the files data sets are made of (images, depth PNGs, matrices).

Each raises :class:`uniffield.errors.InputError` naming the file and what is wrong.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uniffield.errors import InputError


def read_rgb(path: str | Path) -> np.ndarray:
    """Read an 8-bit colour image as ``(H, W, 3)`` uint8."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: colour image not found")
    try:
        with Image.open(p) as im:
            arr = np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read colour image ({e})") from None
    return arr


def read_depth_png(path: str | Path, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Read a 16-bit depth PNG and convert it to float32 metres (``value / scale``).

    Args:
        path: the PNG file.
        scale: raw units per metre (1000 for millimetres, 5000 for TUM, 6553.5 for Replica).
        invalid: raw values meaning "no measurement"; they become 0.
    """
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: depth image not found")
    try:
        with Image.open(p) as im:
            raw = np.asarray(im)
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read depth image ({e})") from None
    if raw.ndim != 2:
        raise InputError(f"{p}: depth image must have one channel, got shape {raw.shape}")
    if not np.issubdtype(raw.dtype, np.integer):
        raise InputError(f"{p}: depth PNG must hold integers, got {raw.dtype}")
    depth = raw.astype(np.float32) / np.float32(scale)
    for v in invalid:
        depth[raw == v] = 0.0
    return depth


def read_matrix(path: str | Path, shape: tuple[int, int]) -> np.ndarray:
    """Read a whitespace-separated text matrix of exactly ``shape`` as float64."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: matrix file not found")
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read ({e})") from None
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError as e:
        raise InputError(f"{p}: not a matrix of numbers ({e})") from None
    n = shape[0] * shape[1]
    if values.size != n:
        raise InputError(f"{p}: expected {n} values ({shape[0]}x{shape[1]}), found {values.size}")
    return values.reshape(shape)


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file, read from its header only."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    try:
        with Image.open(p) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise InputError(f"{p}: image not found") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read image ({e})") from None


def first_readable_size(paths: list[Path], what: str) -> tuple[int, int]:
    """The size of the first readable image among ``paths`` (a broken first frame is skipped)."""
    errors = []
    for p in paths[:20]:
        try:
            return image_size(p)
        except InputError as e:
            errors.append(str(e))
    raise InputError(f"no readable {what} image among the first frames: {'; '.join(errors[:3])}")
