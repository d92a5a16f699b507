"""The Lightning data module: samples of synthetic (or any registered) scenes and of real scans,
train and val."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping
from typing import Any

import lightning as L
from torch.utils.data import ConcatDataset, DataLoader, Dataset

from uniffield.errors import ConfigError
from uniffield.training.data import (
    MixedSampleDataset,
    SampleConfig,
    SceneSampleDataset,
    real_sample_count,
)

logger = logging.getLogger(__name__)


def real_scene_makers(configs: Any, key: str) -> list[Callable[[], Any]]:
    """One scene maker per dataset config of ``data.<key>`` (each a mapping as the ``dataset``
    group takes, e.g. ``{name: tum, root: ../shared/data/rgbd_dataset_freiburg3_teddy}``),
    built through the registries."""
    from uniffield import plugins

    makers = []
    for i, c in enumerate(configs or []):
        if not isinstance(c, Mapping) or "name" not in c:
            raise ConfigError(
                f"data.{key}[{i}]: a dataset config with a 'name' (and its keys, e.g. root) is "
                f"needed, e.g. {{name: sevenscenes, root: PATH}}; got {c!r}"
            )
        cfg = dict(c)

        def make(cfg: dict[str, Any] = cfg) -> Any:
            return plugins.registries().build("dataset", cfg)

        makers.append(make)
    return makers


class SceneDataModule(L.LightningDataModule):
    """Training and validation samples.

    Args:
        dataset: the ``dataset`` config group (a plain dict with ``name``); its ``split`` and
            ``scene`` keys are set per scene (train: scenes ``0..train_scenes-1`` of ``train``;
            val: ``0..val_scenes-1`` of ``val``).
        data: the ``data`` keys (scenes, samples per scene, m_ref, m_tgt, voxel size, crop, and
            the real scans: ``real``, ``real_fraction``, ``val_real``, ``image_size``,
            ``real_ref_spacing``, ``real_gt_depth_max``).
        teacher: the teacher for target features, or ``None``.
        truncation: TSDF truncation, voxels.
        multiple_of: grid dims multiple (the refiner's down-sampling).
        seed: base seed of the samples.
        cache_root: the real scans' ground-truth TSDF cache (``None``: the default).
    """

    def __init__(
        self,
        dataset: dict[str, Any],
        data: dict[str, Any],
        teacher: Any,
        truncation: float,
        multiple_of: int,
        seed: int = 0,
        cache_root: Any = None,
    ) -> None:
        super().__init__()
        self.dataset_cfg = dict(dataset)
        self.data = dict(data)
        self.teacher = teacher
        self.truncation = truncation
        self.multiple_of = multiple_of
        self.seed = seed
        self.cache_root = cache_root
        fraction = float(self.data.get("real_fraction") or 0.0)
        if not 0.0 <= fraction <= 1.0:
            raise ConfigError(f"data.real_fraction must lie in [0, 1], got {fraction}")
        self.real_fraction = fraction
        self.real = real_scene_makers(self.data.get("real"), "real")
        self.val_real = real_scene_makers(self.data.get("val_real"), "val_real")
        if fraction > 0 and not self.real:
            raise ConfigError(
                f"data.real_fraction={fraction} but data.real is empty: list the real scans to "
                "train on, e.g. data.real=[{name:tum,root:PATH}]"
            )
        if self.real and fraction == 0:
            logger.warning("data.real lists %d scans but data.real_fraction is 0", len(self.real))

    def _scenes(self, split: str) -> Any:
        from uniffield import plugins

        regs = plugins.registries()
        base = {**self.dataset_cfg, **dict(self.data.get("scene_overrides") or {})}

        def make(i: int) -> Any:
            return regs.build("dataset", {**base, "split": split, "scene": i})

        return make

    def _config(self, crop: Any) -> SampleConfig:
        d = self.data
        size = d.get("image_size")
        return SampleConfig(
            m_ref=int(d["m_ref"]),
            m_tgt=int(d["m_tgt"]),
            voxel_size=float(d["voxel_size"]),
            truncation=self.truncation,
            crop=tuple(crop) if crop else None,
            multiple_of=self.multiple_of,
            image_size=tuple(size) if size else None,
            ref_spacing=int(d.get("real_ref_spacing") or 0),
            gt_depth_max=float(d.get("real_gt_depth_max") or 3.0),
        )

    def _dataset(
        self, split: str, n: int, per_scene: int, crop: Any, seed: int
    ) -> SceneSampleDataset:
        return SceneSampleDataset(
            self._scenes(split), n, self._config(crop), per_scene, seed, self.teacher
        )

    def train_dataset(self) -> Dataset:
        """The training samples: synthetic only (exactly as without real scans) when
        ``data.real_fraction`` is 0, else :class:`MixedSampleDataset`."""
        d = self.data
        n, per = int(d["train_scenes"]), int(d["samples_per_scene"])
        crop = d.get("crop")
        if self.real_fraction == 0:
            return self._dataset("train", n, per, crop, self.seed)
        syn = (
            self._dataset("train", n, per, crop, self.seed)
            if n > 0 and self.real_fraction < 1
            else None
        )
        n_syn = len(syn) if syn is not None else 0
        n_real = real_sample_count(n_syn, self.real_fraction, len(self.real), per)
        ds = MixedSampleDataset(
            syn, self.real, n_real, self._config(crop), self.seed, self.teacher, self.cache_root
        )
        logger.info(
            "training samples per epoch: %d synthetic, %d real (%.0f%%) from %d real scans",
            n_syn,
            n_real,
            100.0 * n_real / max(len(ds), 1),
            len(self.real),
        )
        return ds

    def val_dataset(self) -> Dataset:
        """``data.val_scenes`` synthetic scenes, then one sample of each ``data.val_real`` scan
        (full grids)."""
        n = int(self.data["val_scenes"])
        if not self.val_real:
            return self._dataset("val", n, 1, None, self.seed + 1)
        real = MixedSampleDataset(
            None,
            self.val_real,
            len(self.val_real),
            self._config(None),
            self.seed + 1,
            self.teacher,
            self.cache_root,
        )
        if n == 0:
            return real
        return ConcatDataset([self._dataset("val", n, 1, None, self.seed + 1), real])

    def train_dataloader(self) -> DataLoader:
        d = self.data
        return DataLoader(
            self.train_dataset(),
            batch_size=1,
            shuffle=True,
            num_workers=int(d["num_workers"]),
            # workers start afresh each epoch, so that they see the dataset's new epoch
            # (training.callbacks.SampleEpoch)
            persistent_workers=False,
        )

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_dataset(), batch_size=1, shuffle=False, num_workers=0)
