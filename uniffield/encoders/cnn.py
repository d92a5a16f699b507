"""Small 2D CNN image encoders.

The weights are random until trained (issue: the learned field); a user's weights load from a
local file with ``torch.load(path, weights_only=True)``.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from uniffield.errors import ConfigError, InputError


def _block(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class CNNSmall(nn.Module):
    """A fast conv encoder: ``log2(stride)`` stride-2 stages, then a 1x1 projection.

    Args:
        out_channels: feature channels ``C``.
        stride: output stride ``s`` (a power of two, >= 1).
        width: channels of the first stage (doubling per stage, capped at 4x).
        weights: optional path of a state dict saved with ``torch.save(model.state_dict())``.

    Shapes: ``(B, 3, H, W)`` float in ``[0, 1]`` to ``(B, C, ceil(H/s), ceil(W/s))``.
    """

    def __init__(
        self, out_channels: int = 16, stride: int = 4, width: int = 16, weights: str | None = None
    ) -> None:
        super().__init__()
        if out_channels < 1 or width < 1:
            raise ConfigError(
                f"encoder: out_channels and width must be >= 1, got {out_channels}, {width}"
            )
        if stride < 1 or stride & (stride - 1):
            raise ConfigError(f"encoder.stride must be a power of two, got {stride}")
        self.out_channels = int(out_channels)
        self.stride = int(stride)
        layers: list[nn.Module] = [_block(3, width, 1)]
        c = width
        for _ in range(stride.bit_length() - 1):
            c_next = min(c * 2, width * 4)
            layers.append(_block(c, c_next, 2))
            c = c_next
        layers.append(nn.Conv2d(c, out_channels, 1))
        self.net = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        if weights:
            self.load_weights(weights)

    def load_weights(self, path: str | Path) -> None:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"encoder.weights: {p} not found")
        state = torch.load(p, map_location="cpu", weights_only=True)
        missing, unexpected = self.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise InputError(
                f"encoder.weights {p}: missing keys {missing}, unexpected {unexpected}"
            )

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if images.ndim != 4 or images.shape[1] != 3:
            raise InputError(f"encoder: expected images (B, 3, H, W), got {tuple(images.shape)}")
        return self.net((images - self.mean) / self.std)
