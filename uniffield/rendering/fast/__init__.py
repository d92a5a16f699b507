"""Fast rendering of a learned field for a whole camera image: surface-guided sampling.

The reference :meth:`~uniffield.rendering.volsdf.VolSDFRenderer.render` evaluates every head
(colour, the 384-d semantic feature, TSDF, log-variances) at ``n_stratified + n_surface`` samples
per ray. Here a ray costs one cheap march and a handful of heavy evaluations.

1. **Cheap pass.** A *decoded-TSDF cache* ``(X, Y, Z)`` (the TSDF head at the voxel centres,
   :func:`decode_tsdf_volume`, computed once per refined ``V_psi``) is trilinearly sampled along
   each ray, clipped to the box of the voxel centres and to ``[near, far]``, in steps of
   ``step`` voxels (half a voxel), in blocks of steps: a ray stops marching after its first zero
   crossing. The *surface* of a ray is that crossing (linearly interpolated,
   :func:`~uniffield.rendering.volsdf.surface_from_sdf`), or a "dip" before it (a local minimum
   below ``dip_level``, 2 betas: a surface the field approaches without crossing zero, e.g. a
   wall on the last voxel of the grid: half the rays of the shipped checkpoint's scenes end on
   one, with nearly all of their density), or, on rays with neither, the lowest cached TSDF if
   it is below the window's front level (7 betas: VolSDF's halo around silhouettes). Rays with
   no surface have only free space (below).
2. **Heavy pass.** Every head runs at only ``n_samples`` samples of a window around the surface:
   from where the cached TSDF last rises above ``min(window[0] * beta / truncation, 0.9)``
   before it (about ``window[0]`` betas, or the truncation band when beta is large; between
   ``1x`` and ``4x`` that distance at slope 1) to ``window[1] * beta / g`` behind it (``g`` the
   cached TSDF's slope along the ray at the crossing, clamped into ``[0.25, 1]``), denser near
   the surface (:data:`WINDOW_POWER`). The window is never narrower than
   :data:`MIN_WINDOW_VOXELS` voxels (front, back): the cached TSDF's crossing can be a fraction
   of a voxel off the decoded one, which matters when beta is small against the voxel (at 8 cm,
   a checkpoint with a quarter of the shipped beta rendered 1.35 dB below the full renderer
   with a (7, 6)-beta window and within 0.5 dB with a one-voxel one, ``bench/field.py``).
3. **Compositing** with VolSDF weights (:func:`~uniffield.rendering.volsdf.composite`): each
   interval between two window samples gets the exact optical depth of the Laplace-CDF density
   along a linear SDF (:func:`segment_optical_depth`: a few samples integrate a plane exactly),
   its weight shared by its two samples' values (trapezoid). The interval after the last sample
   runs to ``far``: behind a crossing at that sample's density, as in the reference (whatever
   the ray has left is absorbed there, its depth at the mean of that constant density's mass);
   behind a dip with the cheap pass's optical depth (the ray goes on through free space).
4. **Free space** (``n_free > 0``, the default 2): the density floor of VolSDF in free space,
   ``exp(-truncation / beta) / (2 beta)`` per metre, is not negligible when beta is not small
   against the truncation (the shipped checkpoint: beta 0.09 m, truncation 0.24 m, 0.39 / m,
   about a quarter of the weights before the window). The optical depth of ``[near, t_a]``
   comes from the cheap pass (the same exact integral over the march steps, ``tsdf = +1``
   outside the grid), its values from ``n_free`` heavy samples at the mass medians of
   ``n_free`` segments of equal mass, its depth moments from the march steps. With
   ``n_free = 0`` the ray starts at the window with full transmittance and rays without a
   surface are background (``rgb``, ``depth``, ``opacity`` 0): right when beta is small.

Two decoding modes: ``"per_sample"`` decodes every head at every heavy sample and composites the
outputs (the reference's order); ``"composite_then_decode"`` runs only the TSDF head at the
window samples (for the weights), composites the unified feature ``z`` (prior channels included)
with the weights, and decodes the heads once per pixel (``decode(sum w z / sum w) * sum w``,
colour and feature over a black background as in the reference; log-variances likewise); the
``n_free`` free-space samples, metres apart, are decoded one by one in both modes. Much cheaper
for the 384-d feature head; an approximation where the heads are far from linear over the
window.

The field comes as a :class:`SplitField` (trilinear features, decoders, the cache), e.g.
:meth:`SplitField.from_model` for a :class:`~uniffield.model.UniFFieldModel`::

    field = SplitField.from_model(model, v_psi, grid)  # the cache: once per V_psi
    maps = render_surface_guided(field, camera, renderer=model.renderer)

One module per stage, each importing only the ones before it (none imports this package, which
re-exports their public names): :mod:`~uniffield.rendering.fast.field` (:class:`SplitField`, the
decoded-TSDF cache), :mod:`~uniffield.rendering.fast.optical_depth` (the closed-form Laplace-CDF
maths), :mod:`~uniffield.rendering.fast.march` (the cheap pass's march),
:mod:`~uniffield.rendering.fast.window` (the surface and the sample window) and
:mod:`~uniffield.rendering.fast.render` (the heavy pass, compositing and the entry points).
"""

from uniffield.rendering.fast.field import DecodeFn as DecodeFn
from uniffield.rendering.fast.field import DecodeTsdfFn as DecodeTsdfFn
from uniffield.rendering.fast.field import FeaturesFn as FeaturesFn
from uniffield.rendering.fast.field import (
    SplitField,
    decode_tsdf_volume,
    tsdf_volume,
)
from uniffield.rendering.fast.optical_depth import segment_optical_depth
from uniffield.rendering.fast.render import (
    MODES,
    render_rays_surface_guided,
    render_surface_guided,
)
from uniffield.rendering.fast.window import MAX_FRONT_LEVEL as MAX_FRONT_LEVEL
from uniffield.rendering.fast.window import MIN_WINDOW_VOXELS as MIN_WINDOW_VOXELS
from uniffield.rendering.fast.window import SLOPE_RANGE as SLOPE_RANGE
from uniffield.rendering.fast.window import WINDOW_POWER as WINDOW_POWER

__all__ = [
    "MODES",
    "SplitField",
    "decode_tsdf_volume",
    "render_rays_surface_guided",
    "render_surface_guided",
    "segment_optical_depth",
    "tsdf_volume",
]
