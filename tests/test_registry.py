"""Registries: lookup, errors naming the choices, duplicate refusal, config-key checking."""

from __future__ import annotations

import pytest

from uniffield.errors import ConfigError, RegistryError
from uniffield.registry import KINDS, Registries


def test_every_kind_has_a_registry() -> None:
    regs = Registries()
    assert [r.kind for r in regs] == list(KINDS)
    assert {
        "encoder",
        "teacher",
        "text_encoder",
        "backend",
        "refiner",
        "head",
        "uncertainty",
        "renderer",
        "dataset",
        "policy",
    } == set(KINDS)


def test_get_unknown_lists_sorted_choices() -> None:
    regs = Registries()
    regs.encoder.register("zeta", lambda: 1)
    regs.encoder.register("alpha", lambda: 2)
    with pytest.raises(RegistryError, match=r"unknown encoder 'beta'; available: alpha, zeta"):
        regs.encoder.get("beta")


def test_duplicate_refused_and_names_owner() -> None:
    regs = Registries()
    with regs.registering_as("dist-a"):
        regs.backend.register("x", lambda: 1)
    with (
        pytest.raises(RegistryError, match="already registered by 'dist-a'"),
        regs.registering_as("dist-b"),
    ):
        regs.backend.register("x", lambda: 2)
    assert regs.backend.get("x").source == "dist-a"


def test_failed_registration_block_leaves_nothing() -> None:
    regs = Registries()
    with pytest.raises(RuntimeError), regs.registering_as("broken"):
        regs.encoder.register("half", lambda: 1)
        raise RuntimeError("plugin bug")
    assert "half" not in regs.encoder


def test_build_checks_keys_and_interface() -> None:
    regs = Registries()

    def make(a: int, b: int = 2) -> object:
        return object()

    regs.text_encoder.register("t", make)
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['c'\]; accepted keys: \['a', 'b'\]"):
        regs.build("text_encoder", {"name": "t", "a": 1, "c": 3})
    with pytest.raises(ConfigError, match="missing a required argument: 'a'"):
        regs.build("text_encoder", {"name": "t"})
    with pytest.raises(RegistryError, match="does not implement .*TextEncoder"):
        regs.build("text_encoder", {"name": "t", "a": 1})
    with pytest.raises(ConfigError, match="needs a 'name' key"):
        regs.build("text_encoder", {"a": 1})


def test_unknown_kind() -> None:
    with pytest.raises(RegistryError, match="unknown component kind 'nope'"):
        Registries()["nope"]
