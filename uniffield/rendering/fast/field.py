"""The field of the fast renderer: a :class:`SplitField` and its decoded-TSDF cache.

The input stage of :mod:`uniffield.rendering.fast`: the learned field split into cheap trilinear
features and the decoders, and the TSDF head at the voxel centres (:func:`tsdf_volume`,
:func:`decode_tsdf_volume`) that the cheap pass marches through.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import ConfigError, InputError
from uniffield.types import VoxelGrid

__all__ = ["SplitField", "decode_tsdf_volume", "tsdf_volume"]

#: ``points (P, 3) -> (z (P, C), inside (P,) bool)``.
FeaturesFn = Callable[[Tensor], tuple[Tensor, Tensor]]
#: ``(z (P, C), inside (P,) bool or None) -> {name: (P, C')}`` (``tsdf`` included).
DecodeFn = Callable[[Tensor, Tensor | None], dict[str, Tensor]]
#: ``(z (P, C), inside (P,) bool or None) -> tsdf (P, 1)``.
DecodeTsdfFn = Callable[[Tensor, Tensor | None], Tensor]


@dataclass(frozen=True)
class SplitField:
    """A learned field split into cheap trilinear features and the decoders, with a TSDF cache.

    Attributes:
        features: ``points (P, 3) -> (z (P, C), inside (P,) bool)`` (world points, metres).
        decode: ``(z, inside) -> {name: (P, C')}``: the heads; ``tsdf`` (P, 1) in ``[-1, 1]``
            (+1 where ``inside`` is ``False``), ``rgb``, ``feature`` and ``X_logvar`` outputs.
        decode_tsdf: ``(z, inside) -> tsdf (P, 1)``, the TSDF of ``decode`` from the TSDF head
            alone.
        tsdf_volume: ``(X, Y, Z)`` the decoded TSDF at the voxel centres (the cache).
        grid: the voxel grid of ``tsdf_volume`` (and of the features).
        truncation: the TSDF's truncation distance, metres.
        observed: optional ``(X, Y, Z)`` bool, the voxels whose cached values were observed
            (``tsdf_volume`` is +1, free, elsewhere). With it, the renderers draw only the
            surfaces a ray reaches through observed space
            (:func:`~uniffield.rendering.volsdf.seen_front_tsdf`).

    ``field_fn`` and ``truncation`` also make it a source for the reference
    :meth:`~uniffield.rendering.volsdf.VolSDFRenderer.render`.
    """

    features: FeaturesFn
    decode: DecodeFn
    decode_tsdf: DecodeTsdfFn
    tsdf_volume: Tensor
    grid: VoxelGrid
    truncation: float
    observed: Tensor | None = None

    def __post_init__(self) -> None:
        if tuple(self.tsdf_volume.shape) != tuple(self.grid.dims):
            raise InputError(
                f"SplitField: tsdf_volume must be {tuple(self.grid.dims)}, got "
                f"{tuple(self.tsdf_volume.shape)}"
            )
        if self.observed is not None and tuple(self.observed.shape) != tuple(self.grid.dims):
            raise InputError(
                f"SplitField: observed must be {tuple(self.grid.dims)}, got "
                f"{tuple(self.observed.shape)}"
            )
        if not self.truncation > 0:
            raise InputError(f"SplitField: truncation must be > 0 metres, got {self.truncation}")

    def field_fn(self, points: Tensor) -> dict[str, Tensor]:
        """The full field at world points ``(P, 3)``: ``decode(*features(points))``."""
        z, inside = self.features(points)
        return self.decode(z, inside)

    @classmethod
    def from_model(
        cls,
        model: Any,
        v_psi: Tensor,
        grid: VoxelGrid,
        tsdf_cache: Tensor | None = None,
        band: Tensor | np.ndarray | None = None,
        chunk: int = 65536,
    ) -> SplitField:
        """The split field of a :class:`~uniffield.model.UniFFieldModel` and its ``V_psi``.

        Args:
            model: the model (``field_features``, ``decode``, ``decode_tsdf``, ``truncation``
                in voxels).
            v_psi: ``(1, C, X, Y, Z)`` refined volume.
            grid: its grid.
            tsdf_cache: a decoded TSDF ``(X, Y, Z)`` computed before for this ``v_psi``;
                ``None`` computes it with :func:`decode_tsdf_volume`.
            band: passed to :func:`decode_tsdf_volume` when the cache is computed here.
            chunk: voxels per batch of the cache.
        """
        if tsdf_cache is None:
            tsdf_cache = decode_tsdf_volume(model, v_psi, grid, band=band, chunk=chunk)
        return cls(
            features=model.field_features(v_psi, grid),
            decode=model.decode,
            decode_tsdf=model.decode_tsdf,
            tsdf_volume=tsdf_cache,
            grid=grid,
            truncation=float(model.truncation) * grid.voxel_size,
        )


# --------------------------------------------------------------------------------------------
# The decoded-TSDF cache
# --------------------------------------------------------------------------------------------


def _band_tensor(band: Tensor | np.ndarray, grid: VoxelGrid, device: torch.device) -> Tensor:
    b = torch.as_tensor(np.asarray(band) if not isinstance(band, Tensor) else band)
    if tuple(b.shape) != tuple(grid.dims):
        raise InputError(f"band must be a bool {tuple(grid.dims)} array, got {tuple(b.shape)}")
    return b.to(device=device, dtype=torch.bool)


def tsdf_volume(
    features: FeaturesFn,
    decode_tsdf: DecodeTsdfFn,
    grid: VoxelGrid,
    band: Tensor | np.ndarray | None = None,
    fill: Tensor | float = 1.0,
    chunk: int = 65536,
    device: str | torch.device = "cpu",
) -> Tensor:
    """The decoded TSDF at the voxel centres of ``grid``, optionally only inside a band.

    Args:
        features: ``points (P, 3) -> (z, inside)``.
        decode_tsdf: ``(z, inside) -> (P, 1)``.
        grid: the voxel grid.
        band: optional bool ``(X, Y, Z)``: decode only there.
        fill: the value outside the band: a float or an ``(X, Y, Z)`` volume (e.g. the prior).
        chunk: voxels per batch (bounds memory).
        device: device of the points and of the result.

    Returns:
        ``(X, Y, Z)`` float32 TSDF, no gradients.
    """
    if chunk < 1:
        raise ConfigError(f"tsdf_volume: chunk must be >= 1, got {chunk}")
    dev = torch.device(device)
    dims = tuple(grid.dims)
    if band is None:
        flat = torch.arange(grid.num_voxels, device=dev)
    else:
        flat = torch.nonzero(_band_tensor(band, grid, dev).reshape(-1))[:, 0]
    if isinstance(fill, Tensor):
        if tuple(fill.shape) != dims:
            raise InputError(f"tsdf_volume: fill must be {dims}, got {tuple(fill.shape)}")
        out = fill.detach().to(device=dev, dtype=torch.float32).reshape(-1).clone()
    else:
        out = torch.full((grid.num_voxels,), float(fill), dtype=torch.float32, device=dev)
    lower = torch.as_tensor(grid.lower, dtype=torch.float64)
    yz = dims[1] * dims[2]
    with torch.no_grad():
        for idx in flat.split(chunk):
            ijk = torch.stack([idx // yz, (idx // dims[2]) % dims[1], idx % dims[2]], dim=-1)
            # centres in float64 (as VoxelGrid.voxel_centers), then float32 on the device
            centres = lower + (ijk.cpu().double() + 0.5) * grid.voxel_size
            points = centres.to(device=dev, dtype=torch.float32)
            z, inside = features(points)
            out[idx] = decode_tsdf(z, inside).reshape(-1).float()
    return out.reshape(dims)


def decode_tsdf_volume(
    model: Any,
    v_psi: Tensor,
    grid: VoxelGrid,
    band: Tensor | np.ndarray | None = None,
    chunk: int = 65536,
    fill: str | float = "auto",
) -> Tensor:
    """The decoded-TSDF cache of a model's ``V_psi``: the TSDF head at the voxel centres.

    Compute it once per refined state (it only changes with ``V_psi``); it costs one TSDF-head
    evaluation per voxel (per band voxel with ``band``).

    Args:
        model: a :class:`~uniffield.model.UniFFieldModel`.
        v_psi: ``(1, C, X, Y, Z)``.
        grid: its grid.
        band: optional bool ``(X, Y, Z)``: decode only there (e.g. from
            :func:`uniffield.geometry.mesh.tsdf_band` of a prior).
        chunk: voxels per batch.
        fill: the value outside the band: ``"auto"`` is the fused prior TSDF when the model has
            prior channels (the residual heads start there) and +1 (free) otherwise; ``"prior"``
            or a number.

    Returns:
        ``(X, Y, Z)`` float32 on ``v_psi``'s device.
    """
    n_prior = int(getattr(model, "prior_channels", 0))
    fill_value: Tensor | float
    if fill in ("auto", "prior"):
        if n_prior:
            first = int(getattr(model, "head_channels", v_psi.shape[1])) - n_prior
            fill_value = v_psi[0, first].detach()
        elif fill == "prior":
            raise InputError("decode_tsdf_volume: fill='prior' needs a model with prior channels")
        else:
            fill_value = 1.0
    elif isinstance(fill, str):
        raise ConfigError(f"decode_tsdf_volume: fill must be 'auto', 'prior' or a number: {fill!r}")
    else:
        fill_value = float(fill)
    return tsdf_volume(
        model.field_features(v_psi, grid),
        model.decode_tsdf,
        grid,
        band=band,
        fill=fill_value,
        chunk=chunk,
        device=v_psi.device,
    )
