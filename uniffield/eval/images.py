"""Image metrics and picture helpers (PSNR, colour maps, colour-mapped depth, PNG writing, tile
titles and colour bars)."""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.io_utils import atomic_write


def psnr(pred: np.ndarray, target: np.ndarray, data_range: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB of arrays with values in ``[0, data_range]``."""
    from skimage.metrics import peak_signal_noise_ratio

    return float(
        peak_signal_noise_ratio(
            np.asarray(target, dtype=np.float64),
            np.asarray(pred, dtype=np.float64),
            data_range=data_range,
        )
    )


#: Anchor colours of the viridis colour map (perceptually uniform), at evenly spaced stops.
_COLORS = np.array(
    [
        [0.267, 0.005, 0.329],
        [0.283, 0.141, 0.458],
        [0.254, 0.265, 0.530],
        [0.207, 0.372, 0.553],
        [0.164, 0.471, 0.558],
        [0.128, 0.567, 0.551],
        [0.135, 0.659, 0.518],
        [0.267, 0.749, 0.441],
        [0.478, 0.821, 0.318],
        [0.741, 0.873, 0.150],
        [0.993, 0.906, 0.144],
    ]
)
_STOPS = np.linspace(0.0, 1.0, len(_COLORS))


def _anchor_colors(t: np.ndarray) -> np.ndarray:
    """``(..., 3)`` float64 colours of values ``t`` in ``[0, 1]``: the anchor colours above,
    linearly interpolated (the depth colours, and viridis without matplotlib)."""
    return np.stack([np.interp(t, _STOPS, _COLORS[:, c]) for c in range(3)], axis=-1)


def colormap_range(
    values: np.ndarray, lo: float | None = None, hi: float | None = None
) -> tuple[float, float]:
    """The ``(lo, hi)`` that :func:`colormap` maps ``values`` with (its default percentiles, or
    the given bounds as it reads them), for labelling a colour bar."""
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    finite = v[np.isfinite(v)]
    lo = float(np.percentile(finite, 2)) if lo is None and finite.size else (lo or 0.0)
    hi = float(np.percentile(finite, 98)) if hi is None and finite.size else (hi or 1.0)
    return float(lo), float(hi)


def colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``(N,)`` values as ``(N, 3)`` float32 colours in ``[0, 1]`` (viridis).

    Values are scaled linearly from ``lo`` (default: the 2nd percentile) to ``hi`` (default:
    the 98th). Uses matplotlib's viridis when installed, otherwise the anchor colours above.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return np.zeros((0, 3), np.float32)
    lo, hi = colormap_range(v, lo, hi)
    t = np.clip((np.nan_to_num(v, nan=lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    try:
        from matplotlib import colormaps

        return np.asarray(colormaps["viridis"](t)[:, :3], dtype=np.float32)
    except ImportError:
        return _anchor_colors(t).astype(np.float32)


def depth_to_rgb(depth: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """Colour-map an ``(H, W)`` depth (0 = none, shown black) to ``(H, W, 3)`` float in [0, 1]."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    top = vmax if vmax is not None else (float(np.percentile(d[valid], 99)) if valid.any() else 1.0)
    t = np.clip(d / max(top, 1e-9), 0.0, 1.0)
    rgb = _anchor_colors(t)
    rgb[~valid] = 0.0
    return rgb.astype(np.float32)


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` float image in [0, 1] (or uint8) as PNG, atomically."""
    from PIL import Image

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return atomic_write(path, lambda t: Image.fromarray(img).save(t, format="PNG"))


# ---------------------------------------------------------------------------- labels, colour bars
def depth_colors(t: np.ndarray) -> np.ndarray:
    """``(N,)`` values in ``[0, 1]`` as the ``(N, 3)`` colours :func:`depth_to_rgb` gives the
    depths ``t * vmax`` (the anchor colours, linearly interpolated)."""
    t = np.clip(np.asarray(t, dtype=np.float64).reshape(-1), 0.0, 1.0)
    return _anchor_colors(t).astype(np.float32)


def label_size(tile_height: int) -> int:
    """The font size (pixels) of the labels of a tile ``tile_height`` pixels high: 12 up to
    120-pixel tiles, growing with bigger ones, at most 24."""
    return int(np.clip(round(tile_height / 10), 12, 24))


@functools.cache
def _font(size: int) -> Any:
    """Pillow's default font at ``size`` pixels (scalable, offline), else its bitmap font."""
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)  # Pillow >= 10.1 with FreeType
    except (TypeError, ValueError, OSError, ImportError):
        return ImageFont.load_default()


def _fitting_font(text: str, width: int, size: int) -> Any:
    """The biggest font of at most ``size`` pixels (at least 6) in which ``text`` fits ``width``."""
    font = _font(size)
    while size > 6 and font.getlength(text) > width - 2:
        size -= 1
        font = _font(size)
    return font


def _line_height(size: int) -> int:
    font = _font(size)
    try:
        ascent, descent = font.getmetrics()
    except AttributeError:  # the bitmap font
        return size + 2
    return int(ascent + descent + 1)


def _blank(height: int, width: int, shade: float) -> np.ndarray:
    return np.full((height, width, 3), shade, np.float32)


def _draw(
    image: np.ndarray, text: str, font: Any, xy: tuple[float, float], anchor: str, fill: float
) -> np.ndarray:
    from PIL import Image, ImageDraw

    img = Image.fromarray((np.clip(image, 0, 1) * 255 + 0.5).astype(np.uint8))
    shade = int(round(fill * 255))
    try:
        ImageDraw.Draw(img).text(xy, text, fill=(shade,) * 3, font=font, anchor=anchor)
    except (ValueError, TypeError):  # the bitmap font takes no anchor
        ImageDraw.Draw(img).text((2, 1), text, fill=(shade,) * 3, font=font)
    return np.asarray(img, np.float32) / 255.0


def title_strip(text: str, width: int, size: int = 12) -> np.ndarray:
    """A white ``(h, width, 3)`` float strip with ``text`` centred in black, to put above a tile
    (``h``: one line of a ``size``-pixel font; the font shrinks until the text fits ``width``)."""
    h = _line_height(size) + 1
    font = _fitting_font(text, width, size)
    return _draw(_blank(h, width, 1.0), text, font, (width / 2, h / 2), "mm", 0.0)


def _number(v: float) -> str:
    return "0" if v == 0 else f"{v:.3g}"


def colorbar(
    width: int,
    lo: float,
    hi: float,
    *,
    unit: str = "",
    colors: Any = None,
    size: int = 11,
) -> np.ndarray:
    """A white ``(h, width, 3)`` float strip to put below a colour-mapped tile: a gradient bar
    across the whole width (its first column the colour of ``lo``, its last that of ``hi``) and,
    under it, ``lo`` at the left and ``hi`` at the right (with ``unit``) in black.

    Args:
        colors: ``t (N,) in [0, 1] -> (N, 3)`` colours of the tile's colour mapping; default
            :func:`colormap` from 0 to 1 (use :func:`depth_colors` for :func:`depth_to_rgb`).
    """
    cmap = colors if colors is not None else (lambda t: colormap(t, 0.0, 1.0))
    bar_h = max(4, size // 2)
    line = _line_height(size)
    out = _blank(bar_h + 1 + line, width, 1.0)
    t = np.linspace(0.0, 1.0, width) if width > 1 else np.zeros(1)
    out[:bar_h] = np.asarray(cmap(t), np.float32).reshape(1, width, 3)
    suffix = f" {unit}" if unit else ""
    left, right = _number(lo) + suffix, _number(hi) + suffix
    font = _fitting_font(f"{left}  {right}", width, size)
    y = bar_h + 1 + line / 2
    out = _draw(out, left, font, (1, y), "lm", 0.0)
    return _draw(out, right, font, (width - 1, y), "rm", 0.0)


def text_tile(text: str, height: int, width: int, size: int = 12) -> np.ndarray:
    """A dark-grey ``(height, width, 3)`` float tile with ``text`` centred in light grey (a tile
    with nothing to show, e.g. "no ground truth")."""
    font = _fitting_font(text, width, size)
    return _draw(_blank(height, width, 0.15), text, font, (width / 2, height / 2), "mm", 0.85)
