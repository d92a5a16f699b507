"""Held-out view evaluation: real frames kept out of the fusion, rendered and compared.

On real scans there is no ground-truth geometry or novel view, but every frame is a real view:
``uniffield fuse eval.holdout_every=k`` integrates all frames of the stream but every ``k``-th
(stream positions ``k-1, 2k-1, ...``) and renders the others' cameras (see ``docs/metrics.md``,
"Held-out views"). This module holds what that needs that is not rendering: the split, the
target view of a real frame at an image scale (:func:`target_view`), the masked image metrics
(:func:`masked_psnr`, :func:`masked_ssim`, :func:`spearman`) and :class:`HeldoutScores`, which
scores each view's renders against the real frame and summarises them into the ``heldout/*``
metrics.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from uniffield.errors import ConfigError
from uniffield.types import Camera, RGBDFrame

#: Pooled Spearman correlations use at most about this many pixels (an even stride through the
#: pooled pixels of all held-out frames), so that the ranking stays cheap on long streams.
MAX_SPEARMAN_PIXELS = 2_000_000


# ----------------------------------------------------------------------------- the split
def _check_every(value: Any, key: str, meaning: str) -> int:
    """A frame period ``key``: ``None`` / 0 (off) or an integer ``>= 2``; ``meaning`` says
    what it does in the error."""
    if value is None:
        return 0
    if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value == 1:
        raise ConfigError(f"{key} must be 0 (off) or an integer >= 2 ({meaning}), got {value!r}")
    return int(value)


def check_holdout_every(value: Any) -> int:
    """``eval.holdout_every``: 0 (no held-out frame) or an integer ``k >= 2``."""
    meaning = "every k-th frame of the stream is held out; 1 would hold out all of them"
    return _check_every(value, "eval.holdout_every", meaning)


def check_reference_every(value: Any) -> int:
    """``eval.reference_every``: 0 (off) or an integer ``r >= 2``."""
    meaning = "only every r-th frame of the stream is integrated, the others are held out"
    return _check_every(value, "eval.reference_every", meaning)


def holdout_positions(n: int, every: int, reference_every: int = 0) -> tuple[list[int], list[int]]:
    """Stream positions ``0..n-1`` split into ``(integrated, held_out)``: with ``every = k > 0``
    positions ``k-1, 2k-1, ...`` are held out (the first frame is always integrated, and every
    held-out frame has ``k-1`` integrated ones before it); ``every = 0`` holds out none. With
    ``reference_every = r > 0`` instead, only positions ``0, r, 2r, ...`` are integrated (sparse
    reference views) and all the others are held out."""
    every = check_holdout_every(every)
    ref = check_reference_every(reference_every)
    if every and ref:
        raise ConfigError(
            "eval.holdout_every and eval.reference_every are two ways to choose the held-out "
            f"frames; set one of them (got {every} and {ref})"
        )
    if ref:
        return [p for p in range(n) if p % ref == 0], [p for p in range(n) if p % ref]
    if every == 0:
        return list(range(n)), []
    held = [p for p in range(n) if (p + 1) % every == 0]
    kept = [p for p in range(n) if (p + 1) % every != 0]
    return kept, held


def check_image_scale(value: Any) -> float:
    """``eval.image_scale``: a number in ``(0, 1]``."""
    try:
        s = float(value)
    except (TypeError, ValueError):
        s = float("nan")
    if not 0.0 < s <= 1.0:
        raise ConfigError(f"eval.image_scale must be a number in (0, 1], got {value!r}")
    return s


# ----------------------------------------------------------------------------- target views
def _box_resize(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``(H, W)`` float32 ``img`` area-resampled (Pillow's box filter) to ``size = (w, h)``."""
    from PIL import Image

    return np.asarray(Image.fromarray(img.astype(np.float32), mode="F").resize(size, Image.BOX))


def downsample_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 (or float in ``[0, 1]``) image as float32 in ``[0, 1]`` at
    ``size = (w, h)``, area-averaged (unchanged when the size is its own)."""
    img = np.asarray(rgb)
    img = img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
    if (img.shape[1], img.shape[0]) == tuple(size):
        return img
    return np.stack([_box_resize(img[..., c], size) for c in range(3)], axis=-1).clip(0.0, 1.0)


def downsample_depth(
    depth: np.ndarray, size: tuple[int, int], min_valid: float = 0.5
) -> np.ndarray:
    """An ``(H, W)`` depth (0 or non-finite: none) at ``size = (w, h)``: the area mean of the
    valid depths under each new pixel, where they cover at least ``min_valid`` of its area (0
    elsewhere). Unchanged (invalid values as 0) when the size is its own."""
    d = np.asarray(depth, dtype=np.float32)
    ok = np.isfinite(d) & (d > 0)
    d = np.where(ok, d, 0.0).astype(np.float32)
    if (d.shape[1], d.shape[0]) == tuple(size):
        return d
    frac = _box_resize(ok.astype(np.float32), size)
    mean = _box_resize(d, size) / np.maximum(frac, 1e-12)
    return np.where(frac >= min_valid, mean, 0.0).astype(np.float32)


@dataclass
class TargetView:
    """A held-out frame as a target: its camera at the evaluation scale, its real colour
    ``(h, w, 3)`` float32 in ``[0, 1]`` and its real depth ``(h, w)`` metres (0: none)."""

    camera: Camera
    rgb: np.ndarray
    depth: np.ndarray
    frame_id: str

    @property
    def valid(self) -> np.ndarray:
        """``(h, w)``: pixels with a real depth measurement."""
        return self.depth > 0


def target_view(frame: RGBDFrame, scale: float = 1.0) -> TargetView:
    """The target view of a real frame at ``scale``: the depth camera's pixel grid (where the
    real depth lives) scaled to ``round(W * scale) x round(H * scale)`` (intrinsics scaled per
    axis, pixel centres at integers: :meth:`Camera.scaled`), the colour area-resampled onto it
    (from its own size when it differs from the depth's), the depth area-averaged over its valid
    pixels (:func:`downsample_depth`)."""
    s = check_image_scale(scale)
    cam = frame.camera
    w, h = max(1, round(cam.width * s)), max(1, round(cam.height * s))
    target = cam if (w, h) == (cam.width, cam.height) else cam.scaled(w, h)
    return TargetView(
        target,
        downsample_rgb(frame.rgb, (w, h)),
        downsample_depth(frame.depth, (w, h)),
        str(frame.frame_id),
    )


# ----------------------------------------------------------------------------- image metrics
def masked_psnr(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """PSNR in dB (data range 1) over the pixels of ``mask`` ``(H, W)`` (all when ``None``) of
    ``(H, W, C)`` images: ``10 log10(1 / MSE)``, the MSE over those pixels and all channels;
    ``inf`` for identical pixels, ``nan`` for an empty mask."""
    p, t = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if mask is not None:
        m = np.asarray(mask, bool)
        p, t = p[m], t[m]
    if p.size == 0:
        return float("nan")
    mse = float(np.mean((p - t) ** 2))
    return float("inf") if mse == 0.0 else float(10.0 * np.log10(1.0 / mse))


#: SSIM's Gaussian window (Wang et al. 2004, scikit-image's ``gaussian_weights=True``): its sigma
#: in pixels and the half-width scikit-image gives it (``int(3.5 sigma + 0.5)``, an 11x11 window).
SSIM_SIGMA = 1.5
SSIM_PAD = int(3.5 * SSIM_SIGMA + 0.5)


def masked_ssim(pred: np.ndarray, target: np.ndarray, mask: np.ndarray | None = None) -> float:
    """SSIM of ``(H, W, 3)`` images in ``[0, 1]`` over the pixels of ``mask``: scikit-image's
    ``structural_similarity`` with the settings of Wang et al. (``data_range=1``,
    ``gaussian_weights=True``, ``sigma=1.5``, ``use_sample_covariance=False``,
    ``channel_axis=-1``). Both images are set to 0 outside the mask, the SSIM map is computed,
    and its mean over the channels and over the masked pixels at least ``SSIM_PAD`` (5) pixels
    from the image border is returned: without a mask, exactly scikit-image's own mean (which
    crops that border). ``nan`` for an empty mask or an image narrower than the 11-pixel
    window."""
    from skimage.metrics import structural_similarity

    p = np.asarray(pred, np.float64)
    t = np.asarray(target, np.float64)
    m = np.ones(p.shape[:2], bool) if mask is None else np.asarray(mask, bool)
    pad = SSIM_PAD
    if min(p.shape[:2]) < 2 * pad + 1:
        return float("nan")
    inner = np.zeros_like(m)
    inner[pad:-pad, pad:-pad] = True
    if not (m & inner).any():
        return float("nan")
    p = np.where(m[..., None], p, 0.0)
    t = np.where(m[..., None], t, 0.0)
    _, smap = structural_similarity(
        t,
        p,
        data_range=1.0,
        channel_axis=-1,
        full=True,
        gaussian_weights=True,
        sigma=SSIM_SIGMA,
        use_sample_covariance=False,
    )
    return float(smap.mean(axis=-1)[m & inner].mean())


def spearman(u: np.ndarray, err: np.ndarray, min_pixels: int = 10) -> float | None:
    """Spearman rank correlation (``scipy.stats.spearmanr``) of ``u`` with ``err`` (1-d), or
    ``None`` with fewer than ``min_pixels`` values or a constant one."""
    from scipy.stats import spearmanr

    u, err = np.asarray(u, np.float64).ravel(), np.asarray(err, np.float64).ravel()
    ok = np.isfinite(u) & np.isfinite(err)
    u, err = u[ok], err[ok]
    if u.size < min_pixels or np.ptp(u) == 0 or np.ptp(err) == 0:
        return None
    return float(spearmanr(u, err).statistic)


# ----------------------------------------------------------------------------- scoring
@dataclass
class Render:
    """One method's render of a target view: ``rgb`` ``(h, w, 3)`` in ``[0, 1]``, ``depth``
    ``(h, w)`` z-depth metres, ``hit`` ``(h, w)`` bool (the render has a surface there), and
    optionally its uncertainties ``u_rgb``, ``u_tsdf`` ``(h, w)`` (rendered log-variances),
    ``surface_depth`` ``(h, w)`` (the surface the renderer found, 0 where none),
    ``expected_depth`` ``(h, w)`` (the composited expected depth, where ``depth`` is the
    surface's: scored as ``heldout/expected_depth_l1``) and the propagated
    ``u_rgb_total``, ``u_depth`` ``(h, w)`` (:mod:`uniffield.uncertainty.propagation`) and, where
    ``rgb`` is the stored frames' colour (:mod:`uniffield.rendering.views`), ``rgb_field``."""

    rgb: np.ndarray
    depth: np.ndarray
    hit: np.ndarray
    u_rgb: np.ndarray | None = None
    u_tsdf: np.ndarray | None = None
    surface_depth: np.ndarray | None = None
    u_rgb_total: np.ndarray | None = None
    u_depth: np.ndarray | None = None
    #: the colour head's own colour where ``rgb`` came from the stored frames (view colour)
    rgb_field: np.ndarray | None = None
    #: the log spread of the stored frames' colours (``FeatureField.render``'s ``u_rgb_views``)
    u_rgb_views: np.ndarray | None = None
    #: the colour head's own ``u_rgb`` where ``u_rgb`` is that of the stored frames' colour
    u_rgb_field: np.ndarray | None = None
    #: the volume-rendered expected depth where ``depth`` is the surface's
    expected_depth: np.ndarray | None = None
    #: the TSDF head's own ``u_tsdf`` where ``u_tsdf`` is the stored frames' TSDF spread
    u_tsdf_field: np.ndarray | None = None


def _nanmean(values: Sequence[float]) -> float:
    v = np.asarray([x for x in values if not np.isnan(x)], np.float64)
    return float(v.mean()) if v.size else float("nan")


@dataclass
class HeldoutScores:
    """Scores held-out views one at a time (:meth:`add`) and summarises them
    (:meth:`metrics`).

    ``methods`` are the names of the renders :meth:`add` gets, the first the one the plain
    ``heldout/*`` keys are of (the learned field in a learned run, the classical mesh in a
    classical one); every other method ``m`` gets ``heldout/{m}_*`` keys. Image metrics of all
    methods are computed on the same pixels: a valid real depth and a surface in every method's
    render. Uncertainties (the first method's ``u_rgb``, ``u_rgb_total`` and ``u_rgb_views``
    against its colour error, ``u_rgb_field`` against its colour head's error, ``u_tsdf`` and
    ``u_depth`` against its depth error) are ranked against that method's errors over the
    pixels with a valid real depth and a surface in its own render.
    """

    methods: Sequence[str]
    rows: list[dict[str, Any]] = field(default_factory=list)
    _valid: int = 0
    _covered: dict[str, int] = field(default_factory=dict)
    _pooled: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def key(self, method: str, name: str) -> str:
        return f"heldout/{name}" if method == self.methods[0] else f"heldout/{method}_{name}"

    def add(self, view: TargetView, renders: Mapping[str, Render]) -> dict[str, Any]:
        """Score one view's renders (one per method); return its row of per-frame scores."""
        valid = view.valid
        common = valid.copy()
        for m in self.methods:
            common &= renders[m].hit
        row: dict[str, Any] = {
            "frame": view.frame_id,
            "valid_pixels": int(valid.sum()),
            "common_pixels": int(common.sum()),
        }
        self._valid += int(valid.sum())
        for m in self.methods:
            r = renders[m]
            covered = int((valid & r.hit).sum())
            self._covered[m] = self._covered.get(m, 0) + covered
            row[self.key(m, "coverage")] = covered / max(int(valid.sum()), 1)
            rgb = np.clip(np.asarray(r.rgb, np.float32), 0.0, 1.0)
            row[self.key(m, "psnr")] = masked_psnr(rgb, view.rgb, common)
            row[self.key(m, "ssim")] = masked_ssim(rgb, view.rgb, common)
            for name, depth in (("depth_l1", r.depth), ("expected_depth_l1", r.expected_depth)):
                if depth is not None:
                    err = np.abs(depth - view.depth)[common]
                    row[self.key(m, name)] = float(err.mean()) if err.size else np.nan
        first = renders[self.methods[0]]
        own = valid & first.hit
        rgb_err = np.abs(np.clip(first.rgb, 0.0, 1.0) - view.rgb).mean(-1)
        head = first.rgb if first.rgb_field is None else first.rgb_field
        head_err = np.abs(np.clip(head, 0.0, 1.0) - view.rgb).mean(-1)
        d_err = np.abs(first.depth - view.depth)
        ranked = (
            ("u_rgb", first.u_rgb, rgb_err),
            ("u_tsdf", first.u_tsdf, d_err),
            ("u_rgb_total", first.u_rgb_total, rgb_err),
            ("u_depth", first.u_depth, d_err),
            ("u_rgb_views", first.u_rgb_views, rgb_err),
            ("u_rgb_field", first.u_rgb_field, head_err),
            ("u_tsdf_field", first.u_tsdf_field, d_err),
        )
        for name, u, err in ranked:
            if u is None:
                continue
            pair = np.stack([np.asarray(u, np.float64)[own], err[own].astype(np.float64)])
            self._pooled.setdefault(name, []).append(pair)
            rho = spearman(pair[0], pair[1])
            row[f"heldout/spearman_{name}"] = np.nan if rho is None else rho
        self.rows.append(row)
        return row

    def metrics(self) -> dict[str, Any]:
        """The summary: per method the mean over frames of the per-frame PSNR, SSIM and depth L1
        (frames without common pixels left out), the coverage pooled over frames (covered valid
        pixels / valid pixels); the pooled Spearman correlations over all held-out frames' pixels
        and their per-frame medians; ``heldout/frames``."""
        out: dict[str, Any] = {"heldout/frames": len(self.rows)}
        if not self.rows:
            return out
        for m in self.methods:
            for name in ("psnr", "ssim", "depth_l1", "expected_depth_l1"):
                k = self.key(m, name)
                if k in self.rows[0]:
                    out[k] = _nanmean([r[k] for r in self.rows])
            out[self.key(m, "coverage")] = self._covered.get(m, 0) / max(self._valid, 1)
        out["heldout/common_pixels"] = int(sum(r["common_pixels"] for r in self.rows))
        for name, parts in self._pooled.items():
            both = np.concatenate(parts, axis=1)
            step = max(1, -(-both.shape[1] // MAX_SPEARMAN_PIXELS))
            rho = spearman(both[0, ::step], both[1, ::step])
            if rho is not None:
                out[f"heldout/spearman_{name}"] = rho
            per = [r[f"heldout/spearman_{name}"] for r in self.rows]
            per = [x for x in per if not np.isnan(x)]
            if per:
                out[f"heldout/spearman_{name}_frame_median"] = float(np.median(per))
        return out
