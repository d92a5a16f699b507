"""Plugin loading: first-party + entry points, failure isolation, API versions, auto-load switch."""

from __future__ import annotations

import sys
import types
from dataclasses import dataclass

import numpy as np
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


def test_a_plugin_uncertainty_method_runs_through_the_field() -> None:
    """docs/plugins.md's example method, registered by a fake entry point, built from its
    config and used by a FeatureField's query."""
    import torch

    from uniffield.field import FeatureField
    from uniffield.model import build_model
    from uniffield.types import VoxelGrid
    from uniffield.uncertainty.estimate import Estimator
    from uniffield.uncertainty.heteroscedastic import Heteroscedastic

    from .test_field import TINY

    class FusionWeight(Estimator):
        name = "fusion_weight"

        def __init__(self, p: float = 0.5) -> None:
            self._loss = Heteroscedastic(p=p)

        def loss(self, plain, log_variance):
            return self._loss.loss(plain, log_variance)

        def estimate(self, field, request):
            out = request.run(field, request.keys)
            if request.kind != "points":
                return out
            grid, w = field.grid, field.statistics.weight
            ijk = ((request.points - torch.as_tensor(grid.lower)) / grid.voxel_size).floor().long()
            ijk = torch.minimum(ijk.clamp(min=0), torch.tensor(grid.dims) - 1)
            u = -torch.log1p(w[ijk[:, 0], ijk[:, 1], ijk[:, 2]])[:, None]
            for key in request.pairs:
                if key in out:
                    out[key] = u
            return out

    def register(r):
        r.uncertainty.register("fusion_weight", lambda **kw: FusionWeight(**kw))

    ep = FakeEntryPoint("fw", "fw_mod", _module("fw", register=register))
    rep = plugins.load(autoload=True, entry_points=[ep])
    assert not rep.failures
    method = rep.registries.build("uncertainty", {"name": "fusion_weight", "p": 0.5})
    model = build_model(TINY, 4).eval()
    grid = VoxelGrid.from_bounds([0, 0, 0], [1.0, 1.0, 0.5], 0.12, model.refiner.multiple_of)
    field = FeatureField(model, grid, config=TINY)
    field.uncertainty_method = method
    with torch.no_grad():
        field.statistics.weight[0, 0, 0] = 4.0
    out = field.query(grid.voxel_centers().reshape(-1, 3)[:2])
    assert out["tsdf_logvar"][0, 0] == pytest.approx(-float(np.log1p(4.0)), abs=1e-6)
    assert out["tsdf_logvar"][1, 0] == pytest.approx(0.0, abs=1e-6)
    assert out["rgb_logvar"][0, 0] == out["tsdf_logvar"][0, 0]
