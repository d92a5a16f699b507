"""Reference uncertainty methods without a learned head: ``indicator_only`` and ``random``.

- :class:`IndicatorOnly` (``uncertainty=indicator_only``): the uncertainty the input indicators
  alone give, what the network's heads must beat to be worth having. At a point, from the
  back-projection's observation count ``n`` and mean per-channel feature variance ``s^2`` of its
  voxel (the ``V_u`` the refiner reads)::

      u = log(s^2 + s0^2) - log(1 + n)

  the log-variance of a mean of ``n`` observations of spread ``s`` with a prior spread ``s0``
  (``s0^2``: the mean ``s^2`` over the observed voxels, so that it is scale-free). An
  unobserved point has ``u = log(s0^2)``; a voxel seen by few frames that disagree (``s^2 >
  n s0^2``) ranks above it. Every modality gets the same value; a
  render gets it at the surface point of each pixel (``FeatureField.surface_of``), and
  ``log(s0^2)`` where the ray found no surface.
- :class:`RandomUncertainty` (``uncertainty=random``): independent uniform noise in ``[0, 1)``
  as every uncertainty, the lower reference (its AUSE is that of a random order). Draws come
  from ``seed`` and a counter of estimates, so a run is reproducible.

Both keep the outputs (colour, TSDF, feature) of the field; their training role is the
heteroscedastic loss (:func:`~uniffield.uncertainty.heteroscedastic.inference_loss`).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.networks.sampling import voxel_of
from uniffield.uncertainty.estimate import Estimator, Request
from uniffield.uncertainty.heteroscedastic import inference_loss

__all__ = ["IndicatorOnly", "RandomUncertainty"]


class IndicatorOnly(Estimator):
    """Uncertainty from the observation count and the feature variance alone.

    Args:
        p: the heteroscedastic loss's ``p`` (the training role).
    """

    name = "indicator_only"

    def __init__(self, p: float = 0.5) -> None:
        self._loss = inference_loss(p)

    def loss(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The training loss (heteroscedastic)."""
        return self._loss.loss(plain, log_variance)

    @staticmethod
    def volume(field: Any) -> tuple[Tensor, float]:
        """``(X, Y, Z)`` float32 ``u`` of every voxel and ``log(s0^2)``, the value outside."""
        st = field.statistics
        # the mean over the groups of the per-group variance (statistics.group_variance)
        var = st.m2.float().sum(dim=0) / (st.count.float().clamp(min=1) * st.channels)
        observed = st.count > 0
        s0 = float(var[observed].mean()) if bool(observed.any()) else 1.0
        s0 = max(s0, 1e-12)
        u = torch.log(var + s0) - torch.log1p(st.count.float())
        return u.float(), float(np.log(s0))

    @staticmethod
    def at_points(field: Any, points: Tensor, volume: tuple[Tensor, float] | None = None) -> Tensor:
        """``(P, 1)`` ``u`` of the voxel of each point (``log(s0^2)`` outside the grid);
        ``volume``: :meth:`volume` of the field when the caller has it."""
        u, outside = IndicatorOnly.volume(field) if volume is None else volume
        grid = field.grid
        lower = torch.as_tensor(grid.lower, dtype=torch.float32, device=points.device)
        dims = torch.tensor(grid.dims, device=points.device)
        ijk, inside = voxel_of(points, lower, grid.voxel_size, dims)
        u = u.to(points.device)[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        return torch.where(inside, u, torch.full_like(u, outside))[:, None]

    def estimate(self, field: Any, request: Request) -> dict[str, Any]:
        keys = request.keys
        if request.kind == "points":
            out = request.run(field, None)
            u = self.at_points(field, request.points)
            for k in request.pairs:
                if k in out:
                    out[k] = u.to(out[k].dtype)
            return out
        wanted = [k for k in keys if k in request.pairs]
        if not wanted:
            return request.run(field, keys)
        # the surface of each pixel, as the propagated layers find it
        extra = ["surface_depth"] if request.fast else ["depth", "opacity"]
        base = [k for k in keys if k not in request.pairs]
        maps = request.run(field, list(dict.fromkeys([*base, *extra])))
        cam = request.camera
        surface, hit = field.surface_of(maps, request.fast, (cam.height, cam.width))
        from uniffield.uncertainty.propagation import surface_points

        volume = self.volume(field)
        u = np.full((cam.height, cam.width, 1), volume[1], dtype=np.float32)
        if hit.any():
            pts = surface_points(surface, hit, cam)[0]
            p = torch.as_tensor(pts, dtype=torch.float32, device=field.device)
            u[hit, 0] = self.at_points(field, p, volume)[:, 0].cpu().numpy()
        out = {k: v for k, v in maps.items() if k in keys}
        for k in wanted:
            out[k] = u.copy()
        return out

    def __repr__(self) -> str:
        return "IndicatorOnly()"


class RandomUncertainty(Estimator):
    """Uniform noise as every uncertainty (the lower reference).

    Args:
        seed: seed of the draws (with a counter of estimates).
        p: the heteroscedastic loss's ``p`` (the training role).
    """

    name = "random"

    def __init__(self, seed: int = 0, p: float = 0.5) -> None:
        self.seed = int(seed)
        self.calls = 0
        self._loss = inference_loss(p)

    def loss(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The training loss (heteroscedastic)."""
        return self._loss.loss(plain, log_variance)

    def estimate(self, field: Any, request: Request) -> dict[str, Any]:
        out = request.run(field, request.keys)
        rng = np.random.default_rng([self.seed, self.calls])
        self.calls += 1
        for k in request.pairs:
            if k not in out:
                continue
            v = out[k]
            noise = rng.random(tuple(v.shape), dtype=np.float32)
            out[k] = (
                torch.from_numpy(noise).to(v.device, v.dtype) if isinstance(v, Tensor) else noise
            )
        return out

    def __repr__(self) -> str:
        return f"RandomUncertainty(seed={self.seed})"
