"""Training callbacks."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

import lightning as L


def weights_digest(module: Any) -> str:
    """SHA-256 of every parameter and buffer, in name order (equal weights, equal digest)."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


class WeightDigest(L.Callback):
    """At the end of training, every rank writes ``weights_rank<r>.sha256`` into ``folder``: with
    data-parallel training all ranks must hold the same weights (``debug_weight_digest=true``)."""

    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)

    def on_train_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        path = self.folder / f"weights_rank{trainer.global_rank}.sha256"
        path.write_text(weights_digest(pl_module) + "\n")
