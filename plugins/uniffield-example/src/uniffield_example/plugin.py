"""The plugin module named by the entry point: API version and hook implementations."""

from __future__ import annotations

from typing import Any

from uniffield.hookspecs import hookimpl

#: The UniFField plugin API version this plugin was written for.
UNIFFIELD_API_VERSION = 1


def _make_keyframe_backend(**kwargs: Any) -> Any:
    """Fuses only key frames: frames whose camera moved or turned enough since the last one."""
    from uniffield.backends.base import torch_dtype
    from uniffield_example.keyframe import KeyframeBackend  # heavy imports only when selected

    if "dtype" in kwargs:
        kwargs["dtype"] = torch_dtype(kwargs["dtype"])
    return KeyframeBackend(**kwargs)


@hookimpl
def uniffield_register(registry: Any) -> None:
    registry.backend.register("example", _make_keyframe_backend)


@hookimpl
def uniffield_config_searchpath() -> list[str]:
    return ["pkg://uniffield_example.conf"]
