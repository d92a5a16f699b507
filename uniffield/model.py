"""The UniFField model: image features and depth to a unified feature volume, decoded anywhere.

``rgb`` images go through the encoder; each voxel centre is projected into every reference
frame's feature map and sampled (Atlas); the samples' mean, variance and count make ``V_c`` and
``V_u``; the input depth fused into a TSDF makes ``V_d`` (FineRecon's depth guidance). The refiner
maps ``[V_c, V_d, V_u]`` to ``V_psi``; trilinear interpolation of ``V_psi`` makes it a field; the
heads decode colour, semantic feature and TSDF, each with a log-variance; the renderer
volume-renders them.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from uniffield.types import Camera, RGBDFrame, VoxelGrid

FieldFn = Callable[[Tensor], dict[str, Tensor]]


def frame_cameras(k: Tensor, pose: Tensor, size: tuple[int, int]) -> list[Camera]:
    """``(M, 3, 3)`` intrinsics and ``(M, 4, 4)`` poses as cameras of ``size = (W, H)``."""
    kk = k.detach().cpu().double().numpy()
    pp = pose.detach().cpu().double().numpy()
    return [Camera(kk[i], size[0], size[1], pp[i]) for i in range(len(kk))]


#: :func:`backproject` takes the moments of this many frames at a time (two-pass, float64) and
#: merges the groups (:func:`~uniffield.fusion.features.combine_moments`), so that its memory
#: does not grow with the number of frames: 50 frames over a 4 cm room grid stacked at once
#: needed more than 24 GB.
BACKPROJECT_FRAMES = 8


def backproject(
    features: Tensor,
    cameras: list[Camera],
    grid: VoxelGrid,
    depth_min: float = 0.1,
    depth_max: float | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Differentiable back-projection of ``M`` feature maps into every voxel in view (Atlas).

    Args:
        features: ``(M, C, h, w)`` feature maps; map ``m`` covers ``cameras[m]``'s image.
        cameras: the ``M`` cameras.
        grid: the voxel grid.
        depth_min: voxels nearer than this to a camera are not seen by it, metres.
        depth_max: voxels farther are not seen; ``None``: no limit.

    Returns:
        ``mean`` and ``variance`` ``(C, X, Y, Z)`` over the observations (population variance),
        and ``count`` ``(X, Y, Z)``; 0 where no frame sees the voxel. Gradients flow to
        ``features``.
    """
    from uniffield.fusion.features import (
        Moments,
        batch_moments,
        combine_moments,
        project_voxels,
        sample_features,
    )

    m, c, h, w = features.shape
    mom = None
    for start in range(0, m, BACKPROJECT_FRAMES):
        values, valid = [], []
        for i in range(start, min(start + BACKPROJECT_FRAMES, m)):
            proj = project_voxels(
                grid, cameras[i], (h, w), None, depth_min, depth_max, features.device
            )
            values.append(sample_features(features[i], proj.uv))
            valid.append(proj.valid)
        part = batch_moments(torch.stack(values), torch.stack(valid))
        if mom is None:
            mom = part
        else:
            merged = combine_moments(
                mom.count[:, None], mom.mean, mom.m2, part.count[:, None], part.mean, part.m2
            )
            mom = Moments(merged.count[:, 0], merged.mean, merged.m2)
    if mom is None:
        raise ValueError("backproject: features holds no frames (M = 0)")
    count = mom.count.float()
    var = (mom.m2 / mom.count.clamp(min=1)[:, None]).float()
    dims = grid.dims
    to_volume = lambda x: x.T.reshape(c, *dims)  # noqa: E731  [K, C] -> [C, X, Y, Z]
    return to_volume(mom.mean.float()), to_volume(var), count.reshape(dims)


#: Priors are clipped to this magnitude (TSDF) or distance from 0 and 1 (colour) before their
#: ``atanh`` / logit, so that a head can move any voxel away from its prior.
PRIOR_CLIP = 0.98


def fuse_depth(
    rgb: Tensor,
    depth: Tensor,
    cameras: list[Camera],
    grid: VoxelGrid,
    truncation: float,
    depth_max: float,
    color: bool = False,
    unobserved: float = 1.0,
    occluded: float | None = None,
    in_view: Tensor | None = None,
    weight: bool = False,
) -> Tensor:
    """The input depth fused into a TSDF ``(1, X, Y, Z)`` (every voxel in view; for the voxels
    no depth measurement updated see :func:`guidance_tsdf`: by default 1, the classical
    convention, free space).

    With ``color=True`` the fused colour follows: ``(4, X, Y, Z)`` = ``[tsdf, r, g, b]``, colour
    in ``[0, 1]`` and 0.5 where unobserved. These are the classical baseline's volumes. With
    ``weight=True`` the fusion weight (depth observations per voxel) is the last channel.
    """
    from uniffield.backends.dense import DenseBackend

    backend = DenseBackend(
        grid, truncation=truncation, depth_max=depth_max, device=depth.device, culling=False
    )
    rgb8 = (rgb.detach().clamp(0, 1) * 255).round().to(torch.uint8).permute(0, 2, 3, 1).cpu()
    for i, cam in enumerate(cameras):
        d = depth[i].detach().cpu().numpy().astype(np.float32)
        cam_d = (
            cam
            if (cam.width, cam.height) == (d.shape[1], d.shape[0])
            else cam.scaled(d.shape[1], d.shape[0])
        )
        backend.integrate(RGBDFrame(rgb8[i].numpy(), d, cam_d, f"ref{i}"))
    w = backend.weight().float()
    seen = w > 0
    tsdf = guidance_tsdf(backend.tsdf().float(), seen, in_view, unobserved, occluded)[None]
    parts = [tsdf]
    if color:
        parts.append(torch.where(seen[None], backend.color().float(), torch.full_like(tsdf, 0.5)))
    if weight:
        parts.append(w[None])
    return torch.cat(parts, dim=0)


def guidance_tsdf(
    tsdf: Tensor,
    seen: Tensor,
    in_view: Tensor | None,
    unobserved: float = 1.0,
    occluded: float | None = None,
) -> Tensor:
    """The TSDF of ``V_d`` ``(X, Y, Z)``: the fused ``tsdf`` where a depth measurement updated
    the voxel (``seen``); ``occluded`` where a reference frame looked at it (``in_view``, e.g.
    the feature observation count > 0) but no measurement reached it, which means it lies behind
    an observed surface, past the truncation band (or behind a hole in the depth); ``unobserved``
    elsewhere (``occluded=None``: ``unobserved`` there too)."""
    out = tsdf
    if unobserved != 1.0:
        out = torch.where(seen, out, torch.full_like(out, float(unobserved)))
    if occluded is not None and in_view is not None:
        behind = ~seen & in_view.to(device=seen.device, dtype=torch.bool)
        out = torch.where(behind, torch.full_like(out, float(occluded)), out)
    return out


#: A fused TSDF at least this high was seen as free space in front of a surface (the truncation
#: clamps it to 1): the gated field keeps it free (see :func:`gate_outputs`).
FREE_SPACE_TSDF = 0.999


def resize_images(rgb: Tensor, size: tuple[int, int] | None) -> Tensor:
    """``(M, 3, H, W)`` images resized to ``size = (W', H')``, or as they are when ``size`` is
    ``None`` or already theirs: averaged over each target pixel's footprint when shrinking
    (``area``), bilinear when growing. The whole image is resampled, so a feature map of the
    result covers the original camera's image exactly."""
    if size is None or (rgb.shape[-1], rgb.shape[-2]) == tuple(size):
        return rgb
    import torch.nn.functional as F

    w, h = (int(v) for v in size)
    if w <= rgb.shape[-1] and h <= rgb.shape[-2]:
        return F.interpolate(rgb, size=(h, w), mode="area")
    return F.interpolate(rgb, size=(h, w), mode="bilinear", align_corners=False)


def resolve_image_size(value: Any, config: Any = None) -> tuple[int, int] | None:
    """The encoder's input size ``(W, H)`` of a setting: ``None`` / ``"native"`` (the frames
    as read), ``[W, H]``, or ``"trained"``: what the checkpoint's ``config`` trained on
    (``model.image_size``, else ``data.image_size``, else the synthetic scenes'
    ``data.scene_overrides`` width and height; ``None`` when it says nothing)."""
    from uniffield.errors import ConfigError

    if value is None or value == "native":
        return None
    if value == "trained":
        cfg = config or {}
        model_cfg, data = cfg.get("model") or {}, cfg.get("data") or {}
        for v in (model_cfg.get("image_size"), data.get("image_size")):
            if v is not None:
                return resolve_image_size(list(v))
        ov = data.get("scene_overrides") or {}
        if ov.get("width") and ov.get("height"):
            return int(ov["width"]), int(ov["height"])
        return None
    if isinstance(value, str) or len(value) != 2:
        raise ConfigError(
            f"model.image_size must be trained, native or [W, H] pixels, got {value!r}"
        )
    w, h = (int(v) for v in value)
    if w < 8 or h < 8:
        raise ConfigError(f"model.image_size: [W, H] must be at least 8 pixels, got {[w, h]}")
    return w, h


def gate_outputs(
    out: dict[str, Tensor],
    prior: Tensor,
    weight: Tensor,
    prior_weight: float | None,
    prior_weight_rgb: float | None = None,
) -> dict[str, Tensor]:
    """The do-no-harm gate: the network's TSDF (colour) counts as ``prior_weight``
    (``prior_weight_rgb``) depth observations next to the ``weight`` observations the fused
    prior holds; ``None`` leaves that output to the network.

    ``x = (W x_fused + w0 x_net) / (W + w0)``: where no depth reached a voxel (``W = 0``) the
    network decides alone; where many frames agree the fused value wins, so dense input decodes
    to classical fusion. With a TSDF gate, space a frame saw as free in front of a surface (fused
    TSDF at the truncation, ``W > 0``) stays free. The log-variances are the network's.
    Shrinking them with its share (``u + 2 log g``, the variance of ``g x_net`` if the fused value
    were exact) did not rank held-out real depth errors better: Spearman of ``u_tsdf`` 0.08,
    0.38, 0.37, 0.01 on the kitchen, teddy, rpy and rpy_b scans (``bench/real.py``, shipped 8 cm
    model) against 0.10, 0.05, 0.33, 0.09 unshrunk; neither ranks the errors of a gated field
    well, whose errors are the fusion's (unseen space along a held-out ray, depth edges).

    Args:
        out: the heads' outputs (``tsdf``, ``rgb`` and their log-variances; others unchanged).
        prior: ``(P, 4)`` the interpolated fused ``[tsdf, r, g, b]``.
        weight: ``(P, 1)`` the interpolated fusion weight.
        prior_weight: ``w0 > 0`` of the TSDF, or ``None``.
        prior_weight_rgb: ``w0 > 0`` of the colour, or ``None``.
    """
    w = weight.clamp(min=0)
    res = dict(out)
    c = PRIOR_CLIP
    gates = {
        "tsdf": (prior_weight, prior[:, :1].clamp(-c, c)),
        "rgb": (prior_weight_rgb, prior[:, 1:4].clamp(1 - c, c)),
    }
    for key, (w0, fused) in gates.items():
        if w0 is None or key not in out:
            continue
        g = w0 / (w0 + w)
        res[key] = g * out[key] + (1 - g) * fused
        if key == "tsdf":
            free = (w > 0) & (prior[:, :1] >= FREE_SPACE_TSDF)
            res[key] = torch.where(free, torch.maximum(res[key], fused), res[key])
    return res


#: Below this interpolated share of observed corners the gate reads the prior as interpolated.
OBSERVED_PRIOR_MIN_SHARE = 1e-3


def observed_volumes(prior: Tensor, weight: Tensor, dim: int) -> Tensor:
    """The channels that ride along in ``V_psi`` for :func:`observed_prior`: the prior times
    the observed indicator ``o = [W > 0]``, then ``o``, concatenated along the channel axis
    ``dim`` of ``prior`` (4 channels) and ``weight`` (1 channel)."""
    seen = (weight > 0).to(prior.dtype)
    return torch.cat([seen * prior, seen], dim=dim)


def observed_prior(prior: Tensor, observed: Tensor | None) -> Tensor:
    """The fused prior the gate blends with, between voxel centres: the trilinear
    interpolation over the observed corners alone, ``interp(o x) / interp(o)`` with
    ``o = [W > 0]``.

    The plain interpolation (what the heads read, as trained) mixes in the placeholder of
    unobserved corners (``unobserved_tsdf``, grey), so at the edge of what the frames saw the
    gate pulled the surface towards that placeholder by the share of the unobserved corners.
    Where every corner was observed the two are the same, and at voxel centres too, so meshes do
    not change (measured in ``docs/field.md``; normalising by the weight ``W`` instead of ``o``
    also re-weighted observed corners by their counts, which cost real scans).

    Args:
        prior: ``(P, 4)`` the interpolated fused ``[tsdf, r, g, b]``.
        observed: ``(P, 5)`` the interpolated ``o x`` and ``o`` (:meth:`UniFFieldModel.
            observed_of`), or ``None`` (``prior`` is returned).
    """
    if observed is None:
        return prior
    share = observed[:, 4:5]
    known = share >= OBSERVED_PRIOR_MIN_SHARE
    return torch.where(known, observed[:, :4] / share.clamp(min=OBSERVED_PRIOR_MIN_SHARE), prior)


def prior_logits(raw: Tensor) -> dict[str, Tensor]:
    """``(P, 4)`` interpolated ``[tsdf, r, g, b]`` priors as the heads' pre-activation priors."""
    c = PRIOR_CLIP
    rgb = raw[:, 1:4].clamp(1 - c, c)
    return {"tsdf": torch.atanh(raw[:, :1].clamp(-c, c)), "rgb": torch.log(rgb / (1 - rgb))}


class UniFFieldModel(nn.Module):
    """Encoder, back-projection, depth guidance, refiner and heads (and the renderer).

    Args:
        encoder: a 2D encoder (``out_channels``, ``stride``).
        refiner_factory: ``in_channels -> refiner`` (``out_channels`` attribute).
        heads_factory: ``(in_dim, feature_dim[, residual]) -> heads`` returning the six
            outputs; ``residual=True`` is passed when the heads get priors (``guidance_prior``).
        renderer: the volume renderer (``render_rays``).
        feature_dim: semantic feature channels (the teacher's), 0 for none.
        depth_guidance: fuse the input depth into ``V_d`` (the paper's ablation switches it off).
        guidance_prior: with depth guidance, ``V_d`` also holds the fused colour, and the rgb and
            TSDF heads refine the fused colour and TSDF (residual, exact at initialisation)
            instead of decoding from nothing: where the views are dense the field starts as good
            as classical fusion, and the network learns what sparse views miss. The four fused
            channels ride along as the last channels of ``V_psi``.
        truncation: TSDF truncation, voxels.
        depth_min: metres.
        depth_max: metres.
        indicator_groups: variance channel groups in ``V_u`` (1: the mean over channels).
        unobserved_tsdf: the fused TSDF of ``V_d`` (and so the TSDF prior) where no reference
            frame observed the voxel. The classical 1 (free) saturates the prior's ``atanh``, so
            the TSDF head gets almost no gradient there and can never learn that the voxels
            behind an observed surface are solid; a value inside ``(-1, 1)`` marks them as
            unknown, which the refiner can tell from observed free space (1).
        occluded_tsdf: the same for voxels a reference frame looked at that no depth reached
            (behind an observed surface, see :func:`guidance_tsdf`); ``None``: as unobserved.
            ``-1`` (solid) is right for most of them, and a mesh of the learned TSDF need not
            close every surface with a false one at the far end of the truncation band.
        image_size: ``(W, H)`` the encoder sees every frame at (:func:`resize_images`; the
            depth and colour are fused as they come); ``None``: as given. A model trained on
            160x120 images should see real 640x480 frames at 160x120.
        prior_weight: the do-no-harm gate (:func:`gate_outputs`): the network's TSDF counts as
            this many depth observations next to the fused prior's; ``None``: no gate (the
            residual head decides alone).
        prior_weight_rgb: the same for the colour. With ``guidance_prior`` the fusion
            weight rides along as the last channel of the input volumes and of ``V_psi``
            (not seen by the refiner or the heads), so the gate can be set on any model.
    """

    def __init__(
        self,
        encoder: nn.Module,
        refiner_factory: Callable[[int], nn.Module],
        heads_factory: Callable[..., nn.Module],
        renderer: nn.Module,
        feature_dim: int = 0,
        depth_guidance: bool = True,
        guidance_prior: bool = False,
        truncation: float = 3.0,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        indicator_groups: int = 1,
        unobserved_tsdf: float = 1.0,
        occluded_tsdf: float | None = None,
        image_size: tuple[int, int] | None = None,
        prior_weight: float | None = None,
        prior_weight_rgb: float | None = None,
    ) -> None:
        super().__init__()
        for name, v in (("prior_weight", prior_weight), ("prior_weight_rgb", prior_weight_rgb)):
            if v is not None and not float(v) > 0:
                raise ValueError(f"model.{name} must be > 0 (null: no gate), got {v}")
        self.prior_weight_rgb = None if prior_weight_rgb is None else float(prior_weight_rgb)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.prior_weight = None if prior_weight is None else float(prior_weight)
        for name, v in (("unobserved_tsdf", unobserved_tsdf), ("occluded_tsdf", occluded_tsdf)):
            if v is not None and not -1.0 <= float(v) <= 1.0:
                raise ValueError(f"model.{name} must lie in [-1, 1], got {v}")
        self.unobserved_tsdf = float(unobserved_tsdf)
        self.occluded_tsdf = None if occluded_tsdf is None else float(occluded_tsdf)
        self.encoder = encoder
        self.depth_guidance = bool(depth_guidance)
        self.guidance_prior = bool(depth_guidance and guidance_prior)
        self.truncation = float(truncation)
        self.depth_min = float(depth_min)
        self.depth_max = float(depth_max)
        self.indicator_groups = int(indicator_groups)
        self.feature_dim = int(feature_dim)
        c = int(encoder.out_channels)  # type: ignore[arg-type]
        self.guidance_channels = (4 if self.guidance_prior else 1) if self.depth_guidance else 0
        #: the fusion weight rides along (input volumes and ``V_psi``) for the gate
        self.weight_channels = 1 if self.guidance_prior else 0
        #: channels the refiner reads: ``[V_c, V_d, V_u]``
        self.refiner_in_channels = c + self.guidance_channels + 1 + self.indicator_groups
        #: channels of the input volumes: ``[V_c, V_d, V_u]``, then the weight (if any)
        self.in_channels = self.refiner_in_channels + self.weight_channels
        self.refiner = refiner_factory(self.refiner_in_channels)
        self.prior_channels = 4 if self.guidance_prior else 0
        #: channels the heads read: the refiner's output, then the prior's (if any)
        self.head_channels = int(self.refiner.out_channels) + self.prior_channels  # type: ignore[arg-type]
        #: the prior of the observed voxels and their indicator ride along in ``V_psi`` (not
        #: the inputs): the gate's prior between voxel centres (:func:`observed_prior`)
        self.observed_channels = self.prior_channels + 1 if self.weight_channels else 0
        #: channels of ``V_psi``: the heads' channels, then the weight and the observed prior
        #: (if any)
        self.field_channels = self.head_channels + self.weight_channels + self.observed_channels
        if self.guidance_prior:
            self.heads = heads_factory(self.head_channels, self.feature_dim, True)
        else:
            self.heads = heads_factory(self.head_channels, self.feature_dim)
        self.renderer = renderer

    def input_volumes(
        self, rgb: Tensor, depth: Tensor, k: Tensor, pose: Tensor, grid: VoxelGrid
    ) -> Tensor:
        """``[V_c, V_d, V_u]`` as ``(1, in_channels, X, Y, Z)`` from ``M`` reference frames.

        Args:
            rgb: ``(M, 3, H, W)`` float images in ``[0, 1]``.
            depth: ``(M, H, W)`` depth in metres (0 = none).
            k: ``(M, 3, 3)`` intrinsics of the ``W x H`` images.
            pose: ``(M, 4, 4)`` camera-to-world.
            grid: the voxel grid.
        """
        size = (rgb.shape[-1], rgb.shape[-2])
        cams = frame_cameras(k, pose, size)
        return self.volumes_from_features(self.encode(rgb), rgb, depth, cams, grid)[0]

    def volumes_from_features(
        self, feats: Tensor, rgb: Tensor, depth: Tensor, cams: list[Camera], grid: VoxelGrid
    ) -> tuple[Tensor, Tensor]:
        """The input volumes ``(1, in_channels, X, Y, Z)`` of :meth:`input_volumes` from the
        frames' encoder features ``(M, C, h, w)``, and the feature observation count
        ``(X, Y, Z)``."""
        from uniffield.fusion.features import uncertainty_indicators

        mean, var, count = backproject(feats, cams, grid, self.depth_min, self.depth_max)
        parts = [mean, uncertainty_indicators(count, var, self.indicator_groups)]
        if self.depth_guidance:
            trunc, dmax = self.truncation, self.depth_max
            guide = fuse_depth(
                rgb,
                depth,
                cams,
                grid,
                trunc,
                dmax,
                self.guidance_prior,
                self.unobserved_tsdf,
                self.occluded_tsdf,
                count > 0,
                weight=bool(self.weight_channels),
            ).to(mean.device)
            parts.insert(1, guide[: self.guidance_channels])
            parts.append(guide[self.guidance_channels :])
        return torch.cat(parts, dim=0)[None], count

    def encode(self, rgb: Tensor) -> Tensor:
        """The encoder's feature maps of ``(M, 3, H, W)`` images, seen at :attr:`image_size`."""
        return self.encoder(resize_images(rgb, self.image_size))

    def field(self, v_psi: Tensor, grid: VoxelGrid) -> FieldFn:
        """The continuous field of ``V_psi`` ``(1, C, X, Y, Z)``: world points ``(P, 3)`` to the
        heads' outputs; outside the grid the TSDF is +1 (free, no density).

        The composition of :meth:`field_features` (trilinear samples of ``V_psi``) and
        :meth:`decode` (the heads)."""
        features = self.field_features(v_psi, grid)

        def fn(points: Tensor) -> dict[str, Tensor]:
            z, inside = features(points)
            return self.decode(z, inside)

        return fn

    def field_features(
        self, v_psi: Tensor, grid: VoxelGrid
    ) -> Callable[[Tensor], tuple[Tensor, Tensor]]:
        """The unified features of ``V_psi`` ``(1, C, X, Y, Z)`` as a function of world points.

        Returns:
            ``fn(points (P, 3)) -> (z (P, C), inside (P,) bool)``: the trilinear interpolation of
            ``V_psi`` at the points (voxel centres at ``grid.lower + (i + 0.5) * voxel_size``)
            and whether each point lies inside the box of the voxel centres; ``z`` is 0 outside.
            ``C = field_channels``; with a prior, :meth:`prior_of` and :meth:`weight_of` pick the
            fused ``[tsdf, r, g, b]`` and the fusion weight out of ``z``.
        """
        from uniffield.networks.sampling import sample_volume

        lower = torch.as_tensor(grid.lower, dtype=v_psi.dtype, device=v_psi.device)

        def fn(points: Tensor) -> tuple[Tensor, Tensor]:
            idx = (points.to(v_psi.dtype) - lower) / grid.voxel_size - 0.5
            s = sample_volume(v_psi, idx[None])
            return s.values[0], s.valid[0]

        return fn

    def prior_of(self, z: Tensor) -> Tensor | None:
        """The ``(P, 4)`` fused ``[tsdf, r, g, b]`` channels of features ``z``, or ``None``."""
        n, end = self.prior_channels, self.head_channels
        return z[:, end - n : end] if n else None

    def weight_of(self, z: Tensor) -> Tensor | None:
        """The ``(P, 1)`` fusion weight channel of features ``z``, or ``None``."""
        return z[:, self.head_channels : self.head_channels + 1] if self.weight_channels else None

    def observed_of(self, z: Tensor) -> Tensor | None:
        """The ``(P, 5)`` observed prior of features ``z``: the fused ``[tsdf, r, g, b]`` times
        the observed indicator ``W > 0``, then the indicator (each interpolated as such), or
        ``None``."""
        if not self.observed_channels:
            return None
        first = self.head_channels + self.weight_channels
        return z[:, first : first + self.observed_channels]

    def _prior(self, z: Tensor) -> dict[str, Tensor] | None:
        raw = self.prior_of(z)
        return prior_logits(raw) if raw is not None else None

    def _gate(self, out: dict[str, Tensor], z: Tensor) -> dict[str, Tensor]:
        prior, weight = self.prior_of(z), self.weight_of(z)
        gated = self.prior_weight is not None or self.prior_weight_rgb is not None
        if not gated or prior is None or weight is None:
            return out
        prior = observed_prior(prior, self.observed_of(z))
        return gate_outputs(out, prior, weight, self.prior_weight, self.prior_weight_rgb)

    def decode(
        self, z: Tensor, inside: Tensor | None = None, outputs: Collection[str] | None = None
    ) -> dict[str, Tensor]:
        """The heads' outputs for unified features ``z`` ``(P, C)`` (see :meth:`field`).

        Args:
            z: ``(P, field_channels)`` features, e.g. from :meth:`field_features` or composited
                along rays; the heads read the first ``head_channels``, whose last
                ``prior_channels`` are the ``[tsdf, r, g, b]`` prior, turned into the heads'
                pre-activation priors with :func:`prior_logits`; the fusion weight after them
                feeds the gate (:func:`gate_outputs`, with ``prior_weight``).
            inside: optional ``(P,)`` bool; the TSDF is +1 where it is ``False`` (outside the
                grid: free space).
            outputs: optional heads to run (``"rgb"``, ``"feature"``; the TSDF always runs),
                for heads that support it (:class:`~uniffield.networks.heads.FieldHeads`).

        Returns:
            ``rgb`` (P, 3), ``rgb_logvar`` (P, 1), ``feature`` (P, D) and ``feature_logvar``
            (P, 1) when the model has a feature head, ``tsdf`` (P, 1), ``tsdf_logvar`` (P, 1).
        """
        from uniffield.networks.heads import FieldHeads

        zh = z[:, : self.head_channels]
        if outputs is not None and isinstance(self.heads, FieldHeads):
            raw = self.heads(zh, self._prior(z), outputs={*outputs, "tsdf"})
        else:
            raw = self.heads(zh, self._prior(z))
        out = self._gate({k: v for k, v in raw.items() if v is not None}, z)
        if inside is not None:
            keep = inside.reshape(-1, 1)
            out["tsdf"] = torch.where(keep, out["tsdf"], torch.ones_like(out["tsdf"]))
        return out

    def decode_tsdf(self, z: Tensor, inside: Tensor | None = None) -> Tensor:
        """The TSDF ``(P, 1)`` of :meth:`decode` from the TSDF head alone (cheap).

        Equal to ``decode(z, inside)["tsdf"]``; heads without a separate ``tsdf`` head
        (plugins) fall back to the full :meth:`decode`.
        """
        head = getattr(self.heads, "tsdf", None)
        if not isinstance(head, nn.Module):
            return self.decode(z, inside)["tsdf"]
        prior = self._prior(z)
        tsdf_prior = prior["tsdf"] if prior is not None else None
        tsdf, logvar = head(z[:, : self.head_channels], tsdf_prior)
        tsdf = self._gate({"tsdf": tsdf, "tsdf_logvar": logvar}, z)["tsdf"]
        if inside is not None:
            tsdf = torch.where(inside.reshape(-1, 1), tsdf, torch.ones_like(tsdf))
        return tsdf

    def forward(
        self, rgb: Tensor, depth: Tensor, k: Tensor, pose: Tensor, grid: VoxelGrid
    ) -> Tensor:
        """``V_psi`` ``(1, C, X, Y, Z)`` from reference frames (see :meth:`input_volumes`);
        ``C = field_channels`` (the refiner's output, then the fused prior channels, the
        fusion weight and the observed prior with its indicator, if any)."""
        return self.refine(self.input_volumes(rgb, depth, k, pose, grid))

    def refine(self, inputs: Tensor) -> Tensor:
        """``V_psi`` from the input volumes ``(1, in_channels, X, Y, Z)``."""
        out = self.refiner(inputs[:, : self.refiner_in_channels])
        if self.prior_channels:
            c = int(self.encoder.out_channels)  # type: ignore[arg-type]
            prior = inputs[:, c : c + self.prior_channels]
            ride = [prior]
            if self.weight_channels:
                weight = inputs[:, self.refiner_in_channels :]
                ride += [weight, observed_volumes(prior, weight, dim=1)]
            out = torch.cat([out, *ride], dim=1)
        return out


def build_model(cfg: Any, feature_dim: int, registries: Any = None) -> UniFFieldModel:
    """The model a training config describes (``encoder``, ``refiner``, ``head``, ``renderer``
    groups and the ``model`` keys), its components built by ``registries`` (default: the
    process-wide ones of :func:`uniffield.plugins.registries`, first-party and plugins)."""
    from uniffield.errors import ConfigError

    if registries is None:
        from uniffield import plugins

        registries = plugins.registries()
    regs = registries
    encoder = regs.build("encoder", cfg["encoder"])
    renderer = regs.build("renderer", cfg["renderer"])
    if encoder is None or renderer is None:
        raise ConfigError("the learned field needs an encoder and a renderer (not 'none')")
    m = cfg["model"]
    return UniFFieldModel(
        encoder,
        lambda c: regs.build("refiner", cfg["refiner"], in_channels=c),
        lambda c, d, residual=False: regs.build(
            "head", cfg["head"], in_dim=c, feature_dim=d, **({"residual": True} if residual else {})
        ),
        renderer,
        feature_dim=feature_dim,
        depth_guidance=bool(m["depth_guidance"]),
        guidance_prior=bool(m.get("guidance_prior", False)),
        truncation=float(m["truncation"]),
        depth_min=float(m["depth_min"]),
        depth_max=float(m["depth_max"]),
        indicator_groups=int(m["indicator_groups"]),
        unobserved_tsdf=float(m.get("unobserved_tsdf", 1.0)),
        occluded_tsdf=None if m.get("occluded_tsdf") is None else float(m["occluded_tsdf"]),
        image_size=resolve_image_size(m.get("image_size")),
        prior_weight=_optional_float(m.get("prior_weight")),
        prior_weight_rgb=_optional_float(_rgb_gate(m)),
    )


def _rgb_gate(m: Any) -> Any:
    """``model.prior_weight_rgb``: ``same`` (and checkpoints from before the key, which gated
    the colour with ``prior_weight``) follows ``prior_weight``."""
    value = m.get("prior_weight_rgb", "same")
    return m.get("prior_weight") if value == "same" else value


def _optional_float(value: Any) -> float | None:
    return None if value is None else float(value)
