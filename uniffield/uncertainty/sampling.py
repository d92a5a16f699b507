"""Sampling uncertainty methods: MC dropout (T passes of the refiner) and deep ensembles.

Both are :class:`~uniffield.uncertainty.estimate.SamplingEstimator`\\ s: the field's outputs are
the mean over realisations, each uncertainty the log of their spread (plus, by default, their
mean predicted variance). They reuse the field's own refinement and decoding: a realisation is
the field with another ``V_psi`` (:meth:`FeatureField.realisation`) or another member's field.

- :class:`McDropout` (``uncertainty=mc_dropout``): ``samples`` passes of the refiner with only
  its dropout layers on (:func:`uniffield.networks.unet3d.enable_mc_dropout`); pass ``t`` draws
  its masks from ``seed + t``, so every view and query of a field sees the same T fields. The
  T volumes are kept while the field is unchanged (``cache``), ``samples x`` the field's
  ``V_psi`` in memory; without the cache each estimate refines T times.
- :class:`Ensemble` (``uncertainty=ensemble``): the field's model and the ``members``
  checkpoints (trained from other seeds, ``checkpoints/ensemble/``), each with its own field on
  the same grid, integrating the same frames.

Their training role is the heteroscedastic loss (:func:`~uniffield.uncertainty.heteroscedastic.
inference_loss`).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from uniffield.errors import ConfigError
from uniffield.uncertainty.estimate import SamplingEstimator
from uniffield.uncertainty.heteroscedastic import inference_loss

__all__ = ["Ensemble", "McDropout", "mc_dropout_refine"]


def _dropout_layers(module: nn.Module) -> list[nn.Module]:
    return [m for m in module.modules() if isinstance(m, nn.modules.dropout._DropoutNd)]


def mc_dropout_refine(model: Any, seed: int) -> Any:
    """``model.refine`` with the refiner's dropout layers on and masks drawn from ``seed``
    (torch's global generator is left as it was)."""
    from uniffield.networks.unet3d import enable_mc_dropout

    def refine(inputs: Tensor) -> Tensor:
        devices = [inputs.device] if inputs.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            if devices:
                torch.cuda.manual_seed_all(seed)
            model.refiner.eval()
            enable_mc_dropout(model.refiner)
            try:
                return model.refine(inputs)
            finally:
                model.refiner.eval()

    return refine


class McDropout(SamplingEstimator):
    """Monte-Carlo dropout: T stochastic refinements of the field's inputs.

    Args:
        samples: T, passes (>= 2; default 10).
        include_aleatoric: add the passes' mean predicted variance (total uncertainty).
        seed: pass ``t`` uses ``seed + t``.
        cache: keep the T ``V_psi`` while the field is unchanged.
        p: the heteroscedastic loss's ``p`` (the training role).
    """

    name = "mc_dropout"

    def __init__(
        self,
        samples: int = 10,
        include_aleatoric: bool = True,
        seed: int = 0,
        cache: bool = True,
        p: float = 0.5,
    ) -> None:
        super().__init__(include_aleatoric)
        if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
            raise ConfigError(f"uncertainty.samples must be an integer >= 2, got {samples!r}")
        self.samples = samples
        self.seed = int(seed)
        self.cache = bool(cache)
        self._loss = inference_loss(p)
        self._volumes: list[Tensor] = []
        self._key: tuple[int, int, int] | None = None

    def loss(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The training loss (heteroscedastic)."""
        return self._loss.loss(plain, log_variance)

    def bind(self, field: Any) -> None:
        """A refiner with dropout and a field in lazy mode."""
        layers = _dropout_layers(field.model.refiner)
        if not any(float(getattr(m, "p", 0.0)) > 0 for m in layers):
            raise ConfigError(
                "uncertainty=mc_dropout: the model's refiner has no dropout layer with p > 0 "
                "(train it with refiner.dropout > 0, as the shipped checkpoints are)"
            )
        if field.mode != "lazy":
            raise ConfigError(
                f"uncertainty=mc_dropout needs a field in lazy mode (the passes refine the "
                f"accumulated inputs), got mode={field.mode!r}"
            )
        self._volumes, self._key = [], None

    def _state(self, field: Any) -> tuple[int, int, int]:
        field.refined()  # the field itself up to date first (clears its dirty marks)
        return (id(field), field.frames_integrated, field.total_refined_chunks)

    def realisations(self, field: Any) -> Iterator[Any]:
        key = self._state(field)
        if self.cache and self._key == key and len(self._volumes) == self.samples:
            for v in self._volumes:
                yield field.realisation(volume=v)
            return
        self._volumes, self._key = [], None
        for t in range(self.samples):
            member = field.realisation(refine=mc_dropout_refine(field.model, self.seed + t))
            if self.cache:
                self._volumes.append(member.refined()[0])
            yield member
        if self.cache:
            self._key = key

    def bytes_per_realisation(self, field: Any) -> int:
        v = field.refined()
        return int(v.numel() * v.element_size())

    def __repr__(self) -> str:
        return (
            f"McDropout(samples={self.samples}, include_aleatoric={self.include_aleatoric}, "
            f"seed={self.seed}, cache={self.cache})"
        )


class Ensemble(SamplingEstimator):
    """A deep ensemble: the field's model and the ``members`` checkpoints.

    Args:
        members: checkpoint paths (or shipped names, :func:`uniffield.shipped.
            checkpoint_path`) of the other members; with the field's own model, K members.
        include_aleatoric: add the members' mean predicted variance (total uncertainty).
        include_self: the field's own model is a member (default true).
        p: the heteroscedastic loss's ``p`` (the training role).
    """

    name = "ensemble"

    def __init__(
        self,
        members: Sequence[str] = (),
        include_aleatoric: bool = True,
        include_self: bool = True,
        p: float = 0.5,
    ) -> None:
        super().__init__(include_aleatoric)
        if isinstance(members, str) or not isinstance(members, Sequence):
            raise ConfigError(f"uncertainty.members must be a list of checkpoints, got {members!r}")
        self.members = [str(m) for m in members]
        self.include_self = bool(include_self)
        if len(self.members) + int(self.include_self) < 2:
            raise ConfigError(
                f"uncertainty=ensemble needs at least 2 members, got {len(self.members)} "
                f"checkpoint(s) in uncertainty.members and include_self={self.include_self}"
            )
        self._loss = inference_loss(p)
        self._fields: list[Any] = []
        self._owner: int | None = None

    def loss(self, plain: Tensor, log_variance: Tensor | None) -> Tensor:
        """The training loss (heteroscedastic)."""
        return self._loss.loss(plain, log_variance)

    def bind(self, field: Any) -> None:
        """Build a field of each member on ``field``'s grid (before any frame)."""
        from uniffield.shipped import checkpoint_path

        if field.frames_integrated:
            raise ConfigError(
                f"uncertainty=ensemble: set the method before integrating frames (the field has "
                f"{field.frames_integrated}; its members would miss them)"
            )
        fields = []
        for m in self.members:
            path = checkpoint_path(m, "uncertainty.members")
            member = type(field).from_checkpoint(
                path,
                grid=field.grid,
                mode=field.mode,
                dtype=field.dtype,
                refined_dtype=field.refined_dtype,
                device=field.device,
                block_size=field.block_size,
                max_window_voxels=field.max_window_voxels,
                query_chunk=field.query_chunk,
                average_batch=field.average_batch,
            )
            member.extend = field.extend
            member.uncertainty = field.uncertainty
            fields.append(member)
        self._fields, self._owner = fields, id(field)

    def _check(self, field: Any) -> None:
        if self._owner != id(field):
            raise ConfigError(
                "uncertainty=ensemble: this ensemble's members follow another field; set the "
                "method on this field before integrating (a saved field file holds one member's "
                "statistics only)"
            )

    def integrate(self, field: Any, frame: Any) -> None:
        """Every member integrates the frame too (not into the host's fused teacher features,
        which the members share: :meth:`realisations`)."""
        self._check(field)
        for member in self._fields:
            shared, member.semantics = member.semantics, None
            try:
                member.integrate(frame)
            finally:
                member.semantics = shared

    def realisations(self, field: Any) -> Iterator[Any]:
        self._check(field)
        if self.include_self:
            yield field.realisation(volume=field.refined()[0])
        for member in self._fields:
            member.extend = field.extend
            member.uncertainty = field.uncertainty
            member.semantics = getattr(field, "semantics", None)  # the host's fused teacher
            yield member

    def bytes_per_realisation(self, field: Any) -> int:
        if not self._fields:
            return 0
        return int(self._fields[0].memory_bytes)

    def __repr__(self) -> str:
        return (
            f"Ensemble(members={self.members}, include_aleatoric={self.include_aleatoric}, "
            f"include_self={self.include_self})"
        )
