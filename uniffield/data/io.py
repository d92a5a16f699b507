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


def read_depth_npy(path: str | Path, scale: float) -> np.ndarray:
    """Read a ``.npy`` depth map: float arrays are metres, integer arrays raw units / ``scale``.

    Non-finite and negative values become 0 (no measurement). Never unpickles.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: depth array not found")
    try:
        arr = np.load(p, allow_pickle=False)
    except (OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read depth array ({e})") from None
    if arr.ndim != 2:
        raise InputError(f"{p}: depth array must be HxW, got shape {arr.shape}")
    if np.issubdtype(arr.dtype, np.floating):
        depth = arr.astype(np.float32)
    elif np.issubdtype(arr.dtype, np.integer):
        depth = arr.astype(np.float32) / np.float32(scale)
    else:
        raise InputError(f"{p}: depth array must hold numbers, got {arr.dtype}")
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def read_depth(path: str | Path, scale: float, invalid: tuple[int, ...] = (0,)) -> np.ndarray:
    """Depth in metres from a 16-bit PNG (:func:`read_depth_png`) or a ``.npy`` array."""
    if Path(path).suffix.lower() == ".npy":
        return read_depth_npy(path, scale)
    return read_depth_png(path, scale, invalid)


def image_size(path: str | Path) -> tuple[int, int]:
    """``(width, height)`` of an image file (or ``.npy`` array), read from its header only."""
    from PIL import Image, UnidentifiedImageError

    p = Path(path)
    if p.suffix.lower() == ".npy":
        try:
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
        except FileNotFoundError:
            raise InputError(f"{p}: depth array not found") from None
        except (OSError, ValueError) as e:
            raise InputError(f"{p}: cannot read depth array ({e})") from None
        if arr.ndim != 2:
            raise InputError(f"{p}: depth array must be HxW, got shape {arr.shape}")
        return int(arr.shape[1]), int(arr.shape[0])
    try:
        with Image.open(p) as im:
            return int(im.width), int(im.height)
    except FileNotFoundError:
        raise InputError(f"{p}: image not found") from None
    except (UnidentifiedImageError, OSError, ValueError) as e:
        raise InputError(f"{p}: cannot read image ({e})") from None
