"""Heteroscedastic (aleatoric) uncertainty losses, blended with the plain loss per sample.

The network predicts a log-variance ``u`` next to each output; the loss

    ``0.5 * exp(-u) * L(y, y_hat) + 0.5 * u``

is the negative log-likelihood of a Gaussian (for ``L`` the squared error) up to a constant: for a
fixed plain loss ``L`` it is minimal at ``u = log L`` with value ``0.5 * (1 + log L)``, so ``u``
learns the (log) expected error. Training blends it per sample with the plain loss by a
``Bernoulli(p)`` mask (``DESIGN.md``), so that the mean prediction keeps a share of the plain
gradient where a large ``u`` would otherwise let the model give up on hard samples.

Components (``uncertainty=`` in the config):

- :class:`Heteroscedastic` (``uncertainty=heteroscedastic``): the blended heteroscedastic loss.
- :class:`PlainLoss`: the mean of the plain loss. The registry's ``uncertainty=none`` builds
  ``None``, meaning "plain loss"; the model uses :class:`PlainLoss` when its uncertainty
  component is ``None``, so that training code always has a method to call.
"""

from __future__ import annotations

import torch
from torch import Tensor

from uniffield.errors import ConfigError, InputError
from uniffield.uncertainty.estimate import Estimator

__all__ = [
    "Heteroscedastic",
    "PlainLoss",
    "bernoulli_blend",
    "heteroscedastic_loss",
    "inference_loss",
    "reduce_loss",
]

REDUCTIONS = ("mean", "sum", "none")


def _match(plain: Tensor, u: Tensor, who: str) -> Tensor:
    """``u`` shaped to broadcast against ``plain`` without changing ``plain``'s shape.

    ``u`` may be ``plain.shape + (1,)`` (a ``(N, 1)`` log-variance for an ``(N,)`` loss): it is
    squeezed rather than broadcast to ``(N, N)``.
    """
    if u.ndim == plain.ndim + 1 and u.shape[-1] == 1:
        u = u[..., 0]
    try:
        shape = torch.broadcast_shapes(plain.shape, u.shape)
    except RuntimeError:
        shape = None
    if shape != plain.shape:
        raise InputError(
            f"{who}: log-variance of shape {tuple(u.shape)} does not broadcast to the plain "
            f"loss's shape {tuple(plain.shape)}; give one log-variance per sample, e.g. (N, 1)"
        )
    return u


def heteroscedastic_loss(plain: Tensor, u: Tensor) -> Tensor:
    """Per-sample heteroscedastic loss ``0.5 * exp(-u) * plain + 0.5 * u``.

    Args:
        plain: ``(N, ...)`` non-negative plain loss per sample (e.g. squared error per channel,
            or per sample). Its gradient is kept: the mean prediction learns through it.
        u: ``(N, 1)``, ``(N,)`` or any shape broadcastable to ``plain``: the predicted
            log-variance (natural log).

    Returns:
        Loss of ``plain``'s shape. For fixed ``plain = L`` its minimum over ``u`` is at
        ``u = log L`` with value ``0.5 * (1 + log L)``.
    """
    u = _match(plain, u, "heteroscedastic_loss")
    return 0.5 * torch.exp(-u) * plain + 0.5 * u


def bernoulli_blend(
    plain: Tensor,
    uncertain: Tensor,
    p: float,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Per sample, the uncertainty-aware loss with probability ``p``, else the plain loss.

    ``m * uncertain + (1 - m) * plain`` with ``m ~ Bernoulli(p)`` drawn once per sample (the
    first dimension) and shared by its remaining dimensions. Selected with ``torch.where``, so
    ``p = 0`` gives ``plain`` and ``p = 1`` gives ``uncertain`` exactly (no draw is made).

    Args:
        plain: ``(N, ...)`` plain loss per sample.
        uncertain: ``(N, ...)`` uncertainty-aware loss per sample, same shape.
        p: probability of the uncertainty-aware loss, in ``[0, 1]``.
        generator: random generator on the tensors' device, for reproducible masks.

    Returns:
        ``(N, ...)`` blended loss.
    """
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"bernoulli_blend: p must be in [0, 1], got {p}")
    if plain.shape != uncertain.shape:
        raise InputError(
            f"bernoulli_blend: plain {tuple(plain.shape)} and uncertain "
            f"{tuple(uncertain.shape)} losses must have the same shape"
        )
    if p == 0.0:
        return plain
    if p == 1.0:
        return uncertain
    n = plain.shape[0] if plain.ndim else 1
    draw = torch.rand(n, generator=generator, device=plain.device) < p
    m = draw.reshape(n, *([1] * max(plain.ndim - 1, 0))) if plain.ndim else draw[0]
    return torch.where(m, uncertain, plain)


def reduce_loss(loss: Tensor, reduction: str = "mean") -> Tensor:
    """``mean`` (scalar), ``sum`` (scalar) or ``none`` (unchanged) of a per-sample loss."""
    if reduction == "mean":
        return loss.mean()
    if reduction == "sum":
        return loss.sum()
    if reduction == "none":
        return loss
    raise ConfigError(f"loss reduction must be one of {REDUCTIONS}, got {reduction!r}")


class Heteroscedastic(Estimator):
    """Uncertainty method ``heteroscedastic``: the heteroscedastic loss, Bernoulli(p)-blended.

    Implements :class:`~uniffield.interfaces.UncertaintyMethod`. At inference
    (:class:`~uniffield.uncertainty.estimate.Estimator`) the heads' own log-variances, one pass.

    Args:
        p: per-sample probability of the heteroscedastic loss (else the plain loss);
            1 is the pure heteroscedastic loss, 0 the plain loss.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``. With per-channel plain losses
            ``(N, C)`` and ``(N, 1)`` log-variances the mean equals the mean over samples of
            ``0.5 exp(-u) mean_c L_c + 0.5 u``; ``"sum"`` counts ``u`` once per channel.
        seed: seed of the method's own generator for the Bernoulli masks (one per device);
            ``None`` uses torch's global generator.

    >>> import torch
    >>> h = Heteroscedastic(p=1.0)
    >>> float(h.loss(torch.ones(4), torch.zeros(4, 1)))
    0.5
    """

    def __init__(self, p: float = 0.5, reduction: str = "mean", seed: int | None = None) -> None:
        if not 0.0 <= float(p) <= 1.0:
            raise ConfigError(f"uncertainty.p must be in [0, 1], got {p}")
        if reduction not in REDUCTIONS:
            raise ConfigError(
                f"uncertainty.reduction must be one of {REDUCTIONS}, got {reduction!r}"
            )
        self.p = float(p)
        self.reduction = reduction
        self.seed = seed
        self._generators: dict[torch.device, torch.Generator] = {}

    def _generator(self, device: torch.device) -> torch.Generator | None:
        if self.seed is None:
            return None
        if device not in self._generators:
            self._generators[device] = torch.Generator(device=device).manual_seed(self.seed)
        return self._generators[device]

    def per_sample(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The blended loss per sample, ``plain``'s shape (the plain loss without ``u``)."""
        if log_variance is None:
            return plain
        uncertain = heteroscedastic_loss(plain, log_variance)
        return bernoulli_blend(plain, uncertain, self.p, self._generator(plain.device))

    def loss(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The training loss.

        Args:
            plain: ``(N, ...)`` plain loss per sample (e.g. squared error), non-negative.
            log_variance: ``(N, 1)`` (or broadcastable) predicted log-variance; ``None`` falls
                back to the plain loss (an output without an uncertainty head).

        Returns:
            Scalar loss (or ``plain``'s shape with ``reduction="none"``).
        """
        return reduce_loss(self.per_sample(plain, log_variance), self.reduction)

    def __repr__(self) -> str:
        return f"Heteroscedastic(p={self.p}, reduction={self.reduction!r}, seed={self.seed})"


class PlainLoss(Estimator):
    """The plain loss: the reduction of ``plain``; any log-variance is ignored.

    What the model uses when the uncertainty component is ``None`` (``uncertainty=none``, whose
    registry factory returns ``None`` to mean "plain loss"). Implements
    :class:`~uniffield.interfaces.UncertaintyMethod`.

    Args:
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"``.
    """

    def __init__(self, reduction: str = "mean") -> None:
        if reduction not in REDUCTIONS:
            raise ConfigError(f"loss reduction must be one of {REDUCTIONS}, got {reduction!r}")
        self.reduction = reduction

    def loss(self, plain: Tensor, log_variance: Tensor | None = None) -> Tensor:
        """``reduction`` of ``plain`` (``log_variance`` is ignored)."""
        return reduce_loss(plain, self.reduction)

    def __repr__(self) -> str:
        return f"PlainLoss(reduction={self.reduction!r})"


def inference_loss(p: float) -> Heteroscedastic:
    """The training role of an inference-time method (MC dropout, ensembles, the baselines):
    the heteroscedastic loss with ``p``, so that one trained model serves every method, its
    aleatoric part included."""
    return Heteroscedastic(p=p)
