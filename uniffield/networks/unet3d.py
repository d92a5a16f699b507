"""The 3D refiner: a small 3D U-Net from the fused volumes ``[V_c, V_d, V_u]`` to ``V_psi``.

Architecture (``depth = D`` down-sampling levels, ``c_l = base_channels * 2**l``)::

    level 0:   Conv3d-Norm-ReLU (C_in -> c_0), Conv3d-Norm-ReLU (c_0 -> c_0), Dropout3d
    level l:   Conv3d stride 2 -Norm-ReLU (c_{l-1} -> c_l), Conv3d-Norm-ReLU (c_l -> c_l), Dropout3d
    up l:      up-sample x2 (trilinear, or a 2x2x2 transposed conv to c_l), concatenate the
               level-l skip, Conv3d-Norm-ReLU (-> c_l), Conv3d-Norm-ReLU (c_l -> c_l), Dropout3d
    head:      Conv3d 1x1x1 (c_0 -> C_out), linear

All convolutions are 3x3x3 with zero padding 1. Volumes whose sizes are not multiples of
``2**D`` are zero-padded on the high side of each axis and cropped back, so the stride-2 grids
stay anchored at voxel 0 whatever the size.

Weights are random until trained; :func:`enable_mc_dropout` switches only the dropout layers to
training mode, so Monte-Carlo dropout reuses the trained weights and frozen batch statistics.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from uniffield.errors import ConfigError, InputError

NORMS = ("batch", "instance", "group", "none")
UPSAMPLES = ("trilinear", "transpose")


def _norm(kind: str, channels: int) -> nn.Module:
    if kind == "batch":
        return nn.BatchNorm3d(channels)
    if kind == "instance":
        return nn.InstanceNorm3d(channels, affine=True)
    if kind == "group":
        groups = next(g for g in (8, 4, 2, 1) if channels % g == 0)
        return nn.GroupNorm(groups, channels)
    return nn.Identity()


def _conv(c_in: int, c_out: int, norm: str, stride: int = 1) -> nn.Sequential:
    """Conv3d(3x3x3, padding 1)-Norm-ReLU; the conv has a bias only when there is no norm."""
    return nn.Sequential(
        nn.Conv3d(c_in, c_out, 3, stride=stride, padding=1, bias=norm == "none"),
        _norm(norm, c_out),
        nn.ReLU(inplace=True),
    )


def _stage(c_in: int, c_out: int, norm: str, dropout: float, stride: int = 1) -> nn.Sequential:
    """Two Conv3d-Norm-ReLU blocks (the first with ``stride``), then Dropout3d."""
    return nn.Sequential(
        _conv(c_in, c_out, norm, stride),
        _conv(c_out, c_out, norm),
        nn.Dropout3d(dropout),
    )


def receptive_interval(depth: int, upsample: str = "trilinear") -> tuple[int, int]:
    """The offsets ``[lo, hi]`` (input voxels, per axis) an output voxel of :class:`UNet3D` sees.

    Output voxel ``o`` depends only on input voxels ``o + d`` with ``lo <= d <= hi`` along each
    axis, whatever the phase of ``o`` with respect to the stride-2 grids. A level-``l`` voxel
    ``i`` sits at input voxel ``i * 2**l``; its dependency interval, relative to that position,
    grows as follows (``j = 2**l``):

    - 3x3x3 conv, stride 1, at level ``l``: ``[lo - j, hi + j]``;
    - 3x3x3 conv, stride 2, from level ``l`` to ``l + 1``: ``[lo - j, hi + j]`` (level ``l + 1``
      voxel ``i`` reads level-``l`` voxels ``2i - 1 .. 2i + 1``);
    - trilinear x2 up-sampling (``align_corners=False``) from level ``l + 1`` to ``l``: an even
      fine voxel reads coarse voxels at offsets ``-2j, 0``, an odd one ``-j, +j``, so
      ``[lo - 2j, hi + j]``;
    - 2x2x2 transposed conv, stride 2: fine voxel ``2i`` or ``2i + 1`` reads coarse voxel ``i``,
      so ``[lo - j, hi]``;
    - skip concatenation: the union (the deep path's interval contains the skip's);
    - 1x1x1 convs and point-wise layers: unchanged.

    The zero padding to a multiple of ``2**depth`` adds constants only, so it does not widen the
    interval. Norms with global statistics (instance, group) make every output depend on every
    input; see :attr:`UNet3D.local`.

    Args:
        depth: number of stride-2 down-sampling levels.
        upsample: ``"trilinear"`` or ``"transpose"``.

    Returns:
        ``(lo, hi)`` with ``lo <= 0 <= hi``.
    """
    lo = hi = 0
    for level in range(depth + 1):  # encoder: two convs per level, the first strided for l > 0
        j_in = 2 ** max(level - 1, 0)
        lo, hi = lo - j_in, hi + j_in  # first conv (stride 2 reads at the finer level's step)
        lo, hi = lo - 2**level, hi + 2**level  # second conv
    for level in reversed(range(depth)):  # decoder: up-sample from level + 1, then two convs
        j = 2**level
        lo, hi = (lo - 2 * j, hi + j) if upsample == "trilinear" else (lo - j, hi)
        lo, hi = lo - 2 * j, hi + 2 * j
    return lo, hi


class UNet3D(nn.Module):
    """A 3D U-Net refiner: ``(B, C_in, X, Y, Z)`` to ``(B, C_out, X, Y, Z)``.

    Args:
        in_channels: input channels ``C_in`` (the concatenated ``[V_c, V_d, V_u]``; set at run
            time by the model).
        out_channels: output channels ``C_out``, the unified feature dimension of ``V_psi``.
        base_channels: channels at full resolution, doubled at each level.
        depth: number of stride-2 down-sampling levels (0 gives a plain conv stack).
        dropout: ``Dropout3d`` probability after every stage (0 disables it; MC dropout needs
            it > 0 at training time).
        norm: ``"batch"``, ``"instance"``, ``"group"`` or ``"none"``.
        upsample: ``"trilinear"`` (interpolation, then the stage's convs) or ``"transpose"``
            (a learned 2x2x2 transposed conv).
        weights: optional path of a state dict saved with ``torch.save(model.state_dict())``.

    Attributes:
        receptive_field: the extent, in voxels along each axis, of the input window an output
            voxel depends on (``hi - lo + 1`` of :func:`receptive_interval`).
        receptive_radius: ``max(-lo, hi)``: a chunk refined with this many voxels of halo on
            every side, and its origin on a multiple of :attr:`multiple_of`, gives exactly the
            full-volume result in its interior (with ``norm`` "batch" in eval mode, or "none").
        multiple_of: ``2**depth``; other sizes are padded internally.
        local: whether outputs depend only on the receptive field (False for instance and group
            norm, whose statistics span the whole volume; also False for batch norm in training
            mode, which this flag does not track).

    Shapes: ``(B, C_in, X, Y, Z)`` float to ``(B, C_out, X, Y, Z)``, any ``X, Y, Z >= 1``.

    >>> net = UNet3D(in_channels=5, out_channels=8, base_channels=4, depth=2).eval()
    >>> net(torch.zeros(1, 5, 13, 10, 7)).shape
    torch.Size([1, 8, 13, 10, 7])
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int = 16,
        base_channels: int = 16,
        depth: int = 2,
        dropout: float = 0.0,
        norm: str = "batch",
        upsample: str = "trilinear",
        weights: str | None = None,
    ) -> None:
        super().__init__()
        if in_channels < 1 or out_channels < 1 or base_channels < 1:
            raise ConfigError(
                "refiner: in_channels, out_channels and base_channels must be >= 1, got "
                f"{in_channels}, {out_channels}, {base_channels}"
            )
        if depth < 0:
            raise ConfigError(f"refiner.depth must be >= 0, got {depth}")
        if not 0.0 <= dropout < 1.0:
            raise ConfigError(f"refiner.dropout must be in [0, 1), got {dropout}")
        if norm not in NORMS:
            raise ConfigError(f"refiner.norm must be one of {list(NORMS)}, got {norm!r}")
        if upsample not in UPSAMPLES:
            raise ConfigError(
                f"refiner.upsample must be one of {list(UPSAMPLES)}, got {upsample!r}"
            )
        self.in_channels = int(in_channels)
        self.out_channels = int(out_channels)
        self.depth = int(depth)
        self.norm = norm
        self.upsample = upsample
        self.multiple_of = 2**self.depth
        self.local = norm in ("batch", "none")
        lo, hi = receptive_interval(self.depth, upsample)
        self.receptive_field = hi - lo + 1
        self.receptive_radius = max(-lo, hi)

        ch = [base_channels * 2**level for level in range(self.depth + 1)]
        self.down = nn.ModuleList([_stage(in_channels, ch[0], norm, dropout)])
        for level in range(1, self.depth + 1):
            self.down.append(_stage(ch[level - 1], ch[level], norm, dropout, stride=2))
        self.up = nn.ModuleList()
        self.dec = nn.ModuleList()
        for level in reversed(range(self.depth)):
            if upsample == "transpose":
                self.up.append(nn.ConvTranspose3d(ch[level + 1], ch[level], 2, stride=2))
                c_cat = 2 * ch[level]
            else:
                self.up.append(nn.Upsample(scale_factor=2, mode="trilinear", align_corners=False))
                c_cat = ch[level + 1] + ch[level]
            self.dec.append(_stage(c_cat, ch[level], norm, dropout))
        self.out = nn.Conv3d(ch[0], out_channels, 1)
        if weights:
            self.load_weights(weights)

    def load_weights(self, path: str | Path) -> None:
        """Load a state dict saved with ``torch.save(model.state_dict(), path)``."""
        load_state_file(self, path, "refiner")

    def forward(self, volume: torch.Tensor) -> torch.Tensor:
        """Refine a volume.

        Args:
            volume: ``(B, C_in, X, Y, Z)`` float.

        Returns:
            ``(B, C_out, X, Y, Z)``.
        """
        if volume.ndim != 5 or volume.shape[1] != self.in_channels:
            raise InputError(
                f"refiner: expected a volume (B, {self.in_channels}, X, Y, Z), "
                f"got {tuple(volume.shape)}"
            )
        size = volume.shape[2:]
        m = self.multiple_of
        pad = [(-s) % m for s in size]
        x = volume
        if any(pad):  # F.pad lists the last axis first: (Z_lo, Z_hi, Y_lo, Y_hi, X_lo, X_hi)
            x = F.pad(x, (0, pad[2], 0, pad[1], 0, pad[0]))
        skips = []
        for stage in self.down:
            x = stage(x)
            skips.append(x)
        skips.pop()  # the deepest level feeds the decoder directly
        for up, dec in zip(self.up, self.dec):
            x = dec(torch.cat([up(x), skips.pop()], dim=1))
        x = self.out(x)
        return x[:, :, : size[0], : size[1], : size[2]]


def enable_mc_dropout(module: nn.Module) -> int:
    """Put only the dropout layers of ``module`` in training mode (Monte-Carlo dropout).

    Call it after ``module.eval()``: batch norm keeps its running statistics and every other
    layer stays deterministic, while each forward pass draws a new dropout mask.

    Args:
        module: any module; its dropout layers (``nn.Dropout``, ``nn.Dropout1d/2d/3d``,
            ``nn.AlphaDropout``...) are switched.

    Returns:
        The number of dropout layers switched to training mode (with ``p > 0`` or not).
    """
    n = 0
    for m in module.modules():
        if isinstance(m, nn.modules.dropout._DropoutNd):
            m.train()
            n += 1
    return n


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def load_state_file(module: nn.Module, path: str | Path, kind: str) -> None:
    """Load a state dict file into ``module`` with ``torch.load(weights_only=True)``, strictly.

    Args:
        module: the module to fill.
        path: a file written by ``torch.save(module.state_dict(), path)``.
        kind: the component kind, named in error messages (``"refiner"``, ``"encoder"``...).

    Raises:
        InputError: the file is missing, not a state dict, or its keys or shapes do not match.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{kind}.weights: {p} not found")
    state = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(state, dict):
        raise InputError(
            f"{kind}.weights {p}: expected a state dict (torch.save(model.state_dict())), "
            f"got {type(state).__name__}"
        )
    try:
        missing, unexpected = module.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shape mismatches
        raise InputError(f"{kind}.weights {p}: {e}") from None
    if missing or unexpected:
        raise InputError(f"{kind}.weights {p}: missing keys {missing}, unexpected {unexpected}")
