"""Decoding a ``V_psi``: the heads on unified features, queries at points, the decoded TSDF.

:class:`Decoder` takes the ``V_psi`` as an argument everywhere, so any ``V_psi`` of the field's
model over the field's grid decodes with the same code: the field's own, one of T refinements
with dropout on, or an ensemble member's (with that member's decoder). Features are the
trilinear interpolation of ``V_psi`` (voxel centres at ``grid.lower + (i + 0.5) * voxel_size``):
the model's :meth:`~uniffield.model.UniFFieldModel.field_features` for float32 storage, an
8-corner gather in float32 for other storage dtypes (``grid_sample`` would round the points to
the storage dtype).

:class:`DecodedTsdfCache` keeps the TSDF head at every voxel centre (what the mesh and the fast
renderer read), up to date per output chunk of the :class:`~uniffield.field.scheduler.ChunkPlan`:
only the chunks refined since the last update are decoded again. It costs 4 bytes per voxel,
made on the first mesh or fast render.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.field.scheduler import ChunkPlan
from uniffield.types import VoxelGrid

#: Points per batch in :meth:`FeatureField.query` (and mesh colouring).
DEFAULT_QUERY_CHUNK = 1 << 15


class Decoder:
    """The heads of a model on the ``V_psi`` volumes of one grid.

    Args:
        model: the :class:`~uniffield.model.UniFFieldModel` (its heads and ``field_features``).
        grid: the voxel grid of the volumes.
        device: where query points go.
    """

    def __init__(self, model: Any, grid: VoxelGrid, device: torch.device) -> None:
        self.model = model
        self.grid = grid
        self.device = device

    def decode(
        self, z: Tensor, inside: Tensor | None = None, outputs: Sequence[str] | None = None
    ) -> dict[str, Tensor]:
        """The heads on unified features (the model's :meth:`decode` when it has one);
        ``outputs``: only these heads (and the TSDF), when the model supports it."""
        decode = getattr(self.model, "decode", None)
        if decode is not None:
            return decode(z, inside, outputs) if outputs is not None else decode(z, inside)
        from uniffield.model import prior_logits

        n_prior = int(self.model.prior_channels)
        prior = prior_logits(z[:, -n_prior:]) if n_prior else None  # a model without prior_of
        out = {k: v for k, v in self.model.heads(z, prior).items() if v is not None}
        if inside is not None:
            keep = inside.reshape(-1, 1)
            out["tsdf"] = torch.where(keep, out["tsdf"], torch.ones_like(out["tsdf"]))
        return out

    def decode_tsdf(self, z: Tensor, inside: Tensor | None = None) -> Tensor:
        """The TSDF ``(P, 1)`` of :meth:`decode` (the model's cheap :meth:`decode_tsdf` when it
        has one)."""
        decode_tsdf = getattr(self.model, "decode_tsdf", None)
        if decode_tsdf is not None:
            return decode_tsdf(z, inside)
        return self.decode(z, inside)["tsdf"]

    def sample(self, v_psi: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Trilinear samples ``(P, C)`` float32 of a ``(C, X, Y, Z)`` volume of any float dtype at
        world points (8-corner gather; :func:`sample_volume`'s convention), and ``inside``."""
        grid = self.grid
        lower = torch.as_tensor(grid.lower, dtype=torch.float32, device=points.device)
        idx = (points.float() - lower) / grid.voxel_size - 0.5
        dims = torch.tensor(grid.dims, device=points.device)
        inside = ((idx >= -1e-5) & (idx <= (dims - 1).float() + 1e-5)).all(dim=-1)
        c = torch.minimum(idx.clamp(min=0), (dims - 1).float())
        i0 = torch.minimum(c.floor().long(), (dims - 2).clamp(min=0))
        f = (c - i0.float()).clamp(0, 1)
        flat = v_psi.reshape(v_psi.shape[0], -1)
        _, ny, nz = grid.dims
        z = torch.zeros(
            (points.shape[0], v_psi.shape[0]), dtype=torch.float32, device=points.device
        )
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    j = torch.minimum(i0 + torch.tensor([dx, dy, dz], device=i0.device), dims - 1)
                    wx = f[:, 0] if dx else 1 - f[:, 0]
                    wy = f[:, 1] if dy else 1 - f[:, 1]
                    wz = f[:, 2] if dz else 1 - f[:, 2]
                    lin = (j[:, 0] * ny + j[:, 1]) * nz + j[:, 2]
                    z += (wx * wy * wz)[:, None] * flat[:, lin].T.float()
        return z * inside[:, None].float(), inside

    def features_fn(self, v_psi: Tensor) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """``points (P, 3) -> (z (P, C) float32, inside (P,))`` of a ``(1, C, X, Y, Z)`` volume:
        the model's :meth:`field_features` for float32 storage, an 8-corner gather otherwise
        (``grid_sample`` would round the points to the storage dtype)."""
        features = getattr(self.model, "field_features", None)
        if v_psi.dtype == torch.float32 and features is not None:
            return features(v_psi, self.grid)
        return lambda points: self.sample(v_psi[0], points)

    def field_fn(self, v_psi: Tensor) -> Callable[[Tensor], dict[str, Tensor]]:
        """The field of a ``(1, C, X, Y, Z)`` volume as a function ``(P, 3)`` world points to the
        heads' outputs (``(P, C)`` tensors)."""
        if v_psi.dtype == torch.float32:  # the model's own path (what training renders)
            return self.model.field(v_psi, self.grid)
        features = self.features_fn(v_psi)

        def fn(points: Tensor) -> dict[str, Tensor]:
            return self.decode(*features(points))

        return fn

    # ------------------------------------------------------------------ queries
    def check_points(self, points: np.ndarray | Tensor) -> tuple[Tensor, bool]:
        """``(N, 3)`` float32 points on the device, and whether they came as numpy.

        Raises:
            InputError: when ``points`` is not ``(N, 3)`` or holds non-finite values.
        """
        as_numpy = not isinstance(points, Tensor)
        try:
            p = torch.as_tensor(np.asarray(points) if as_numpy else points)
        except (TypeError, ValueError) as e:
            raise InputError(f"FeatureField.query: points must be an (N, 3) array ({e})") from None
        if p.ndim != 2 or p.shape[1] != 3 or p.dtype == torch.bool or p.is_complex():
            raise InputError(f"FeatureField.query: points must be (N, 3), got {tuple(p.shape)}")
        p = p.to(self.device, torch.float32)
        if not torch.isfinite(p).all():
            raise InputError("FeatureField.query: points contain NaN or inf values")
        return p, as_numpy

    @staticmethod
    def evaluate(
        fn: Callable[[Tensor], dict[str, Tensor]],
        points: Tensor,
        as_numpy: bool,
        query_chunk: int = DEFAULT_QUERY_CHUNK,
    ) -> dict[str, Any]:
        """``fn`` on checked points (:meth:`check_points`) in batches of ``query_chunk``: float32
        outputs, numpy arrays when ``as_numpy``."""
        parts: dict[str, list[Tensor]] = {}
        for start in range(0, points.shape[0], query_chunk):
            for k, v in fn(points[start : start + query_chunk]).items():
                parts.setdefault(k, []).append(v.float())
        if not parts:  # no points: run once on nothing to learn the keys and widths
            parts = {k: [v.float()] for k, v in fn(points).items()}
        out = {k: torch.cat(v, dim=0) for k, v in parts.items()}
        return {k: v.cpu().numpy() for k, v in out.items()} if as_numpy else out

    @torch.no_grad()
    def query(
        self,
        v_psi: Tensor,
        points: np.ndarray | Tensor,
        query_chunk: int = DEFAULT_QUERY_CHUNK,
    ) -> dict[str, Any]:
        """The field of ``v_psi`` ``(1, C, X, Y, Z)`` at world points: what
        :meth:`FeatureField.query` returns for its own ``V_psi``.

        Raises:
            InputError: when ``points`` is not ``(N, 3)`` or holds non-finite values.
        """
        p, as_numpy = self.check_points(points)
        return self.evaluate(self.field_fn(v_psi), p, as_numpy, query_chunk)

    def split_field(
        self,
        v_psi: Tensor,
        tsdf_volume: Tensor,
        truncation: float,
        outputs: Sequence[str] | None = None,
        observed: Tensor | None = None,
    ) -> Any:
        """``v_psi`` ``(1, C, X, Y, Z)`` as a :class:`uniffield.rendering.fast.SplitField`
        (trilinear features, decoders, ``tsdf_volume`` its decoded TSDF, ``observed`` where its
        values were observed); ``outputs``: decode only these heads (``"rgb"``, ``"feature"``;
        the TSDF always)."""
        from uniffield.rendering.fast import SplitField

        def decode(z: Tensor, inside: Tensor | None = None) -> dict[str, Tensor]:
            return self.decode(z, inside, outputs)

        return SplitField(
            features=self.features_fn(v_psi),
            decode=decode,
            decode_tsdf=self.decode_tsdf,
            tsdf_volume=tsdf_volume,
            grid=self.grid,
            truncation=truncation,
            observed=observed,
        )

    # ------------------------------------------------------------------ the decoded TSDF
    @torch.no_grad()
    def tsdf_at(self, v: Tensor, mask: Tensor, query_chunk: int = DEFAULT_QUERY_CHUNK) -> Tensor:
        """The TSDF head at the voxel centres of ``mask`` ``(X, Y, Z)`` bool of ``v``
        ``(C, X, Y, Z)``, +1 elsewhere: ``(X, Y, Z)`` float32."""
        out = torch.ones(self.grid.dims, dtype=torch.float32, device=self.device)
        flat = mask.to(self.device).reshape(-1).nonzero()[:, 0]
        c = v.shape[0]
        vv, oo = v.reshape(c, -1), out.view(-1)
        for idx in flat.split(query_chunk):
            z = vv[:, idx].T.float()
            inside = torch.ones(len(idx), dtype=torch.bool, device=self.device)
            oo[idx] = self.decode_tsdf(z, inside).float().reshape(-1)
        return out


class DecodedTsdfCache:
    """The TSDF head at every voxel centre of a ``V_psi``, decoded again per stale chunk.

    Args:
        decoder: the decoder of the ``V_psi``.
        plan: its output chunks.

    Attributes:
        volume: ``(X, Y, Z)`` float32, or ``None`` until the first :meth:`update` (setting it
            to ``None`` makes the next update decode everything).
        stale: ``(nx, ny, nz)`` bool, the chunks to decode again.
    """

    def __init__(self, decoder: Decoder, plan: ChunkPlan) -> None:
        self.decoder = decoder
        self.plan = plan
        self.volume: Tensor | None = None
        self.stale = torch.ones(plan.chunk_grid, dtype=torch.bool)

    def mark_stale(self, chunks: Tensor) -> None:
        """The chunks of the ``(nx, ny, nz)`` bool mask changed in ``V_psi``."""
        self.stale |= chunks

    @torch.no_grad()
    def update(self, v: Tensor, query_chunk: int = DEFAULT_QUERY_CHUNK) -> Tensor:
        """The decoded TSDF of the up-to-date ``v`` ``(C, X, Y, Z)``: only the stale chunks are
        decoded again. The cache's own storage: read it, do not write it."""
        dev = self.decoder.device
        if self.volume is None:
            self.volume = torch.ones(self.plan.dims, dtype=torch.float32, device=dev)
            self.stale.fill_(True)
        c = v.shape[0]
        for ix, iy, iz in self.stale.nonzero().tolist():
            bx, by, bz = self.plan.chunk_box(ix, iy, iz)
            step = max(1, query_chunk // ((by.stop - by.start) * (bz.stop - bz.start)))
            for x0 in range(bx.start, bx.stop, step):
                box = (slice(x0, min(x0 + step, bx.stop)), by, bz)
                z = v[(slice(None), *box)].reshape(c, -1).T.float()  # a voxel centre's value
                inside = torch.ones(z.shape[0], dtype=torch.bool, device=dev)
                t = self.decoder.decode_tsdf(z, inside).float()
                self.volume[box] = t.reshape(self.volume[box].shape)
        self.stale.zero_()
        return self.volume

    @torch.no_grad()
    def at(self, v: Tensor, mask: Tensor, query_chunk: int = DEFAULT_QUERY_CHUNK) -> Tensor:
        """The decoded TSDF of ``v`` where ``mask`` ``(X, Y, Z)`` holds, +1 elsewhere: the cache
        when it is up to date; otherwise only the masked voxels are decoded (the cache is left
        as is)."""
        if self.volume is not None and not self.stale.any():
            return self.volume
        return self.decoder.tsdf_at(v, mask, query_chunk)
