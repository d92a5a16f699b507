"""The checkpoints shipped with the repository, and the ``model.checkpoint`` values that name
them (a dependency-free module: the command layer and the uncertainty methods both read it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uniffield.errors import InputError

__all__ = ["SHIPPED", "checkpoint_path", "shipped_checkpoint"]

#: The checkpoints shipped with the repository, by ``model.checkpoint`` name: folders of
#: ``checkpoints/`` (each with ``model.ckpt`` and a README of its recipe and quality).
SHIPPED = {
    "shipped": "synthetic_small",
    "shipped_4cm": "mixed_4cm",
    "ensemble_1": "ensemble_1",  # the other members of uncertainty=ensemble (8 cm, seeds 1, 2)
    "ensemble_2": "ensemble_2",
    "no_guidance": "no_guidance",  # the depth-guidance ablation (model.depth_guidance=false, 8 cm)
}


def shipped_checkpoint(name: str = "shipped") -> Path:
    """A checkpoint shipped with the repository (:data:`SHIPPED`; ``shipped``:
    ``checkpoints/synthetic_small/model.ckpt``)."""
    root = Path(__file__).resolve().parents[1] / "checkpoints"
    return root / SHIPPED[name] / "model.ckpt"


def checkpoint_path(value: Any, key: str = "model.checkpoint") -> Path:
    """``model.checkpoint`` (or the config ``key`` that names one): a path, or the name of a
    shipped checkpoint (:data:`SHIPPED`: ``shipped`` for 8 cm, ``shipped_4cm``...)."""
    name = str(value)
    p = shipped_checkpoint(name) if name in SHIPPED else Path(name)
    if not p.is_file():
        hint = (
            " (the shipped checkpoints live in the source repository; run from a clone, or pass "
            f"{key}=<your .ckpt>)"
            if name in SHIPPED
            else f" (or name a shipped one: {', '.join(SHIPPED)})"
        )
        raise InputError(f"{key}: {p} not found{hint}")
    return p
