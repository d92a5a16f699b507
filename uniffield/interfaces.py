"""The interface of every component kind.

A component a registry builds must satisfy its kind's interface; :func:`check` verifies that at
build time, so a plugin author learns at once what is missing. Volume backends are an ABC
(:class:`uniffield.backends.base.VolumeBackend`) and datasets return a
:class:`uniffield.data.base.Scene`; the other kinds are structural protocols.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    import torch

    from uniffield.types import Camera, RGBDFrame


@runtime_checkable
class Encoder(Protocol):
    """A 2D image encoder (a ``torch.nn.Module``).

    ``forward(images)`` maps ``(B, 3, H, W)`` float images in ``[0, 1]`` to ``(B, C, H/s, W/s)``
    features, with ``C = out_channels`` and ``s = stride``.
    """

    out_channels: int
    stride: int

    def __call__(self, images: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class Teacher(Protocol):
    """A distillation teacher: per-pixel features of a frame, ``(dim, h, w)`` float32.

    Optionally ``space``: the name of the features' embedding space (``minilm-l6``,
    ``clip-vit-b16``, ``dino-vits14``); a text query needs a text encoder of the same space
    (:mod:`uniffield.search.space`). Without it the space is the teacher's class name."""

    dim: int

    def features(self, frame: RGBDFrame) -> np.ndarray: ...


@runtime_checkable
class TextEncoder(Protocol):
    """Encodes text queries into the teacher's feature space: ``(N, dim)``, L2-normalised.

    Optionally ``space``: the embedding space it encodes into (see :class:`Teacher`)."""

    dim: int

    def encode(self, texts: list[str]) -> np.ndarray: ...


@runtime_checkable
class Refiner(Protocol):
    """A 3D network: ``(B, in_channels, X, Y, Z)`` to ``(B, out_channels, X, Y, Z)``."""

    in_channels: int
    out_channels: int

    def __call__(self, volume: torch.Tensor) -> torch.Tensor: ...


@runtime_checkable
class Head(Protocol):
    """The field's decoders: unified features ``(..., C)`` to a dict of outputs, each mean with
    its log-variance: ``rgb`` (..., 3) and ``rgb_logvar`` (..., 1), ``feature`` (..., D) and
    ``feature_logvar`` (both ``None`` without a feature head), ``tsdf`` (..., 1) and
    ``tsdf_logvar``. ``out_dim`` is the total of the mean channels."""

    out_dim: int

    def __call__(self, features: torch.Tensor) -> dict[str, torch.Tensor | None]: ...


@runtime_checkable
class UncertaintyMethod(Protocol):
    """An uncertainty method's two roles: the training loss (a plain per-sample loss into the
    method's loss) and the estimate at inference (the field's outputs at a request, their
    uncertainties as log-variances; :mod:`uniffield.uncertainty.estimate`, whose
    :class:`~uniffield.uncertainty.estimate.Estimator` is the base to derive from)."""

    def loss(self, plain: torch.Tensor, log_variance: torch.Tensor | None) -> torch.Tensor: ...

    def estimate(self, field: Any, request: Any) -> dict[str, Any]: ...


@runtime_checkable
class Renderer(Protocol):
    """Renders a scene representation at a camera into named ``(H, W, ...)`` maps."""

    def render(self, source: Any, camera: Camera) -> dict[str, np.ndarray]: ...


@runtime_checkable
class Policy(Protocol):
    """Chooses the next camera pose from the current state of the field."""

    def next_view(self, state: Any) -> Camera: ...


def interface_of(kind: str) -> type | None:
    """The class a component of ``kind`` must be an instance of."""
    if kind == "backend":
        from uniffield.backends.base import VolumeBackend

        return VolumeBackend
    if kind == "dataset":
        from uniffield.data.base import Scene

        return Scene
    return {
        "encoder": Encoder,
        "teacher": Teacher,
        "text_encoder": TextEncoder,
        "refiner": Refiner,
        "head": Head,
        "uncertainty": UncertaintyMethod,
        "renderer": Renderer,
        "policy": Policy,
    }.get(kind)


def protocol_members(iface: type) -> set[str]:
    """The attributes and methods a structural protocol asks for."""
    members = set(getattr(iface, "__annotations__", {}))
    for n, v in vars(iface).items():
        if callable(v) and (not n.startswith("_") or n == "__call__"):
            members.add(n)
    return members


def implements(obj: Any, iface: type) -> bool:
    """``isinstance(obj, iface)``, but protocol members are looked up statically
    (:func:`inspect.getattr_static`): a property such as an ONNX teacher's ``dim``, which opens
    the model file, is not evaluated just to check that it exists."""
    import inspect

    if not getattr(iface, "_is_protocol", False):
        return isinstance(obj, iface)
    for m in protocol_members(iface):
        try:
            inspect.getattr_static(obj, m)
        except AttributeError:
            return False
    return True


def check(kind: str, name: str, obj: Any) -> Any:
    """Return ``obj`` if it implements ``kind``'s interface (``None`` means "switched off")."""
    from uniffield.errors import RegistryError

    iface = interface_of(kind)
    if obj is None or iface is None or implements(obj, iface):
        return obj
    raise RegistryError(
        f"{kind}={name} built a {type(obj).__module__}.{type(obj).__qualname__}, which does not "
        f"implement {iface.__module__}.{iface.__qualname__}"
    )
