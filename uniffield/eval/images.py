"""Image metrics and picture helpers (PSNR, colour maps, colour-mapped depth, PNG writing)."""

from __future__ import annotations

from pathlib import Path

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


def colormap(values: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """``(N,)`` values as ``(N, 3)`` float32 colours in ``[0, 1]`` (viridis).

    Values are scaled linearly from ``lo`` (default: the 2nd percentile) to ``hi`` (default:
    the 98th). Uses matplotlib's viridis when installed, otherwise the anchor colours above.
    """
    v = np.asarray(values, dtype=np.float64).reshape(-1)
    if v.size == 0:
        return np.zeros((0, 3), np.float32)
    finite = v[np.isfinite(v)]
    lo = float(np.percentile(finite, 2)) if lo is None and finite.size else (lo or 0.0)
    hi = float(np.percentile(finite, 98)) if hi is None and finite.size else (hi or 1.0)
    t = np.clip((np.nan_to_num(v, nan=lo) - lo) / max(hi - lo, 1e-12), 0.0, 1.0)
    try:
        from matplotlib import colormaps

        return np.asarray(colormaps["viridis"](t)[:, :3], dtype=np.float32)
    except ImportError:
        return np.stack([np.interp(t, _STOPS, _COLORS[:, c]) for c in range(3)], 1).astype(
            np.float32
        )


def depth_to_rgb(depth: np.ndarray, vmax: float | None = None) -> np.ndarray:
    """Colour-map an ``(H, W)`` depth (0 = none, shown black) to ``(H, W, 3)`` float in [0, 1]."""
    d = np.asarray(depth, dtype=np.float64)
    valid = np.isfinite(d) & (d > 0)
    top = vmax if vmax is not None else (float(np.percentile(d[valid], 99)) if valid.any() else 1.0)
    t = np.clip(d / max(top, 1e-9), 0.0, 1.0)
    rgb = np.stack([np.interp(t, _STOPS, _COLORS[:, c]) for c in range(3)], axis=-1)
    rgb[~valid] = 0.0
    return rgb.astype(np.float32)


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` float image in [0, 1] (or uint8) as PNG, atomically."""
    from PIL import Image

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(img, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return atomic_write(path, lambda t: Image.fromarray(img).save(t, format="PNG"))
