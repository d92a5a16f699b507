"""Component registries: one per kind, filled by first-party code and plugins alike.

A registry maps a name to a :class:`ComponentSpec` (factory, description, source distribution).
``get(name)`` fails with the sorted list of available names; registering a name twice fails.

>>> from uniffield.registry import Registries
>>> regs = Registries()
>>> @regs.backend.register("mine", description="my backend")
... def make_mine(grid, **kw): ...
>>> regs.backend.names()
['mine']
"""

from __future__ import annotations

import contextlib
import inspect
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

from uniffield import PLUGIN_API_VERSION
from uniffield.errors import ConfigError, RegistryError

#: Every component kind, in the order ``uniffield plugins`` lists them.
KINDS: tuple[str, ...] = (
    "dataset",
    "backend",
    "encoder",
    "teacher",
    "text_encoder",
    "refiner",
    "head",
    "uncertainty",
    "renderer",
    "policy",
)

#: What each kind is, for listings and error messages.
KIND_DESCRIPTIONS: dict[str, str] = {
    "dataset": "readers and generators of posed RGB-D scenes (return a uniffield.data.Scene)",
    "backend": "volume storage and TSDF / colour / feature fusion (backends.base.VolumeBackend)",
    "encoder": "2D image encoders (uniffield.interfaces.Encoder)",
    "teacher": "distillation teachers giving per-pixel features (uniffield.interfaces.Teacher)",
    "text_encoder": "text encoders for language queries (uniffield.interfaces.TextEncoder)",
    "refiner": "3D networks refining the input volumes (uniffield.interfaces.Refiner)",
    "head": "decoder heads from unified features to outputs (uniffield.interfaces.Head)",
    "uncertainty": "uncertainty methods and their losses (uniffield.interfaces.UncertaintyMethod)",
    "renderer": "renderers of a scene representation at a camera (uniffield.interfaces.Renderer)",
    "policy": "view-selection policies for active perception (uniffield.interfaces.Policy)",
}

#: The name that, in every kind, means "this part is switched off"; its factory returns None.
NONE = "none"


@dataclass(frozen=True)
class ComponentSpec:
    """A registered component.

    Args:
        kind: one of :data:`KINDS`.
        name: the name used in configs (``backend=dense``).
        factory: called with the config group's keys (less ``name``) to build the component.
        description: one line for listings.
        source: the distribution that registered it (``uniffield`` for first-party components).
        api_version: the plugin API version the component was written for.
    """

    kind: str
    name: str
    factory: Callable[..., Any]
    description: str = ""
    source: str = "uniffield"
    api_version: int = PLUGIN_API_VERSION

    def build(self, **kwargs: Any) -> Any:
        """Call the factory, turning unknown or missing keys into a :class:`ConfigError`."""
        try:
            sig = inspect.signature(self.factory)
        except (TypeError, ValueError):  # builtins without a signature
            return self.factory(**kwargs)
        params = sig.parameters.values()
        accepts_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params)
        if not accepts_any:
            known = sorted(
                p.name
                for p in params
                if p.kind
                in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
            )
            unknown = sorted(set(kwargs) - set(known))
            if unknown:
                raise ConfigError(
                    f"{self.kind}={self.name}: unknown key(s) {unknown}; accepted keys: {known}"
                )
        try:
            sig.bind(**kwargs)
        except TypeError as e:
            raise ConfigError(f"{self.kind}={self.name}: {e}") from None
        try:
            return self.factory(**kwargs)
        except TypeError as e:  # a factory taking **kw passed a key its class does not take
            bad = re.search(r"unexpected keyword argument '(\w+)'", str(e))
            if bad is None or bad.group(1) not in kwargs:
                raise
            raise ConfigError(
                f"{self.kind}={self.name}: unknown key {bad.group(1)!r} ({e})"
            ) from None


@dataclass
class Registry:
    """The registry of one component kind."""

    kind: str
    _specs: dict[str, ComponentSpec] = field(default_factory=dict)
    #: Set by :class:`Registries` while a plugin registers, so specs record their source.
    _source: str = "uniffield"
    _api_version: int = PLUGIN_API_VERSION
    #: Called by :meth:`get` for the names of plugins that failed, to explain a missing name.
    _failures: Callable[[], dict[str, str]] = field(default=lambda: {})

    def register(
        self,
        name: str,
        factory: Callable[..., Any] | None = None,
        *,
        description: str = "",
    ) -> Any:
        """Register ``factory`` under ``name``; usable as a decorator when ``factory`` is omitted.

        Raises:
            RegistryError: when ``name`` is already registered in this kind (by anyone).
        """
        if factory is None:

            def decorator(f: Callable[..., Any]) -> Callable[..., Any]:
                self.register(name, f, description=description)
                return f

            return decorator
        if not isinstance(name, str) or not name or not name.replace("_", "").isalnum():
            raise RegistryError(
                f"{self.kind}: invalid component name {name!r} (use letters, digits, '_')"
            )
        if name in self._specs:
            old = self._specs[name]
            raise RegistryError(
                f"{self.kind}: the name {name!r} is already registered by {old.source!r}; "
                f"{self._source!r} must choose another name"
            )
        if not description:
            doc = inspect.getdoc(factory) or ""
            description = doc.splitlines()[0] if doc else ""
        self._specs[name] = ComponentSpec(
            self.kind, name, factory, description, self._source, self._api_version
        )
        return factory

    def get(self, name: str) -> ComponentSpec:
        """The spec registered as ``name``.

        Raises:
            RegistryError: naming the sorted available choices (and plugins that failed to load).
        """
        try:
            return self._specs[name]
        except KeyError:
            pass
        msg = f"unknown {self.kind} {name!r}; available: {', '.join(self.names()) or '(none)'}"
        failures = self._failures()
        if failures:
            msg += ". Plugins that failed to load (one of them may provide it): " + "; ".join(
                f"{k}: {v}" for k, v in sorted(failures.items())
            )
        raise RegistryError(msg)

    def names(self) -> list[str]:
        return sorted(self._specs)

    def specs(self) -> list[ComponentSpec]:
        return [self._specs[n] for n in self.names()]

    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._specs)


class Registries:
    """All registries: one attribute per kind (``registries.backend`` or ``registries["backend"]``).

    This is the object a plugin's ``uniffield_register(registry)`` hook receives.
    """

    def __init__(self) -> None:
        self.failures: dict[str, str] = {}
        self._by_kind: dict[str, Registry] = {
            k: Registry(k, _failures=lambda: self.failures) for k in KINDS
        }

    def __getattr__(self, kind: str) -> Registry:
        by_kind = self.__dict__.get("_by_kind")
        if by_kind is not None and kind in by_kind:
            return by_kind[kind]
        raise AttributeError(f"no registry kind {kind!r}; kinds: {', '.join(KINDS)}")

    def __getitem__(self, kind: str) -> Registry:
        try:
            return self._by_kind[kind]
        except KeyError:
            raise RegistryError(
                f"unknown component kind {kind!r}; kinds: {', '.join(sorted(KINDS))}"
            ) from None

    def __iter__(self) -> Iterator[Registry]:
        return iter(self._by_kind.values())

    @contextlib.contextmanager
    def registering_as(self, source: str, api_version: int = PLUGIN_API_VERSION) -> Iterator[None]:
        """Within this block, registrations are recorded as coming from ``source``.

        If the block raises, the registrations it made are removed again, so a plugin that fails
        half-way leaves nothing behind.
        """
        before = {k: set(r._specs) for k, r in self._by_kind.items()}
        for r in self._by_kind.values():
            r._source, r._api_version = source, api_version
        try:
            yield
        except BaseException:
            for k, r in self._by_kind.items():
                for n in set(r._specs) - before[k]:
                    del r._specs[n]
            raise
        finally:
            for r in self._by_kind.values():
                r._source, r._api_version = "uniffield", PLUGIN_API_VERSION

    def build(self, kind: str, cfg: Any, **extra: Any) -> Any:
        """Build the component a config group selects.

        Args:
            kind: the registry kind.
            cfg: a mapping (dict or OmegaConf node) with a ``name`` key and the factory's keys.
            extra: run-time arguments that are not configuration (a grid, a device).

        Returns:
            The built component, or ``None`` for the name ``none``.
        """
        from omegaconf import DictConfig, OmegaConf

        if isinstance(cfg, DictConfig):
            params = OmegaConf.to_container(cfg, resolve=True)
        elif isinstance(cfg, str):
            params = {"name": cfg}
        else:
            params = dict(cfg or {})
        if not isinstance(params, dict) or "name" not in params:
            raise ConfigError(f"{kind}: the config group needs a 'name' key, got {params!r}")
        name = params.pop("name")
        spec = self[kind].get(str(name))
        clash = sorted(set(params) & set(extra))
        if clash:
            raise ConfigError(f"{kind}={name}: keys {clash} are set at run time, not in the config")
        from uniffield.interfaces import check

        return check(kind, spec.name, spec.build(**params, **extra))


def none_factory(**_: Any) -> None:
    """Disabled: this part of the pipeline is switched off."""
    return None
