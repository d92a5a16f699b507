"""The Lightning data module: samples of synthetic (or any registered) scenes, train and val."""

from __future__ import annotations

from typing import Any

import lightning as L
from torch.utils.data import DataLoader

from uniffield.training.data import SampleConfig, SceneSampleDataset


class SceneDataModule(L.LightningDataModule):
    """Training and validation samples.

    Args:
        dataset: the ``dataset`` config group (a plain dict with ``name``); its ``split`` and
            ``scene`` keys are set per scene (train: scenes ``0..train_scenes-1`` of ``train``;
            val: ``0..val_scenes-1`` of ``val``).
        data: the ``data`` keys (scenes, samples per scene, m_ref, m_tgt, voxel size, crop...).
        teacher: the teacher for target features, or ``None``.
        truncation: TSDF truncation, voxels.
        multiple_of: grid dims multiple (the refiner's down-sampling).
        seed: base seed of the samples.
    """

    def __init__(
        self,
        dataset: dict[str, Any],
        data: dict[str, Any],
        teacher: Any,
        truncation: float,
        multiple_of: int,
        seed: int = 0,
    ) -> None:
        super().__init__()
        self.dataset_cfg = dict(dataset)
        self.data = dict(data)
        self.teacher = teacher
        self.truncation = truncation
        self.multiple_of = multiple_of
        self.seed = seed

    def _scenes(self, split: str) -> Any:
        from uniffield import plugins

        regs = plugins.registries()
        base = {**self.dataset_cfg, **dict(self.data.get("scene_overrides") or {})}

        def make(i: int) -> Any:
            return regs.build("dataset", {**base, "split": split, "scene": i})

        return make

    def _dataset(
        self, split: str, n: int, per_scene: int, crop: Any, seed: int
    ) -> SceneSampleDataset:
        d = self.data
        cfg = SampleConfig(
            m_ref=int(d["m_ref"]),
            m_tgt=int(d["m_tgt"]),
            voxel_size=float(d["voxel_size"]),
            truncation=self.truncation,
            crop=tuple(crop) if crop else None,
            multiple_of=self.multiple_of,
        )
        return SceneSampleDataset(self._scenes(split), n, cfg, per_scene, seed, self.teacher)

    def train_dataloader(self) -> DataLoader:
        d = self.data
        ds = self._dataset(
            "train", int(d["train_scenes"]), int(d["samples_per_scene"]), d.get("crop"), self.seed
        )
        return DataLoader(
            ds,
            batch_size=1,
            shuffle=True,
            num_workers=int(d["num_workers"]),
            persistent_workers=int(d["num_workers"]) > 0,
        )

    def val_dataloader(self) -> DataLoader:
        d = self.data
        ds = self._dataset("val", int(d["val_scenes"]), 1, None, self.seed + 1)
        return DataLoader(ds, batch_size=1, shuffle=False, num_workers=0)
