"""The decoders: unified features to (mean, log-variance) for colour, semantic feature and TSDF.

Each :class:`MLPHead` is a shared MLP trunk with two linear branches: the mean (with an output
activation that puts it in its target's range) and a scalar log-variance ``u``, softly clamped
into ``logvar_range`` so that ``exp(-u)`` in the heteroscedastic loss stays finite.
:class:`FieldHeads` holds the three heads of the method.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Sequence
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from uniffield.errors import ConfigError, InputError

ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "relu": lambda: nn.ReLU(inplace=True),
    "gelu": nn.GELU,
    "silu": nn.SiLU,
    "softplus": nn.Softplus,
    "leaky_relu": lambda: nn.LeakyReLU(0.1, inplace=True),
}
OUTPUTS = ("sigmoid", "tanh", "none", "normalize")


def soft_clamp(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Smoothly squash ``x`` into ``(lo, hi)``: ``mid + half * tanh((x - mid) / half)``.

    The slope is 1 at the centre of the range, so values well inside it are nearly unchanged,
    and the gradient never vanishes abruptly as with a hard clamp.
    """
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return mid + half * torch.tanh((x - mid) / half)


class MLPHead(nn.Module):
    """An MLP decoder with a mean head and a log-variance head.

    Args:
        in_dim: input feature channels ``C``.
        out_dim: mean channels ``D``.
        hidden: width of the shared trunk.
        layers: number of Linear-activation layers in the trunk (0: both heads are linear in the
            input).
        activation: trunk activation, one of ``relu, gelu, silu, softplus, leaky_relu``.
        output: mean activation: ``"sigmoid"`` (colour in [0, 1]), ``"tanh"`` (TSDF in
            [-1, 1]), ``"none"`` or ``"normalize"`` (L2-normalised, for semantic features).
        logvar_range: ``(lo, hi)`` of the soft clamp on the log-variance.

    Shapes: ``(..., C)`` to mean ``(..., D)`` and log-variance ``(..., 1)``; the Head
    interface uses ``(N, C)``.

    The log-variance branch starts at zero weights and bias, so ``u = 0`` at initialisation and
    the heteroscedastic loss starts as half the plain loss.

    ``forward(features, prior)`` adds an optional prior, given as the pre-activation value
    (logit for ``sigmoid``, ``atanh`` for ``tanh``), to the mean branch before its activation:
    the head then learns a residual on the prior (e.g. the classically fused TSDF and colour).
    ``zero_init_mean=True`` starts that residual at exactly zero.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: int = 64,
        layers: int = 2,
        activation: str = "relu",
        output: str = "none",
        logvar_range: Sequence[float] = (-10.0, 10.0),
        zero_init_mean: bool = False,
    ) -> None:
        super().__init__()
        if in_dim < 1 or out_dim < 1 or hidden < 1 or layers < 0:
            raise ConfigError(
                "head: in_dim, out_dim and hidden must be >= 1 and layers >= 0, got "
                f"{in_dim}, {out_dim}, {hidden}, {layers}"
            )
        if activation not in ACTIVATIONS:
            raise ConfigError(
                f"head.activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}"
            )
        if output not in OUTPUTS:
            raise ConfigError(f"head output must be one of {list(OUTPUTS)}, got {output!r}")
        if len(logvar_range) != 2:
            raise ConfigError(f"head.logvar_range must be (lo, hi), got {logvar_range}")
        lo, hi = (float(v) for v in logvar_range)
        if not lo < hi:
            raise ConfigError(
                f"head.logvar_range must be (lo, hi) with lo < hi, got {logvar_range}"
            )
        self.in_dim = int(in_dim)
        self.out_dim = int(out_dim)
        self.output = output
        self.logvar_range = (lo, hi)
        trunk: list[nn.Module] = []
        c = in_dim
        for _ in range(layers):
            trunk += [nn.Linear(c, hidden), ACTIVATIONS[activation]()]
            c = hidden
        self.trunk = nn.Sequential(*trunk)
        self.mean = nn.Linear(c, out_dim)
        self.logvar = nn.Linear(c, 1)
        nn.init.zeros_(self.logvar.weight)
        nn.init.zeros_(self.logvar.bias)
        if zero_init_mean:
            nn.init.zeros_(self.mean.weight)
            nn.init.zeros_(self.mean.bias)

    def forward(
        self, features: torch.Tensor, prior: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode features.

        Args:
            features: ``(..., in_dim)``.
            prior: optional ``(..., out_dim)`` pre-activation prior added to the mean branch.

        Returns:
            ``(mean (..., out_dim), log_variance (..., 1))``.
        """
        if features.ndim < 1 or features.shape[-1] != self.in_dim:
            raise InputError(
                f"head: expected features (N, {self.in_dim}), got {tuple(features.shape)}"
            )
        h = self.trunk(features)
        mean = self.mean(h)
        if prior is not None:
            mean = mean + prior.to(mean.dtype)
        if self.output == "sigmoid":
            mean = torch.sigmoid(mean)
        elif self.output == "tanh":
            mean = torch.tanh(mean)
        elif self.output == "normalize":
            mean = F.normalize(mean, dim=-1)
        return mean, soft_clamp(self.logvar(h), *self.logvar_range)


class FieldHeads(nn.Module):
    """The three decoders of the field: colour, semantic feature and TSDF, each with a variance.

    Args:
        in_dim: unified feature channels ``C`` (``V_psi``'s channels; set at run time).
        feature_dim: semantic (teacher) feature channels; 0 disables the feature head.
        hidden: width of each head's trunk.
        layers: trunk layers of each head.
        activation: trunk activation (see :class:`MLPHead`).
        feature_output: mean activation of the feature head, ``"none"`` or ``"normalize"``.
        logvar_range: soft clamp of every log-variance.
        residual: ``rgb`` and ``tsdf`` start as exactly their priors (zero-initialised mean
            branches); the model passes the fused colour and TSDF as priors when it has them.
        weights: optional path of a state dict saved with ``torch.save(model.state_dict())``.

    Attributes:
        rgb: ``MLPHead`` with 3 outputs, sigmoid.
        feature: ``MLPHead`` with ``feature_dim`` outputs, or ``None``.
        tsdf: ``MLPHead`` with 1 output, tanh.
        out_dim: ``3 + feature_dim + 1``, the total of the mean channels.

    ``forward(z)`` maps ``(..., C)`` to a dict with ``rgb (..., 3)``, ``rgb_logvar (..., 1)``,
    ``feature (..., feature_dim)``, ``feature_logvar (..., 1)`` (both ``None`` when the feature
    head is disabled), ``tsdf (..., 1)`` and ``tsdf_logvar (..., 1)``.
    """

    def __init__(
        self,
        in_dim: int,
        feature_dim: int = 0,
        hidden: int = 64,
        layers: int = 2,
        activation: str = "relu",
        feature_output: str = "none",
        logvar_range: Sequence[float] = (-10.0, 10.0),
        residual: bool = False,
        weights: str | None = None,
    ) -> None:
        super().__init__()
        if feature_dim < 0:
            raise ConfigError(f"head.feature_dim must be >= 0, got {feature_dim}")
        if feature_output not in ("none", "normalize"):
            raise ConfigError(
                f"head.feature_output must be 'none' or 'normalize', got {feature_output!r}"
            )

        def head(out_dim: int, output: str, zero: bool = False) -> MLPHead:
            return MLPHead(in_dim, out_dim, hidden, layers, activation, output, logvar_range, zero)

        self.in_dim = int(in_dim)
        self.feature_dim = int(feature_dim)
        self.out_dim = 3 + self.feature_dim + 1
        self.residual = bool(residual)
        self.rgb = head(3, "sigmoid", self.residual)
        self.feature = head(feature_dim, feature_output) if feature_dim else None
        self.tsdf = head(1, "tanh", self.residual)
        if weights:
            from uniffield.networks.unet3d import load_state_file

            load_state_file(self, Path(weights), "head")

    def forward(
        self,
        z: torch.Tensor,
        prior: dict[str, torch.Tensor] | None = None,
        outputs: Collection[str] | None = None,
    ) -> dict[str, torch.Tensor | None]:
        """Decode unified features ``z (..., in_dim)`` into the six outputs (see the class).

        ``prior`` optionally maps ``"rgb"`` (``(..., 3)`` logits) and ``"tsdf"`` (``(..., 1)``
        ``atanh`` values) to priors the heads refine (see :class:`MLPHead`). ``outputs``
        optionally names the heads to run (``"rgb"``, ``"feature"``, ``"tsdf"``); the others'
        outputs are ``None`` (e.g. a colour-only render skips the wide feature head).
        """
        prior = prior or {}

        def want(name: str) -> bool:
            return outputs is None or name in outputs

        rgb, rgb_lv = self.rgb(z, prior.get("rgb")) if want("rgb") else (None, None)
        tsdf, tsdf_lv = self.tsdf(z, prior.get("tsdf")) if want("tsdf") else (None, None)
        feat, feat_lv = (
            self.feature(z) if self.feature is not None and want("feature") else (None, None)
        )
        return {
            "rgb": rgb,
            "rgb_logvar": rgb_lv,
            "feature": feat,
            "feature_logvar": feat_lv,
            "tsdf": tsdf,
            "tsdf_logvar": tsdf_lv,
        }
