"""A small ResNet with a feature-pyramid top-down pathway (Atlas uses ResNet50-FPN at stride 4).

Written without torchvision: a 3x3 stride-2 stem, then ``len(layers)`` stages of ResNet basic
blocks, each stage halving the resolution and doubling the width (capped at ``8 * width``).
The FPN adds 1x1 lateral projections of every level from the deepest down to the output
stride, each coarser map up-sampled (nearest) onto the next finer one, and a 3x3 conv on the
result. Weights are random until trained; a user's weights load from a local file with
``torch.load(path, weights_only=True)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from uniffield.errors import ConfigError, InputError


class BasicBlock(nn.Module):
    """The ResNet basic block: two 3x3 conv-BN, a shortcut (1x1 conv-BN when the shape changes).

    Shapes: ``(B, C_in, H, W)`` to ``(B, C_out, ceil(H/stride), ceil(W/stride))``.
    """

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(
                nn.Conv2d(c_in, c_out, 1, stride=stride, bias=False), nn.BatchNorm2d(c_out)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


class ResNetFPN(nn.Module):
    """A ResNet (basic blocks) + FPN image encoder.

    Args:
        out_channels: feature channels ``C``.
        stride: output stride ``s``, one of the pyramid's strides ``2, 4, ..., 2**(len(layers)+1)``
            (the stem is at 2, stage ``i`` at ``2**(i + 2)``).
        layers: basic blocks per stage.
        width: channels of the stem and the first stage (doubling per stage, capped at 8x).
        fpn_channels: channels of the top-down pathway (default: ``out_channels``).
        weights: optional path of a state dict saved with ``torch.save(model.state_dict())``.

    Shapes: ``(B, 3, H, W)`` float in ``[0, 1]`` (normalised inside with the ImageNet mean and
    std) to ``(B, C, ceil(H/s), ceil(W/s))``.
    """

    mean: torch.Tensor
    std: torch.Tensor

    def __init__(
        self,
        out_channels: int = 32,
        stride: int = 4,
        layers: Sequence[int] = (2, 2, 2),
        width: int = 32,
        fpn_channels: int | None = None,
        weights: str | None = None,
    ) -> None:
        super().__init__()
        layers = [int(n) for n in layers]
        if out_channels < 1 or width < 1 or not layers or min(layers) < 1:
            raise ConfigError(
                "encoder: out_channels and width must be >= 1 and layers a non-empty list of "
                f"block counts >= 1, got {out_channels}, {width}, {layers}"
            )
        strides = [2 ** (i + 1) for i in range(len(layers) + 1)]  # stem, then each stage
        if stride not in strides:
            raise ConfigError(
                f"encoder.stride must be one of {strides} for {len(layers)} stages, got {stride}"
            )
        self.out_channels = int(out_channels)
        self.stride = int(stride)
        fpn = int(fpn_channels or out_channels)
        self.stem = nn.Sequential(
            nn.Conv2d(3, width, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(width),
            nn.ReLU(inplace=True),
        )
        self.stages = nn.ModuleList()
        chans = [width]
        c = width
        for n in layers:
            c_next = min(c * 2, width * 8) if self.stages else width
            blocks = [BasicBlock(c, c_next, 2)] + [BasicBlock(c_next, c_next) for _ in range(n - 1)]
            self.stages.append(nn.Sequential(*blocks))
            chans.append(c_next)
            c = c_next
        self._first = strides.index(stride)  # the finest pyramid level used
        self.lateral = nn.ModuleList(nn.Conv2d(ch, fpn, 1) for ch in chans[self._first :])
        self.smooth = nn.Conv2d(fpn, out_channels, 3, padding=1)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        if weights:
            self.load_weights(weights)

    def load_weights(self, path: str | Path) -> None:
        """Load a state dict saved with ``torch.save(model.state_dict(), path)``."""
        from uniffield.networks.unet3d import load_state_file

        load_state_file(self, path, "encoder")

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode images.

        Args:
            images: ``(B, 3, H, W)`` float in ``[0, 1]``.

        Returns:
            ``(B, out_channels, ceil(H/stride), ceil(W/stride))``.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise InputError(f"encoder: expected images (B, 3, H, W), got {tuple(images.shape)}")
        x = self.stem((images - self.mean) / self.std)
        levels = [x]
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        levels = levels[self._first :]
        y = self.lateral[-1](levels[-1])
        for lat, feat in zip(reversed(self.lateral[:-1]), reversed(levels[:-1])):
            y = lat(feat) + F.interpolate(y, size=feat.shape[-2:], mode="nearest")
        return self.smooth(y)
