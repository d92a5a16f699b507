"""The teacher's features fused onto the observed surface: what the field's semantic answers
start from, as its colour and TSDF start from the fused ones.

A generalisable field predicts semantic features from its own image encoder; on a small CPU
encoder those features are little more than the scene's average embedding (measured in
issue 14: top-1 query success 21 % against 84 % for the teacher's own features back-projected).
When the teacher runs at inference (a user's MaskCLIP or DINO ONNX file, or the synthetic
label teacher), :class:`TeacherFusion` fuses its dense features into the field, classically:

- every ``stride``-th valid depth pixel of a frame is lifted to its world point and takes the
  teacher's feature where that point projects into the colour image (the feature map resized
  to the colour image by the teacher's own ``upsample``, at ``1 / stride`` resolution);
- the points land in the voxels of a grid ``subdivide`` times finer than the field's; each such
  voxel keeps the running sum of its features, their count and the sum of their squared
  norms, stored sparsely (only voxels a depth point reached: memory grows with the observed
  surface, not the box);
- at a query point the fused feature is the trilinear interpolation of the voxel means over
  the observed neighbours; the field's answer is the blend
  ``normalize(a * fused + (1 - a) * learned)`` with ``a = n / (n + prior_count)`` (``n`` the
  interpolated count; ``prior_count = 0``, the default, gives ``a = 1`` wherever ``n > 0``):
  the fused teacher where the surface was seen, the network's prediction where it was not
  (completion). The feature log-variance is that of the blend of the two
  independent estimates, ``log(a^2 var_fused + (1 - a)^2 var_learned)``, with ``var_fused`` the
  per-channel variance of the features that met in the voxel (views that disagree, patches
  that mix objects at a boundary).

The state is four tensors (:meth:`TeacherFusion.tensors`) that field files store beside the
running statistics; a loaded field answers queries without the teacher, and integrating more
frames into it needs the teacher again (:meth:`FeatureField.attach_teacher`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import InputError
from uniffield.fusion.features import voxel_coords
from uniffield.fusion.tsdf import linear_index
from uniffield.types import RGBDFrame, VoxelGrid

#: points per frame the automatic stride aims at (160x120 frames: every pixel)
DEFAULT_MAX_POINTS = 20000
#: tensors of the state, in :meth:`TeacherFusion.tensors` order
STATE = ("keys", "sums", "counts", "sumsq")


def subdivision(field_voxel: float, voxel_size: Any) -> int:
    """How many fusion voxels of edge ``voxel_size`` (metres) fit along a field voxel of
    ``field_voxel``.

    Raises:
        InputError: a size that is not positive, is larger than the field's voxel, or does not
            divide it (within 1 %).
    """
    try:
        size = float(voxel_size)
    except (TypeError, ValueError):
        size = float("nan")
    n = round(field_voxel / size) if size > 0 else 0
    if not size > 0 or n < 1 or abs(field_voxel / n - size) > 0.01 * size:
        raise InputError(
            f"teacher fusion: voxel_size must be a positive size in metres that divides the "
            f"field's {field_voxel:g} m voxel (e.g. {field_voxel / 2:g}, {field_voxel / 4:g}), "
            f"got {voxel_size!r}"
        )
    return n


def auto_stride(height: int, width: int, max_points: int = DEFAULT_MAX_POINTS) -> int:
    """The pixel step that leaves at most about ``max_points`` of a ``height x width`` image."""
    return max(1, math.ceil(math.sqrt(height * width / max(1, int(max_points)))))


def teacher_map(teacher: Any, frame: RGBDFrame, stride: int) -> np.ndarray:
    """The teacher's ``(D, h, w)`` features of ``frame`` at ``1 / stride`` of the colour
    image's resolution, ``(h, w) = (ceil(H / stride), ceil(W / stride))``: the teacher's own
    ``upsample`` (its patch layout) to that size, or, for a teacher whose ``upsample`` only
    takes the image's own size (the label teacher's exact patch layout), to the image size and
    then every ``stride``-th pixel (tile centres); bilinear without an ``upsample``.

    Raises:
        InputError: features that are not ``(teacher.dim, h, w)`` finite values.
    """
    feats = np.asarray(teacher.features(frame), np.float32)
    dim = int(getattr(teacher, "dim", feats.shape[0] if feats.ndim == 3 else -1))
    who = f"{type(teacher).__name__}.features({frame.frame_id or 'frame'})"
    if feats.ndim != 3 or feats.shape[0] != dim:
        raise InputError(f"{who} returned shape {feats.shape}, expected ({dim}, h, w)")
    if not np.isfinite(feats).all():
        raise InputError(f"{who} returned non-finite values")
    height, width = frame.rgb.shape[:2]
    size = (math.ceil(height / stride), math.ceil(width / stride))
    up = getattr(teacher, "upsample", None)
    if up is None:
        from uniffield.teachers.label_embedding import upsample_features

        return upsample_features(feats, size, "bilinear")
    if stride > 1:
        try:
            return np.asarray(up(feats, size), np.float32)
        except InputError:
            pass  # an upsample bound to the image size: take tile centres of the full map
    off = (stride - 1) // 2
    full = np.asarray(up(feats, (height, width)), np.float32)
    return np.ascontiguousarray(full[:, off::stride, off::stride][:, : size[0], : size[1]])


def frame_feature_points(
    frame: RGBDFrame, teacher: Any, stride: int | None = None
) -> tuple[Tensor, Tensor]:
    """The world points of every ``stride``-th valid depth pixel of ``frame`` and the teacher's
    feature where each projects into the colour image.

    Args:
        frame: a posed RGB-D frame.
        teacher: the teacher (``dim``, ``features(frame) -> (D, h, w)``, optionally
            ``upsample``).
        stride: pixel step; ``None``: :func:`auto_stride` of the depth image.

    Returns:
        ``(points (N, 3) float64, features (N, D) float32)`` CPU tensors.
    """
    from uniffield.geometry.projection import backproject_depth, transform_points

    depth = torch.from_numpy(np.asarray(frame.depth, np.float64))
    h, w = depth.shape
    s = auto_stride(h, w) if stride is None else int(stride)
    if s < 1:
        raise InputError(f"teacher fusion: stride must be >= 1, got {stride}")
    k = torch.from_numpy(np.asarray(frame.camera.intrinsics, np.float64))
    cam = backproject_depth(depth, k, stride=s, offset=(s - 1) // 2)  # tile centres
    pose = torch.from_numpy(np.asarray(frame.camera.pose, np.float64))
    pts = transform_points(cam, pose)
    # the colour pixel of each point (same pose, the colour camera's intrinsics)
    cc = frame.color_camera
    kc = np.asarray(cc.intrinsics, np.float64)
    z = cam[:, 2].numpy()
    u = kc[0, 0] * cam[:, 0].numpy() / z + kc[0, 2]
    v = kc[1, 1] * cam[:, 1].numpy() / z + kc[1, 2]
    fmap = teacher_map(teacher, frame, s)
    fh, fw = fmap.shape[1:]
    col = np.clip(np.floor((u + 0.5) / s), 0, fw - 1).astype(np.int64)  # tile of the pixel
    row = np.clip(np.floor((v + 0.5) / s), 0, fh - 1).astype(np.int64)
    feats = torch.from_numpy(np.ascontiguousarray(fmap[:, row, col].T))
    return pts, feats


class TeacherFusion:
    """A teacher's dense features fused onto the observed surface (see the module docstring).

    Args:
        grid: the field's voxel grid; the fusion's voxels are ``subdivide`` times finer.
        dim: feature channels (the teacher's ``dim``).
        teacher: the teacher; ``None`` for a loaded state (queries only).
        subdivide: fusion voxels per field voxel edge (2: 4 cm under an 8 cm field).
        voxel_size: the fusion voxel's edge, metres, instead of ``subdivide`` (``None``: by
            ``subdivide``): the same metric size under fields of any voxel size; it must divide
            the field's voxel (0.02 under 0.08 m: ``subdivide=4``; under 0.04 m: 2).
        prior_count: fused points that weigh as much as the network's prediction in the blend;
            0 (default): the fused feature wherever a fusion voxel next to the point holds one,
            the network's only where none does. Measured (issue 14, ``bench/query.py``, one
            scene): any weight of the shipped network's features lowers query success (top-1
            on names 75 % at 0, 70 % at 0.01, 65 % at 0.1), because they are close to the
            scene's average embedding.
        stride: pixel step of the frames' depth; ``None``: :func:`auto_stride`.
        device: torch device of the state.
    """

    def __init__(
        self,
        grid: VoxelGrid,
        dim: int,
        teacher: Any = None,
        *,
        subdivide: int = 2,
        prior_count: float = 0.0,
        stride: int | None = None,
        device: str | torch.device = "cpu",
        voxel_size: float | None = None,
    ) -> None:
        if voxel_size is not None:
            subdivide = subdivision(float(grid.voxel_size), voxel_size)
        if int(subdivide) < 1:
            raise InputError(f"teacher fusion: subdivide must be >= 1, got {subdivide}")
        if not float(prior_count) >= 0:
            raise InputError(f"teacher fusion: prior_count must be >= 0, got {prior_count}")
        if stride is not None and int(stride) < 1:
            raise InputError(f"teacher fusion: stride must be >= 1 or null, got {stride}")
        self.grid = grid
        self.dim = int(dim)
        self.teacher: Any = None
        if teacher is not None:
            self.set_teacher(teacher)
        self.subdivide = int(subdivide)
        self.prior_count = float(prior_count)
        self.stride = None if stride is None else int(stride)
        self.device = torch.device(device)
        self.voxel_size = float(grid.voxel_size) / self.subdivide
        self.dims = tuple(int(n) * self.subdivide for n in grid.dims)
        self.lower = torch.as_tensor(np.asarray(grid.lower, np.float64))
        #: sorted linear indices of the fusion voxels that hold features
        self.keys = torch.zeros(0, dtype=torch.long, device=self.device)
        self.sums = torch.zeros(0, self.dim, dtype=torch.float32, device=self.device)
        self.counts = torch.zeros(0, dtype=torch.float32, device=self.device)
        self.sumsq = torch.zeros(0, dtype=torch.float32, device=self.device)
        #: frames fused
        self.frames = 0

    def set_teacher(self, teacher: Any) -> None:
        """Fuse ``teacher``'s features from now on.

        Raises:
            InputError: a teacher whose ``dim`` is not the fusion's.
        """
        got = getattr(teacher, "dim", None)
        if got is None or int(got) != self.dim:
            raise InputError(
                f"teacher fusion: the teacher's features have {got if got is not None else '?'} "
                f"channels, the field's feature head {self.dim}"
            )
        self.teacher = teacher

    # ------------------------------------------------------------------ state
    def settings(self) -> dict[str, Any]:
        """What a field file keeps beside the tensors (:meth:`from_state`)."""
        return {
            "dim": self.dim,
            "subdivide": self.subdivide,
            "prior_count": self.prior_count,
            "stride": self.stride,
            "frames": self.frames,
        }

    def tensors(self) -> dict[str, Tensor]:
        """The state: ``keys`` (N,) long, ``sums`` (N, D), ``counts`` (N,), ``sumsq`` (N,)."""
        return {k: getattr(self, k) for k in STATE}

    @classmethod
    def from_state(
        cls,
        grid: VoxelGrid,
        settings: dict[str, Any],
        tensors: dict[str, Tensor],
        teacher: Any = None,
        device: str | torch.device = "cpu",
        where: str = "teacher fusion",
    ) -> TeacherFusion:
        """The fusion :meth:`settings` and :meth:`tensors` describe.

        Raises:
            InputError: naming ``where``, for missing or inconsistent tensors.
        """
        try:
            new = cls(
                grid,
                int(settings["dim"]),
                teacher,
                subdivide=int(settings["subdivide"]),
                prior_count=float(settings["prior_count"]),
                stride=settings.get("stride"),
                device=device,
            )
        except (KeyError, TypeError, ValueError) as e:
            raise InputError(f"{where}: bad teacher-fusion settings ({e})") from None
        missing = [k for k in STATE if k not in tensors]
        if missing:
            raise InputError(f"{where}: teacher-fusion tensors {missing} missing")
        keys, sums = tensors["keys"], tensors["sums"]
        n = keys.shape[0]
        shapes_ok = (
            keys.ndim == 1
            and tuple(sums.shape) == (n, new.dim)
            and tuple(tensors["counts"].shape) == (n,)
            and tuple(tensors["sumsq"].shape) == (n,)
        )
        if not shapes_ok:
            raise InputError(
                f"{where}: teacher-fusion tensors do not fit: keys {tuple(keys.shape)}, sums "
                f"{tuple(sums.shape)} (expected (N, {new.dim})), counts "
                f"{tuple(tensors['counts'].shape)}, sumsq {tuple(tensors['sumsq'].shape)}"
            )
        total = int(np.prod(new.dims))
        if n and (
            bool((keys[1:] <= keys[:-1]).any()) or int(keys[0]) < 0 or int(keys[-1]) >= total
        ):
            raise InputError(f"{where}: teacher-fusion keys are not sorted voxel indices")
        new.keys = keys.to(new.device, torch.long).clone()
        new.sums = sums.to(new.device, torch.float32).clone()
        new.counts = tensors["counts"].to(new.device, torch.float32).clone()
        new.sumsq = tensors["sumsq"].to(new.device, torch.float32).clone()
        new.frames = int(settings.get("frames", 0))
        return new

    def centres(self) -> Tensor:
        """``(N, 3)`` float64 world centres of the voxels that hold features (``keys`` order)."""
        ijk = voxel_coords(self.keys, self.dims).double()
        return self.lower.to(self.keys.device) + (ijk + 0.5) * self.voxel_size

    @property
    def memory_bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.tensors().values())

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    # ------------------------------------------------------------------ fusion
    @torch.no_grad()
    def integrate(self, frame: RGBDFrame) -> int:
        """Fuse one frame's teacher features; returns the number of points fused.

        Raises:
            InputError: without a teacher (a loaded field: attach one), or for teacher output
                of the wrong shape; the state is unchanged.
        """
        if self.teacher is None:
            raise InputError(
                "teacher fusion: this field's fused features came from a file without their "
                "teacher; call field.attach_teacher(teacher) before integrating more frames"
            )
        pts, feats = frame_feature_points(frame, self.teacher, self.stride)
        ijk = torch.floor((pts - self.lower) / self.voxel_size).long()
        inside = ((ijk >= 0) & (ijk < torch.tensor(self.dims))).all(dim=1)
        if not bool(inside.any()):
            self.frames += 1
            return 0
        lin = linear_index(ijk[inside], self.dims).to(self.device)
        f = feats[inside].to(self.device)
        keys, inv = torch.unique(torch.cat([self.keys, lin]), return_inverse=True)
        n_old = self.keys.shape[0]
        sums = torch.zeros(keys.shape[0], self.dim, device=self.device)
        counts = torch.zeros(keys.shape[0], device=self.device)
        sumsq = torch.zeros(keys.shape[0], device=self.device)
        old, new = inv[:n_old], inv[n_old:]
        sums.index_copy_(0, old, self.sums)
        counts.index_copy_(0, old, self.counts)
        sumsq.index_copy_(0, old, self.sumsq)
        sums.index_add_(0, new, f)
        counts.index_add_(0, new, torch.ones_like(lin, dtype=torch.float32))
        sumsq.index_add_(0, new, (f * f).sum(dim=1))
        self.keys, self.sums, self.counts, self.sumsq = keys, sums, counts, sumsq
        self.frames += 1
        return int(lin.shape[0])

    # ------------------------------------------------------------------ lookup
    @torch.no_grad()
    def lookup(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The fused feature at world points ``(P, 3)``: trilinear over the fusion voxels'
        centres that hold features (weights renormalised over them).

        Returns:
            ``(feature (P, D), count (P,), variance (P,))`` float32 on the points' device:
            the interpolated mean feature (0 where no neighbour holds one), the interpolated
            count of fused points (0 there) and the interpolated per-channel variance of the
            fused features.
        """
        dev = points.device
        p = points.detach().to(self.device, torch.float64)
        feat = torch.zeros(p.shape[0], self.dim, device=self.device)
        count = torch.zeros(p.shape[0], device=self.device)
        var = torch.zeros(p.shape[0], device=self.device)
        if len(self) == 0 or p.shape[0] == 0:
            return feat.to(dev), count.to(dev), var.to(dev)
        idx = (p - self.lower.to(self.device)) / self.voxel_size - 0.5
        base = torch.floor(idx).long()
        frac = (idx - base).float()
        dims = torch.tensor(self.dims, device=self.device)
        mean = self.sums / self.counts[:, None]
        v = ((self.sumsq / self.counts - (mean * mean).sum(dim=1)) / self.dim).clamp(min=0)
        wsum = torch.zeros(p.shape[0], device=self.device)
        corners = torch.tensor(
            [[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)], device=self.device
        )
        for off in corners:
            ijk = base + off
            w = torch.prod(torch.where(off.bool(), frac, 1 - frac), dim=1)
            ok = ((ijk >= 0) & (ijk < dims)).all(dim=1)
            lin = linear_index(ijk.clamp(min=0), self.dims)
            pos = torch.searchsorted(self.keys, lin).clamp(max=len(self) - 1)
            hit = ok & (self.keys[pos] == lin) & (w > 0)
            wh = torch.where(hit, w, torch.zeros_like(w))
            slot = torch.where(hit, pos, torch.zeros_like(pos))
            feat += wh[:, None] * mean[slot]
            count += wh * self.counts[slot]
            var += wh * v[slot]
            wsum += wh
        seen = wsum > 0
        norm = torch.where(seen, wsum, torch.ones_like(wsum))
        return (feat / norm[:, None]).to(dev), (count / norm).to(dev), (var / norm).to(dev)

    def blend(self, points: Tensor, out: dict[str, Tensor]) -> dict[str, Tensor]:
        """``out`` (the heads' outputs at ``points``) with ``feature`` and ``feature_logvar``
        blended with the fused teacher features (module docstring); other keys unchanged."""
        if "feature" not in out:
            return out
        learned = out["feature"]
        fused, n, var = self.lookup(points)
        if self.prior_count > 0:
            a = (n / (n + self.prior_count)).to(learned.dtype)[:, None]
        else:
            a = (n > 0).to(learned.dtype)[:, None]
        mix = a * fused.to(learned.dtype) + (1 - a) * learned
        mix = mix / mix.norm(dim=1, keepdim=True).clamp(min=1e-8)
        mix = torch.where(a > 0, mix, learned)  # where nothing was fused: the network's as is
        res = dict(out)
        res["feature"] = mix
        if "feature_logvar" in out:
            lv = out["feature_logvar"]
            total = a * a * var.to(lv.dtype)[:, None] + (1 - a) ** 2 * lv.exp()
            res["feature_logvar"] = torch.log(total.clamp(min=1e-12))
        return res
