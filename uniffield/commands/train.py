"""``uniffield train``: fit the learned field with Lightning (``docs/training.md``)."""

from __future__ import annotations

import logging
import warnings
from typing import Any

from omegaconf import DictConfig

from uniffield.commands.common import run_dir, say
from uniffield.errors import ConfigError

#: Lightning's messages that advertise other products; dropped from the console and the log.
ADVERTS = ("💡 Tip:",)


def _not_an_advert(record: logging.LogRecord) -> bool:
    return not str(record.msg).startswith(ADVERTS)


def quiet_lightning() -> None:
    """Lightning's messages once each, in the run's log too, without its adverts.

    ``import lightning`` gives the ``lightning`` logger a console handler of its own while
    leaving it propagating, so under Hydra's logging every message is printed twice (and only
    one copy reaches the log file). This keeps the root handlers (Hydra's console and file)
    and drops the "💡 Tip" adverts of Lightning's rank-zero logger.
    """
    import lightning  # noqa: F401  (installs its handler on import)

    for name in ("lightning", "lightning.pytorch", "lightning.fabric"):
        lg = logging.getLogger(name)
        if logging.getLogger().handlers:  # Hydra (or the user) configured logging
            for h in list(lg.handlers):
                lg.removeHandler(h)
            lg.propagate = True
    # torch's pytree deprecation inside Lightning's own code, once per loop: not the user's to fix
    warnings.filterwarnings("ignore", message=r"`isinstance\(treespec, LeafSpec\)` is deprecated")
    for name in ("lightning.pytorch.utilities.rank_zero", "lightning.fabric.utilities.rank_zero"):
        lg = logging.getLogger(name)
        if _not_an_advert not in lg.filters:
            lg.addFilter(_not_an_advert)


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield train``: fit the model with Lightning; checkpoints, CSV and TensorBoard logs.

    Writes ``checkpoints/last.ckpt`` (resumable with ``resume=<path>``) and the best by
    ``val/loss``, ``logs/``, and ``metrics.json`` with the last validation metrics.
    """
    import lightning as L
    from lightning.pytorch.callbacks import ModelCheckpoint
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.training.datamodule import SceneDataModule
    from uniffield.training.module import UniFFieldModule

    quiet_lightning()
    out = run_dir(cfg)
    L.seed_everything(int(cfg.seed), workers=True)
    config = OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(config, dict)
    config.pop("hydra", None)
    teacher = plugins.registries().build("teacher", cfg.teacher)
    feature_dim = int(teacher.dim) if teacher is not None else 0
    module = UniFFieldModule(config, feature_dim)
    if cfg.get("init_from"):
        from uniffield.training.checkpoint import init_weights

        init_weights(module, cfg.init_from)
    multiple = int(getattr(module.model.refiner, "multiple_of", 1))
    data = SceneDataModule(
        config["dataset"],
        config["data"],
        teacher,
        float(cfg.model.truncation),
        multiple,
        int(cfg.seed),
    )
    ckpt = ModelCheckpoint(
        dirpath=out / "checkpoints",
        save_last=True,
        monitor="val/loss",
        mode="min",
        save_top_k=1,
        filename="best",
    )
    trainer_kw = OmegaConf.to_container(cfg.trainer, resolve=True)
    assert isinstance(trainer_kw, dict)
    from uniffield.training.callbacks import SampleEpoch

    callbacks: list[Any] = [ckpt, SampleEpoch()]
    every = int(cfg.get("checkpoint_every") or 0)
    if every > 0:  # a resumable checkpoint every N steps (long CPU runs can stop at any time)
        callbacks.append(
            ModelCheckpoint(
                dirpath=out / "checkpoints",
                filename="step-{step:06d}",
                auto_insert_metric_name=False,
                every_n_train_steps=every,
                save_top_k=1,
                monitor="step",
                mode="max",
            )
        )
    ema = float(cfg.get("ema_decay") or 0.0)
    if not 0 <= ema < 1:
        raise ConfigError(f"ema_decay must lie in [0, 1), got {ema}")
    if ema > 0:  # validate and save an exponential moving average of the weights
        from lightning.pytorch.callbacks import EMAWeightAveraging

        callbacks.append(EMAWeightAveraging(decay=ema))
    if cfg.get("debug_weight_digest"):
        from uniffield.training.callbacks import WeightDigest

        callbacks.append(WeightDigest(out))
    trainer = L.Trainer(
        **trainer_kw,
        default_root_dir=str(out),
        callbacks=callbacks,
        logger=[CSVLogger(str(out), name="csv"), TensorBoardLogger(str(out), name="tensorboard")],
        enable_progress_bar=bool(cfg.progress),
    )
    trainer.fit(module, datamodule=data, ckpt_path=cfg.resume)
    metrics: dict[str, Any] = {
        k: float(v) for k, v in trainer.callback_metrics.items() if k.startswith("val/")
    }
    metrics.update({"train/steps": int(trainer.global_step), "train/feature_dim": feature_dim})
    from uniffield.io_utils import write_metrics

    write_metrics(out / "metrics.json", metrics)
    say(
        f"uniffield train: {trainer.global_step} steps; checkpoints in "
        f"{(out / 'checkpoints').resolve()}"
    )
    return metrics
