"""Loading plugins: the first-party components, then every entry point in group ``uniffield``.

A plugin that fails to import, raises while registering, or targets another plugin API version is
recorded in :attr:`PluginReport.failures` and skipped; only runs that select one of its components
fail, with a message that names the failure. ``UNIFFIELD_DISABLE_PLUGIN_AUTOLOAD=1`` turns loading
of entry points off (the first-party components still load).
"""

from __future__ import annotations

import os
import traceback
from dataclasses import dataclass, field
from importlib import metadata
from types import ModuleType
from typing import Any

import pluggy

from uniffield import PLUGIN_API_VERSION, hookspecs
from uniffield.registry import Registries

ENTRY_POINT_GROUP = "uniffield"
DISABLE_ENV = "UNIFFIELD_DISABLE_PLUGIN_AUTOLOAD"


@dataclass
class PluginInfo:
    """One plugin as loaded (or not)."""

    name: str
    distribution: str
    version: str
    module: str
    api_version: int | None = None
    error: str | None = None
    searchpath: list[str] = field(default_factory=list)


@dataclass
class PluginReport:
    """The registries and what loading the plugins found."""

    registries: Registries
    plugins: list[PluginInfo]
    autoload: bool

    @property
    def failures(self) -> dict[str, str]:
        return {p.name: p.error for p in self.plugins if p.error}

    @property
    def searchpath(self) -> list[str]:
        return [s for p in self.plugins if not p.error for s in p.searchpath]


def _manager() -> pluggy.PluginManager:
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    return pm


def _register_one(
    pm: pluggy.PluginManager, regs: Registries, module: ModuleType, info: PluginInfo
) -> None:
    """Register one plugin module, recording any failure in ``info`` instead of raising."""
    version = getattr(module, "UNIFFIELD_API_VERSION", None)
    info.api_version = version if isinstance(version, int) else None
    if info.api_version is None:
        info.error = (
            f"does not state the plugin API version it targets (module constant "
            f"UNIFFIELD_API_VERSION = {PLUGIN_API_VERSION} expected)"
        )
        return
    if info.api_version != PLUGIN_API_VERSION:
        info.error = (
            f"targets plugin API version {info.api_version}, but uniffield implements version "
            f"{PLUGIN_API_VERSION}; upgrade the plugin or uniffield"
        )
        return
    try:
        pm.register(module, name=info.name)
        pm.check_pending()  # hook implementations for hooks that do not exist
        others = [p for p in pm.get_plugins() if p is not module]
        with regs.registering_as(info.distribution, info.api_version):
            pm.subset_hook_caller("uniffield_register", others)(registry=regs)
        paths = pm.subset_hook_caller("uniffield_config_searchpath", others)()
        info.searchpath = [s for group in paths for s in (group or [])]
    except Exception as e:  # a plugin's bug must not take the others down
        if pm.is_registered(module):
            pm.unregister(module)
        info.error = f"failed while registering: {type(e).__name__}: {e}"


def load(autoload: bool | None = None, entry_points: Any = None) -> PluginReport:
    """Build fresh registries with the first-party components and all plugins.

    Args:
        autoload: load entry-point plugins; default: unless ``UNIFFIELD_DISABLE_PLUGIN_AUTOLOAD``
            is set to a true value.
        entry_points: the entry points to load (tests pass fakes); default: the installed ones.
    """
    from uniffield import builtin

    if autoload is None:
        autoload = os.environ.get(DISABLE_ENV, "").strip().lower() not in ("1", "true", "yes")
    regs = Registries()
    pm = _manager()
    plugins: list[PluginInfo] = []
    report = PluginReport(regs, plugins, autoload)
    regs.failures = {}  # filled below; registries consult it when a name is missing
    core = PluginInfo("builtin", "uniffield", _dist_version("uniffield"), builtin.__name__)
    _register_one(pm, regs, builtin, core)
    if core.error:  # our own components must load; this is a bug, not a plugin problem
        raise RuntimeError(f"uniffield's built-in components failed to load: {core.error}")
    plugins.append(core)
    if autoload:
        eps = (
            entry_points
            if entry_points is not None
            else metadata.entry_points(group=ENTRY_POINT_GROUP)
        )
        for ep in sorted(eps, key=lambda e: e.name):
            dist = getattr(getattr(ep, "dist", None), "name", None) or "?"
            info = PluginInfo(ep.name, dist, _dist_version(dist), ep.value)
            plugins.append(info)
            if any(p.name == ep.name for p in plugins[:-1]):
                info.error = f"another plugin is already called {ep.name!r}"
                continue
            try:
                module = ep.load()
            except Exception as e:
                tb = traceback.extract_tb(e.__traceback__)
                where = f" ({tb[-1].filename}:{tb[-1].lineno})" if tb else ""
                info.error = f"failed to import {ep.value}: {type(e).__name__}: {e}{where}"
                continue
            _register_one(pm, regs, module, info)
    regs.failures.update(report.failures)
    return report


def _dist_version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "?"


_CACHED: PluginReport | None = None


def registries() -> Registries:
    """The process-wide registries (plugins loaded once, on first use)."""
    return report().registries


def report() -> PluginReport:
    """The process-wide plugin report (loads on first use)."""
    global _CACHED
    if _CACHED is None:
        _CACHED = load()
    return _CACHED


def reset() -> None:
    """Forget the loaded plugins (tests)."""
    global _CACHED
    _CACHED = None
