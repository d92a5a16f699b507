"""Optical depth of VolSDF's Laplace-CDF density along piecewise-linear SDFs, in closed form.

The maths of :mod:`uniffield.rendering.fast`: the exact optical depth of a segment along which
the SDF is linear (:func:`segment_optical_depth`, for the window's intervals), the optical depth
curve of the cheap pass's march (for the free space and the tails behind dips) and the masses
and depth moments under it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uniffield.rendering.volsdf import laplace_cdf_density

__all__ = ["segment_optical_depth"]


def _laplace_cdf_integral(x: Tensor, beta: Tensor | float) -> Tensor:
    """``G(x) = integral of Psi_beta from -inf to x``: ``beta/2 exp(x/beta)`` for ``x <= 0``,
    ``x + beta/2 exp(-x/beta)`` above; one exponential, ``exp(-|x| / beta)``, serves both
    branches (the same values, bit for bit, as evaluating each branch)."""
    return x.clamp(min=0.0) + 0.5 * beta * torch.exp(-x.abs() / beta)


def _laplace_cdf(x: Tensor, beta: Tensor | float) -> Tensor:
    """:func:`~uniffield.rendering.volsdf.laplace_cdf`'s values (bit for bit) with one
    exponential, for the renderer's no-gradient maths (its derivative at 0 is not the one
    ``laplace_cdf`` documents)."""
    half = 0.5 * torch.exp(-x.abs() / beta)
    return torch.where(x <= 0, half, 1.0 - half)


def segment_optical_depth(
    sdf0: Tensor, sdf1: Tensor, length: Tensor, beta: Tensor | float
) -> Tensor:
    """Exact optical depth of VolSDF's density over segments along which the SDF is linear.

    ``tau = integral over the segment of Psi_beta(-sdf(t)) / beta dt`` with ``sdf`` going
    linearly from ``sdf0`` to ``sdf1``: ``length / beta * (G(-sdf1) - G(-sdf0)) / (sdf0 -
    sdf1)``, ``G`` the integral of the Laplace CDF (the midpoint density times the length when
    the ends are within ``1e-3 beta`` of each other).

    Args:
        sdf0: ``(...)`` SDF at the segment starts, metres.
        sdf1: ``(...)`` SDF at the ends, metres.
        length: ``(...)`` segment lengths, metres (>= 0).
        beta: the Laplace scale, metres.

    Returns:
        ``(...)`` non-negative optical depths.
    """
    x0, x1 = -sdf0, -sdf1
    g0, g1 = _laplace_cdf_integral(x0, beta), _laplace_cdf_integral(x1, beta)
    return _segments_from_integrals(x0, x1, g0, g1, length, beta)


def _chain_optical_depth(sdf: Tensor, length: Tensor, beta: Tensor | float) -> Tensor:
    """``segment_optical_depth(sdf[:, :-1], sdf[:, 1:], length, beta)`` (the same values, bit for
    bit) for the consecutive segments of ``(R, N)`` knots: ``G`` once per knot, not twice."""
    x = -sdf
    g = _laplace_cdf_integral(x, beta)
    return _segments_from_integrals(x[:, :-1], x[:, 1:], g[:, :-1], g[:, 1:], length, beta)


def _segments_from_integrals(
    x0: Tensor, x1: Tensor, g0: Tensor, g1: Tensor, length: Tensor, beta: Tensor | float
) -> Tensor:
    """:func:`segment_optical_depth` from ``x = -sdf`` at the ends and ``G`` there."""
    dx = x1 - x0
    small = dx.abs() < 1e-3 * beta
    safe = torch.where(small, torch.ones_like(dx), dx)
    mean_psi = (g1 - g0) / safe
    mean_psi = torch.where(small, _laplace_cdf(0.5 * (x0 + x1), beta), mean_psi)
    return (length * mean_psi.clamp(min=0.0) / beta).clamp(min=0.0)


def _optical_depth_curve(
    t: Tensor,
    c: Tensor,
    lo: Tensor,
    hi: Tensor,
    t_in: Tensor,
    t_out: Tensor,
    beta: float,
    truncation: float,
) -> tuple[Tensor, Tensor]:
    """The optical depth from ``lo`` along each ray, from the cheap pass, as ``(R, N + 2)`` knots
    ``(t, tau)`` of a piecewise-linear non-decreasing function: ``tsdf = +1`` before ``t_in``
    and after ``t_out``, the cached TSDF (linear between march samples) in between."""
    s = c * truncation
    tau = _chain_optical_depth(s, t[:, 1:] - t[:, :-1], beta)
    free = float(laplace_cdf_density(torch.tensor(truncation), beta))
    c_in = free * (t_in - lo).clamp(min=0.0)
    cum = c_in[:, None] + torch.cat([torch.zeros_like(t[:, :1]), torch.cumsum(tau, dim=1)], 1)
    c_hi = cum[:, -1] + free * (hi - t_out).clamp(min=0.0)
    knots_t = torch.cat([lo[:, None], t, hi[:, None]], dim=1)
    knots_c = torch.cat([torch.zeros_like(lo[:, None]), cum, c_hi[:, None]], dim=1)
    return knots_t, knots_c


def _exponential_centroid(sigma: Tensor, length: Tensor) -> Tensor:
    """Mean offset of the mass of a constant density ``sigma`` over ``[0, length]``:
    ``1 / sigma - length / (exp(sigma length) - 1)`` (``length / 2`` as ``sigma -> 0``)."""
    x = sigma * length
    small = x < 1e-3
    xs = torch.where(small, torch.ones_like(x), x)
    frac = torch.where(small, 0.5 - x / 12.0, 1.0 / xs - 1.0 / torch.expm1(xs.clamp(max=80.0)))
    return length * frac


def _curve_masses(kt: Tensor, kc: Tensor, t0: Tensor, t1: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The mass of the cheap pass's optical depth curve between ``t0`` and ``t1`` ``(R,)``
    (entered with full transmittance), per knot interval.

    Returns:
        ``(R, K - 1)`` masses and where each sits (the mean of its interval's mass), and the
        optical depth ``(R,)`` from ``t0`` to ``t1``.
    """
    c0 = _interp_rows(t0[:, None], kt, kc)
    c1 = _interp_rows(t1[:, None], kt, kc)
    tk = torch.minimum(torch.maximum(kt, t0[:, None]), t1[:, None])
    ck = torch.where(kt <= t0[:, None], c0, torch.where(kt >= t1[:, None], c1, kc))
    m = -torch.expm1(-(ck - c0))
    # the density is constant on each knot interval: its mass sits at an exponential's mean
    length = (tk[:, 1:] - tk[:, :-1]).clamp(min=0.0)
    sigma = (ck[:, 1:] - ck[:, :-1]).clamp(min=0.0) / length.clamp(min=1e-12)
    centre = tk[:, :-1] + _exponential_centroid(sigma, length)
    return m[:, 1:] - m[:, :-1], centre, (c1 - c0)[:, 0].clamp(min=0.0)


def _interp_rows(xq: Tensor, xk: Tensor, yk: Tensor) -> Tensor:
    """Per-row piecewise-linear interpolation of knots ``(xk, yk)`` ``(R, K)`` (``xk``
    non-decreasing) at ``xq`` ``(R, Q)``, clamped to the end knots."""
    i = torch.searchsorted(xk.contiguous(), xq.contiguous(), right=True)
    i = i.clamp(1, xk.shape[1] - 1) - 1
    x0, x1 = xk.gather(1, i), xk.gather(1, i + 1)
    y0, y1 = yk.gather(1, i), yk.gather(1, i + 1)
    frac = ((xq - x0) / (x1 - x0).clamp(min=1e-12)).clamp(0.0, 1.0)
    return y0 + frac * (y1 - y0)
