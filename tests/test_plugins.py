"""Plugin loading: first-party + entry points, failure isolation, API versions, auto-load switch."""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass

import pytest

from uniffield import PLUGIN_API_VERSION, plugins
from uniffield.errors import RegistryError
from uniffield.hookspecs import hookimpl


@dataclass(frozen=True)
class FakeDist:
    name: str


@dataclass
class FakeEntryPoint:
    """Quacks like importlib.metadata.EntryPoint: name, value, dist, load()."""

    name: str
    value: str
    module: types.ModuleType | None = None
    exc: Exception | None = None
    dist: FakeDist = FakeDist("fake-dist")

    def load(self) -> types.ModuleType:
        if self.exc is not None:
            raise self.exc
        assert self.module is not None
        return self.module


def _module(name: str, version: int | None = PLUGIN_API_VERSION, register=None, extra=None):
    mod = types.ModuleType(name)
    if version is not None:
        mod.UNIFFIELD_API_VERSION = version

    @hookimpl
    def uniffield_register(registry):
        (register or (lambda r: r.encoder.register(f"{name}_enc", lambda: None)))(registry)

    mod.uniffield_register = uniffield_register
    for k, v in (extra or {}).items():
        setattr(mod, k, v)
    return mod


def test_fake_entry_points_register_with_their_distribution() -> None:
    ep = FakeEntryPoint("good", "good_mod", _module("good"), dist=FakeDist("good-dist"))
    rep = plugins.load(autoload=True, entry_points=[ep])
    spec = rep.registries.encoder.get("good_enc")
    assert spec.source == "good-dist"
    assert rep.failures == {}
    assert "dense" in rep.registries.backend  # first-party components are there too


def test_import_failure_is_recorded_and_isolated() -> None:
    bad = FakeEntryPoint("bad", "bad_mod", exc=ImportError("No module named 'torch_scatter'"))
    good = FakeEntryPoint("good", "good_mod", _module("good"))
    rep = plugins.load(autoload=True, entry_points=[bad, good])
    assert "torch_scatter" in rep.failures["bad"]
    assert "good_enc" in rep.registries.encoder
    with pytest.raises(RegistryError, match="bad: failed to import bad_mod"):
        rep.registries.encoder.get("bad_enc")


def test_registration_error_is_recorded_and_rolled_back() -> None:
    def register(r):
        r.encoder.register("half_done", lambda: None)
        raise ValueError("oops")

    ep = FakeEntryPoint("half", "half_mod", _module("half", register=register))
    rep = plugins.load(autoload=True, entry_points=[ep])
    assert "ValueError: oops" in rep.failures["half"]
    assert "half_done" not in rep.registries.encoder


def test_api_version_mismatch_and_missing_version_reported() -> None:
    old = FakeEntryPoint("old", "old_mod", _module("old", version=PLUGIN_API_VERSION + 1))
    none = FakeEntryPoint("nover", "nover_mod", _module("nover", version=None))
    rep = plugins.load(autoload=True, entry_points=[old, none])
    assert f"targets plugin API version {PLUGIN_API_VERSION + 1}" in rep.failures["old"]
    assert "does not state the plugin API version" in rep.failures["nover"]
    assert "old_enc" not in rep.registries.encoder


def test_unknown_hook_is_a_recorded_failure() -> None:
    @hookimpl
    def uniffield_no_such_hook():
        return None

    ep = FakeEntryPoint(
        "typo",
        "typo_mod",
        _module("typo", extra={"uniffield_no_such_hook": uniffield_no_such_hook}),
    )
    rep = plugins.load(autoload=True, entry_points=[ep])
    assert "typo" in rep.failures


def test_duplicate_name_across_plugins_is_a_failure_of_the_second() -> None:
    a = FakeEntryPoint(
        "a", "a_mod", _module("a", register=lambda r: r.backend.register("dense", lambda: None))
    )
    rep = plugins.load(autoload=True, entry_points=[a])
    assert "already registered by 'uniffield'" in rep.failures["a"]
    assert rep.registries.backend.get("dense").source == "uniffield"


def test_disable_autoload_env(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv(plugins.DISABLE_ENV, "1")
    ep = FakeEntryPoint("good", "good_mod", _module("good"))
    rep = plugins.load(entry_points=[ep])
    assert not rep.autoload
    assert "good_enc" not in rep.registries.encoder
    assert "dense" in rep.registries.backend


def test_installed_example_plugin_is_found() -> None:
    rep = plugins.load(autoload=True)
    spec = rep.registries.backend.get("example")
    assert spec.source == "uniffield-example"
    assert "pkg://uniffield_example.conf" in rep.searchpath
    assert "uniffield_example" in sys.modules or spec.factory is not None
