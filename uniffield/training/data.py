"""Training samples: reference frames that build the volumes, target frames that supervise them.

One sample is one scene: ``m_ref`` random reference frames (their images go through the encoder
and are back-projected; their depth is fused into the input TSDF), ``m_tgt`` other frames as
rendering targets, a voxel grid (a random crop of the scene's grid during training, the full grid
at evaluation) and the ground-truth TSDF on it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from uniffield.data.base import Scene
from uniffield.errors import ConfigError
from uniffield.types import RGBDFrame, VoxelGrid

#: The keys of a sample (tensors, batch dimension added by the loader).
SAMPLE_KEYS = (
    "ref_rgb",  # (M, 3, H, W) float in [0, 1]
    "ref_depth",  # (M, H, W) metres, 0 = none
    "ref_K",  # (M, 3, 3)
    "ref_pose",  # (M, 4, 4) camera-to-world
    "tgt_rgb",  # (T, 3, H, W)
    "tgt_depth",  # (T, H, W)
    "tgt_K",  # (T, 3, 3)
    "tgt_pose",  # (T, 4, 4)
    "tgt_feature",  # (T, D, h, w) teacher features (D = 0 without a teacher)
    "grid_origin",  # (3,)
    "grid_voxel_size",  # ()
    "grid_dims",  # (3,) int64
    "gt_tsdf",  # (X, Y, Z) in [-1, 1]
    "gt_observed",  # (X, Y, Z) bool
)


@dataclass
class SampleConfig:
    """How samples are drawn.

    Args:
        m_ref: reference frames per sample.
        m_tgt: target frames per sample.
        voxel_size: metres.
        truncation: voxels.
        crop: ``(X, Y, Z)`` voxels of a random crop of the scene grid; ``None``: the full grid.
        multiple_of: grid dims are rounded up to a multiple (the refiner's down-sampling).
    """

    m_ref: int = 10
    m_tgt: int = 2
    voxel_size: float = 0.08
    truncation: float = 3.0
    crop: tuple[int, int, int] | None = None
    multiple_of: int = 4

    def __post_init__(self) -> None:
        if self.m_ref < 1 or self.m_tgt < 0:
            raise ConfigError(
                f"data: m_ref must be >= 1 and m_tgt >= 0, got {self.m_ref}, {self.m_tgt}"
            )
        if self.crop is not None:
            self.crop = tuple(int(c) for c in self.crop)  # type: ignore[assignment]


def scene_grid(scene: Scene, voxel_size: float, multiple_of: int) -> VoxelGrid:
    """The grid covering the scene's known bounds (synthetic) at ``voxel_size``."""
    bounds = scene.bounds()
    if bounds is None:
        from uniffield.geometry.projection import estimate_bounds

        frames = [scene.get_frame(i) for i in range(0, len(scene), max(1, len(scene) // 30))]
        bounds = estimate_bounds(frames, percentile=0.5, margin=0.1)
    return VoxelGrid.from_bounds(bounds[0], bounds[1], voxel_size, multiple_of, align=True)


def crop_grid(
    grid: VoxelGrid,
    crop: tuple[int, int, int],
    rng: np.random.Generator,
    around: np.ndarray | None = None,
) -> VoxelGrid:
    """A random sub-grid of ``crop`` voxels (clamped to the grid) on the same lattice.

    Args:
        grid: the scene grid.
        crop: ``(X, Y, Z)`` voxels.
        rng: random generator.
        around: optional ``(N, 3)`` world points (e.g. the targets' surface points); the crop is
            centred on a random one of them, so that the targets see what the crop holds.
    """
    dims = np.minimum(np.asarray(crop), np.asarray(grid.dims))
    high = np.asarray(grid.dims) - dims
    if around is not None and len(around):
        centre = (around[rng.integers(len(around))] - grid.lower) / grid.voxel_size
        start = np.clip(np.round(centre - dims / 2).astype(int), 0, high)
    else:
        start = np.array([rng.integers(0, h + 1) for h in high])
    origin = grid.lower + start * grid.voxel_size
    return VoxelGrid(tuple(origin), grid.voxel_size, tuple(int(d) for d in dims))


def _surface_points(frames: list[RGBDFrame], stride: int = 8) -> np.ndarray | None:
    """World points of the frames' valid depth (every ``stride``-th pixel), or ``None``."""
    if not frames:
        return None
    from uniffield.geometry.projection import backproject_depth

    pts = [
        backproject_depth(
            torch.from_numpy(f.depth),
            torch.from_numpy(f.camera.intrinsics).float(),
            torch.from_numpy(f.camera.pose).float(),
            stride,
        ).numpy()
        for f in frames
    ]
    cloud = np.concatenate(pts)
    return cloud if len(cloud) else None


def frames_tensors(frames: list[RGBDFrame]) -> dict[str, torch.Tensor]:
    """Frames as stacked tensors: ``rgb`` (M, 3, H, W) in [0, 1], ``depth`` (M, H, W),
    ``K`` (M, 3, 3) of the colour images, ``pose`` (M, 4, 4)."""
    rgb = np.stack([f.rgb for f in frames]).astype(np.float32) / 255.0
    return {
        "rgb": torch.from_numpy(rgb).permute(0, 3, 1, 2).contiguous(),
        "depth": torch.from_numpy(np.stack([f.depth for f in frames])),
        "K": torch.from_numpy(np.stack([f.color_camera.intrinsics for f in frames])).float(),
        "pose": torch.from_numpy(np.stack([f.camera.pose for f in frames])).float(),
    }


def make_sample(
    scene: Scene,
    cfg: SampleConfig,
    rng: np.random.Generator,
    teacher: Any = None,
    gt_tsdf: Callable[[Scene, VoxelGrid, float], Any] | None = None,
) -> dict[str, torch.Tensor]:
    """Draw one training sample from ``scene`` (see :data:`SAMPLE_KEYS`).

    Args:
        scene: the scene; needs at least ``m_ref + m_tgt`` frames.
        cfg: what to draw.
        rng: the random generator (reference / target choice, crop).
        teacher: optional teacher; ``teacher.features(frame)`` gives the target features.
        gt_tsdf: ``(scene, grid, truncation_voxels) -> GroundTruthTSDF``; default
            :func:`uniffield.data.gt_tsdf.ground_truth_tsdf`.
    """
    n = len(scene)
    need = cfg.m_ref + cfg.m_tgt
    if n < need:
        raise ConfigError(f"{scene.name}: {n} frames, but m_ref + m_tgt = {need} are needed")
    order = rng.permutation(n)
    ref_idx = np.sort(order[: cfg.m_ref])
    tgt_idx = np.sort(order[cfg.m_ref : need])
    grid = scene_grid(scene, cfg.voxel_size, cfg.multiple_of)
    tgts = [scene.get_frame(int(i)) for i in tgt_idx]
    if cfg.crop is not None:
        grid = crop_grid(grid, cfg.crop, rng, _surface_points(tgts))
    if gt_tsdf is None:
        from uniffield.data.gt_tsdf import ground_truth_tsdf

        def gt_tsdf(s: Scene, g: VoxelGrid, t: float) -> Any:
            return ground_truth_tsdf(s, g, truncation_voxels=t)

    gt = gt_tsdf(scene, grid, cfg.truncation)
    if teacher is not None and hasattr(teacher, "set_class_names"):
        names = scene.class_names()
        if names:
            teacher.set_class_names(names)
    refs = [scene.get_frame(int(i)) for i in ref_idx]
    ref, tgt = frames_tensors(refs), frames_tensors(tgts) if tgts else None
    if teacher is not None and tgts:
        feats = torch.from_numpy(np.stack([teacher.features(f) for f in tgts])).float()
    else:
        feats = torch.zeros((len(tgts), 0, 1, 1))
    out = {f"ref_{k}": v for k, v in ref.items()}
    if tgt is not None:
        out.update({f"tgt_{k}": v for k, v in tgt.items()})
    out.update(
        tgt_feature=feats,
        grid_origin=torch.tensor(grid.origin, dtype=torch.float32),
        grid_voxel_size=torch.tensor(grid.voxel_size, dtype=torch.float32),
        grid_dims=torch.tensor(grid.dims, dtype=torch.int64),
        gt_tsdf=torch.from_numpy(np.ascontiguousarray(gt.tsdf, dtype=np.float32)),
        gt_observed=torch.from_numpy(np.ascontiguousarray(gt.observed)),
    )
    return out


def grid_of(sample: dict[str, torch.Tensor]) -> VoxelGrid:
    """The :class:`VoxelGrid` of a sample (batch dimension, if any, removed)."""
    origin = sample["grid_origin"].reshape(-1, 3)[0].tolist()
    dims = sample["grid_dims"].reshape(-1, 3)[0].tolist()
    return VoxelGrid(tuple(origin), float(sample["grid_voxel_size"].reshape(-1)[0]), tuple(dims))


class SceneSampleDataset(Dataset):
    """A map-style dataset of training samples drawn from scenes.

    Args:
        make_scene: ``index -> Scene`` (e.g. a synthetic scene of the train split).
        num_scenes: number of distinct scenes.
        cfg: what each sample holds.
        samples_per_scene: samples drawn per scene per epoch (different frames and crops).
        seed: base seed; sample ``i`` of epoch ``e`` uses ``(seed, e, i)``.
        teacher: optional teacher for the target features.
    """

    def __init__(
        self,
        make_scene: Callable[[int], Scene],
        num_scenes: int,
        cfg: SampleConfig,
        samples_per_scene: int = 1,
        seed: int = 0,
        teacher: Any = None,
    ) -> None:
        if num_scenes < 1 or samples_per_scene < 1:
            raise ConfigError(
                f"data: num_scenes and samples_per_scene must be >= 1, got "
                f"{num_scenes}, {samples_per_scene}"
            )
        self.make_scene = make_scene
        self.num_scenes = int(num_scenes)
        self.cfg = cfg
        self.samples_per_scene = int(samples_per_scene)
        self.seed = int(seed)
        self.teacher = teacher
        self.epoch = 0
        self._scenes: dict[int, Scene] = {}

    def __len__(self) -> int:
        return self.num_scenes * self.samples_per_scene

    def scene(self, index: int) -> Scene:
        key = index % self.num_scenes
        if key not in self._scenes:
            self._scenes[key] = self.make_scene(key)
        return self._scenes[key]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng([self.seed, self.epoch, int(index)])
        return make_sample(self.scene(index), self.cfg, rng, self.teacher)
