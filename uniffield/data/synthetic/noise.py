"""Depth sensor noise model (Kinect-like), applied to clean rendered z-depth.

Steps, in order, all deterministic given the generator:

1. axial Gaussian noise with ``sigma(z) = scale * (SIGMA0 + SIGMA2 * z^2)`` metres;
2. disparity quantisation: depth is snapped to a 1/8 pixel disparity step of a structured-light
   sensor with baseline :data:`BASELINE` and the native focal length :data:`NATIVE_FX` (so the
   step does not depend on the rendered resolution);
3. missing pixels at grazing angles (``|n . v|`` below :data:`GRAZING_COS_HI`, always below
   :data:`GRAZING_COS_LO`), at depth edges, and a few random dropouts.
"""

from __future__ import annotations

import numpy as np

SIGMA0 = 0.001
SIGMA2 = 0.0015
BASELINE = 0.075
NATIVE_FX = 577.0
DISPARITY_STEP = 1.0 / 8.0
GRAZING_COS_LO = 0.1
GRAZING_COS_HI = 0.25
EDGE_REL_JUMP = 0.05
EDGE_DROP_PROB = 0.7
DROPOUT_PROB = 0.005


def depth_edges(
    depth: np.ndarray, rel_jump: float = EDGE_REL_JUMP, dtype: type = np.float32
) -> np.ndarray:
    """``(H, W)`` bool: pixels whose 4-neighbour depth differs by more than ``rel_jump * z``
    (the jumps kept in ``dtype``)."""
    z = depth
    jump = np.zeros(z.shape, dtype=dtype)
    dx = np.abs(np.diff(z, axis=1))
    dy = np.abs(np.diff(z, axis=0))
    jump[:, 1:] = np.maximum(jump[:, 1:], dx)
    jump[:, :-1] = np.maximum(jump[:, :-1], dx)
    jump[1:, :] = np.maximum(jump[1:, :], dy)
    jump[:-1, :] = np.maximum(jump[:-1, :], dy)
    return jump > rel_jump * np.maximum(z, 1e-3)


def apply_depth_noise(
    depth: np.ndarray, cos_view: np.ndarray, rng: np.random.Generator, scale: float = 1.0
) -> np.ndarray:
    """Noisy copy of a clean depth image.

    Args:
        depth: ``(H, W)`` float32 clean z-depth, metres, 0 = no hit.
        cos_view: ``(H, W)`` ``|n . view direction|`` per pixel.
        rng: the generator (seed it per scene and frame for determinism).
        scale: multiplier of the Gaussian sigma.

    Returns:
        ``(H, W)`` float32 noisy depth, 0 where missing.
    """
    valid = depth > 0
    z = depth.astype(np.float64)
    sigma = scale * (SIGMA0 + SIGMA2 * z * z)
    zn = z + rng.standard_normal(z.shape) * sigma
    fb = NATIVE_FX * BASELINE
    disp = fb / np.maximum(zn, 1e-3)
    disp = np.round(disp / DISPARITY_STEP) * DISPARITY_STEP
    zq = fb / np.maximum(disp, DISPARITY_STEP)
    u = rng.random(z.shape)
    p_graze = np.clip((GRAZING_COS_HI - cos_view) / (GRAZING_COS_HI - GRAZING_COS_LO), 0.0, 1.0)
    missing = u < p_graze
    missing |= depth_edges(depth) & (rng.random(z.shape) < EDGE_DROP_PROB)
    missing |= rng.random(z.shape) < DROPOUT_PROB
    out = np.where(valid & ~missing & (zq > 0), zq, 0.0)
    return out.astype(np.float32)
