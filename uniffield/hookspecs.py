"""The hooks a UniFField plugin may implement.

A plugin is a module named by an entry point in the group ``uniffield``. It states the plugin API
version it targets in a module constant ``UNIFFIELD_API_VERSION`` (an ``int``) and implements any
of these hooks, marked with :data:`hookimpl`::

    from uniffield.hookspecs import hookimpl

    UNIFFIELD_API_VERSION = 1

    @hookimpl
    def uniffield_register(registry):
        registry.backend.register("mine", MyBackend, description="...")

See ``docs/plugins.md``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from uniffield.registry import Registries

PROJECT = "uniffield"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def uniffield_register(registry: Registries) -> None:
    """Add components to the registries (``registry.<kind>.register(name, factory)``)."""


@hookspec
def uniffield_config_searchpath() -> list[str]:
    """Return Hydra search-path entries (``pkg://my_plugin.conf``) holding config group options.

    A folder ``conf/backend/mine.yaml`` in the package lets users write ``backend=mine``.
    """
