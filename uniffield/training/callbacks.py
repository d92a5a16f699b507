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


class SampleEpoch(L.Callback):
    """Each training epoch draws new samples: the train dataset's ``epoch`` (which seeds the
    frames and crops of every sample, ``(seed, epoch, index)``) follows the trainer's epoch.
    Without it every epoch would repeat the first one's samples. Workers see the new epoch as
    they are started per epoch (the data module's loaders keep no persistent workers)."""

    def on_train_epoch_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        dataset = getattr(trainer.train_dataloader, "dataset", None)
        if dataset is not None and hasattr(dataset, "epoch"):
            dataset.epoch = int(trainer.current_epoch)
