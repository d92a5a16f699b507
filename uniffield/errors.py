"""Error types. Every error UniFField raises on bad input is a :class:`UniFFieldError`.

Messages name the input (file, key, frame) and say what was wrong and what to do about it.
"""

from __future__ import annotations


class UniFFieldError(Exception):
    """Base class of every error raised by UniFField on bad input or configuration."""


class InputError(UniFFieldError, ValueError):
    """An input (frame, file, array, argument) is malformed."""


class ConfigError(UniFFieldError, ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


class RegistryError(UniFFieldError, KeyError):
    """A component name is unknown, or a name is registered twice."""

    def __str__(self) -> str:  # KeyError quotes its message; we want it plain.
        return str(self.args[0]) if self.args else ""


class PluginError(UniFFieldError, RuntimeError):
    """A plugin failed to load, or targets another plugin API version."""


class MemoryBudgetError(UniFFieldError, MemoryError):
    """An allocation would exceed the configured memory budget."""
