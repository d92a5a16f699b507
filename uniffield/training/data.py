"""Training samples: reference frames that build the volumes, target frames that supervise them.

One sample is one scene: ``m_ref`` random reference frames (their images go through the encoder
and are back-projected; their depth is fused into the input TSDF), ``m_tgt`` other frames as
rendering targets, a voxel grid (a random crop of the scene's grid during training, the full grid
at evaluation) and the ground-truth TSDF on it.

Real scans (``data.real``) have no labels and no exact geometry: their ground-truth TSDF is the
Atlas fusion of all their frames on the whole scene grid (:class:`FusedTargets`, cached), their
samples carry no teacher features (``tgt_feature_valid`` is false, the feature loss skips them),
and :class:`MixedSampleDataset` interleaves them with the synthetic samples. Frames of any size
are brought to ``data.image_size`` by :func:`resize_frame`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from uniffield.data.base import Scene
from uniffield.errors import ConfigError
from uniffield.types import RGBDFrame, VoxelGrid, scale_intrinsics

logger = logging.getLogger(__name__)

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
    "tgt_feature_valid",  # (T,) bool: the teacher gave this target's features (else D = 0)
    "real",  # () bool: a real scan (fused ground truth, no labels)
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
        image_size: ``(W, H)`` every frame of a sample is resized to (:func:`resize_frame`);
            ``None``: as read.
        ref_spacing: real scenes only: the chosen frames (references and targets) are at least
            this many frames apart when the sequence allows it (0: any frames).
        gt_depth_max: real scenes only: depth cap (metres) of the fused ground truth; also the
            cap of the depth the crop is centred on and the scene grid is fitted to.
    """

    m_ref: int = 10
    m_tgt: int = 2
    voxel_size: float = 0.08
    truncation: float = 3.0
    crop: tuple[int, int, int] | None = None
    multiple_of: int = 4
    image_size: tuple[int, int] | None = None
    ref_spacing: int = 0
    gt_depth_max: float = 3.0

    def __post_init__(self) -> None:
        if self.m_ref < 1 or self.m_tgt < 0:
            raise ConfigError(
                f"data: m_ref must be >= 1 and m_tgt >= 0, got {self.m_ref}, {self.m_tgt}"
            )
        if self.crop is not None:
            self.crop = tuple(int(c) for c in self.crop)  # type: ignore[assignment]
        if self.image_size is not None:
            size = tuple(int(v) for v in self.image_size)
            if len(size) != 2 or min(size) < 1:
                raise ConfigError(
                    f"data.image_size must be [W, H] (pixels) or null, got {self.image_size!r}"
                )
            self.image_size = size  # type: ignore[assignment]
        if int(self.ref_spacing) < 0:
            raise ConfigError(f"data.real_ref_spacing must be >= 0, got {self.ref_spacing}")
        if not float(self.gt_depth_max) > 0:
            raise ConfigError(f"data.real_gt_depth_max must be > 0, got {self.gt_depth_max}")


# --------------------------------------------------------------------------------------------
# Resizing frames
# --------------------------------------------------------------------------------------------


def nearest_indices(n_in: int, n_out: int) -> np.ndarray:
    """For each of ``n_out`` output pixels, the input pixel holding its centre.

    Pixel centres are at integers and an image of ``n`` pixels spans ``[-0.5, n - 0.5]`` (the
    convention of :func:`uniffield.types.scale_intrinsics`): output pixel ``u`` covers input
    ``[(u + 0.5) * s - 0.5 +- s / 2]`` with ``s = n_in / n_out``, and its centre lies in input
    pixel ``floor((u + 0.5) * s)``.
    """
    idx = np.floor((np.arange(n_out) + 0.5) * (n_in / n_out)).astype(np.int64)
    return np.clip(idx, 0, n_in - 1)


def _nearest(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = image.shape[:2]
    rows, cols = nearest_indices(h, size[1]), nearest_indices(w, size[0])
    return np.ascontiguousarray(image[rows[:, None], cols[None, :]])


def _area(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    h, w = rgb.shape[:2]
    shrink = size[0] <= w and size[1] <= h
    method = Image.Resampling.BOX if shrink else Image.Resampling.BILINEAR
    return np.asarray(Image.fromarray(rgb).resize(size, method), dtype=np.uint8)


def resize_frame(frame: RGBDFrame, size: tuple[int, int] | Sequence[int]) -> RGBDFrame:
    """``frame`` with colour, depth (and labels) at ``size = (W, H)``, intrinsics scaled exactly.

    - colour: area average (PIL ``BOX``: each output pixel the mean of the input area it covers;
      bilinear when enlarging);
    - depth, labels, instances: nearest, the input pixel holding the output pixel's centre
      (:func:`nearest_indices`): a depth is always a measured one, never a mix across a depth
      edge or with a missing (0) pixel;
    - cameras: :meth:`uniffield.types.Camera.scaled` (``fx * sx``, ``(cx + 0.5) * sx - 0.5``),
      for the colour intrinsics too when the frame has its own;
    - teacher ``features`` cover the same field of view and are kept.

    A frame already at ``size`` (colour and depth) is returned as it is (the same object).
    """
    w, h = (int(v) for v in size)
    depth_size = (frame.camera.width, frame.camera.height)
    color_size = (frame.rgb.shape[1], frame.rgb.shape[0])
    if depth_size == (w, h) and color_size == (w, h):
        return frame
    rgb = frame.rgb if color_size == (w, h) else _area(frame.rgb, (w, h))
    same = depth_size == (w, h)
    color_k = frame.color_intrinsics
    if color_k is not None:
        color_k = scale_intrinsics(color_k, color_size, (w, h))
    return RGBDFrame(
        rgb=rgb,
        depth=frame.depth if same else _nearest(frame.depth, (w, h)),
        camera=frame.camera if same else frame.camera.scaled(w, h),
        frame_id=frame.frame_id,
        color_intrinsics=color_k,
        labels=frame.labels if frame.labels is None or same else _nearest(frame.labels, (w, h)),
        instances=frame.instances
        if frame.instances is None or same
        else _nearest(frame.instances, (w, h)),
        features=frame.features,
    )


def scene_grid(
    scene: Scene, voxel_size: float, multiple_of: int, depth_max: float | None = None
) -> VoxelGrid:
    """The grid covering the scene's known bounds (synthetic) at ``voxel_size``; without known
    bounds (real scans), fitted to the depth of about 30 frames spread over the sequence (depths
    beyond ``depth_max`` ignored; ``None``: :func:`~uniffield.geometry.projection.estimate_bounds`'s
    default of 5 m)."""
    bounds = scene.bounds()
    if bounds is None:
        from uniffield.geometry.projection import estimate_bounds

        frames = [scene.get_frame(i) for i in range(0, len(scene), max(1, len(scene) // 30))]
        cap = {} if depth_max is None else {"depth_max": float(depth_max)}
        bounds = estimate_bounds(frames, percentile=0.5, margin=0.1, **cap)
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


def _surface_points(
    frames: list[RGBDFrame], stride: int = 8, depth_max: float | None = None
) -> np.ndarray | None:
    """World points of the frames' valid depth (every ``stride``-th pixel, depths up to
    ``depth_max`` when given), or ``None``."""
    if not frames:
        return None
    from uniffield.geometry.projection import backproject_depth

    cap = () if depth_max is None else (0.0, float(depth_max))
    pts = [
        backproject_depth(
            torch.from_numpy(f.depth),
            torch.from_numpy(f.camera.intrinsics).float(),
            torch.from_numpy(f.camera.pose).float(),
            stride,
            *cap,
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


def choose_frames(
    n: int, m_ref: int, m_tgt: int, rng: np.random.Generator, spacing: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Sorted reference and target frame indices among ``n`` frames, all distinct.

    ``spacing = 0``: the first ``m_ref`` of a random permutation are the references, the next
    ``m_tgt`` the targets (the synthetic recipe). ``spacing > 0``: the permutation is walked and a
    frame kept only when it is at least ``spacing`` frames away from every frame kept so far
    (near-duplicate consecutive frames of a hand-held scan add little); when the sequence is too
    short for that, the remaining frames are filled in permutation order.
    """
    need = m_ref + m_tgt
    order = rng.permutation(n)
    if spacing > 0:
        kept: list[int] = []
        for i in order:
            if all(abs(int(i) - j) >= spacing for j in kept):
                kept.append(int(i))
                if len(kept) == need:
                    break
        if len(kept) < need:
            taken = set(kept)
            kept += [int(i) for i in order if int(i) not in taken][: need - len(kept)]
        order = np.asarray(kept, dtype=np.int64)
    return np.sort(order[:m_ref]), np.sort(order[m_ref:need])


def needs_labels(teacher: Any) -> bool:
    """Whether ``teacher`` makes its features from per-pixel labels and class names
    (``teacher=label_embedding``), so that unlabelled frames get none."""
    return hasattr(teacher, "set_class_names")


def make_sample(
    scene: Scene,
    cfg: SampleConfig,
    rng: np.random.Generator,
    teacher: Any = None,
    gt_tsdf: Callable[[Scene, VoxelGrid, float], Any] | None = None,
    *,
    grid: VoxelGrid | None = None,
    real: bool = False,
) -> dict[str, torch.Tensor]:
    """Draw one training sample from ``scene`` (see :data:`SAMPLE_KEYS`).

    Args:
        scene: the scene; needs at least ``m_ref + m_tgt`` frames.
        cfg: what to draw.
        rng: the random generator (reference / target choice, crop).
        teacher: optional teacher; ``teacher.features(frame)`` gives the target features.
        gt_tsdf: ``(scene, grid, truncation_voxels) -> GroundTruthTSDF``; default
            :func:`uniffield.data.gt_tsdf.ground_truth_tsdf`.
        grid: the scene's grid, when already known (default :func:`scene_grid`).
        real: a real scan: frames chosen with ``cfg.ref_spacing``, the crop centred on target
            depth up to ``cfg.gt_depth_max``, and no teacher features when the teacher needs
            labels the scene does not have (``tgt_feature_valid`` false).
    """
    n = len(scene)
    need = cfg.m_ref + cfg.m_tgt
    if n < need:
        raise ConfigError(f"{scene.name}: {n} frames, but m_ref + m_tgt = {need} are needed")
    ref_idx, tgt_idx = choose_frames(
        n, cfg.m_ref, cfg.m_tgt, rng, int(cfg.ref_spacing) if real else 0
    )
    if grid is None:
        grid = scene_grid(scene, cfg.voxel_size, cfg.multiple_of)

    def frame(i: Any) -> RGBDFrame:
        f = scene.get_frame(int(i))
        return f if cfg.image_size is None else resize_frame(f, cfg.image_size)

    tgts = [frame(i) for i in tgt_idx]
    if cfg.crop is not None:
        cap = float(cfg.gt_depth_max) if real else None
        grid = crop_grid(grid, cfg.crop, rng, _surface_points(tgts, depth_max=cap))
    if gt_tsdf is None:
        from uniffield.data.gt_tsdf import ground_truth_tsdf

        def gt_tsdf(s: Scene, g: VoxelGrid, t: float) -> Any:
            return ground_truth_tsdf(s, g, truncation_voxels=t)

    gt = gt_tsdf(scene, grid, cfg.truncation)
    names = scene.class_names()
    labelled = bool(names) and all(f.labels is not None for f in tgts)
    use_teacher = teacher is not None and bool(tgts)
    if real and use_teacher and needs_labels(teacher) and not labelled:
        use_teacher = False  # no labels, no class names: this teacher has nothing to give
    if teacher is not None and needs_labels(teacher) and names and (use_teacher or not real):
        teacher.set_class_names(names)
    refs = [frame(i) for i in ref_idx]
    ref, tgt = frames_tensors(refs), frames_tensors(tgts) if tgts else None
    if use_teacher:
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
        tgt_feature_valid=torch.full((len(tgts),), use_teacher, dtype=torch.bool),
        real=torch.tensor(bool(real)),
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


# --------------------------------------------------------------------------------------------
# Real scans: fused targets, and the mixed dataset
# --------------------------------------------------------------------------------------------


class FusedTargets:
    """The ground-truth TSDF of a real scan, fused once on its whole grid and cropped per sample.

    The Atlas recipe (:func:`uniffield.data.gt_tsdf.ground_truth_tsdf`): every frame of the
    sequence at its native resolution, depth capped at ``depth_max``, truncation 3 voxels, cached
    on disk under ``cache_root/gt_tsdf/`` keyed on the scene's files, the grid, the truncation and
    the depth cap (and kept in memory after the first use). A crop on the same lattice
    (:func:`crop_grid`) is an exact slice of it.

    Args:
        grid: the scene's grid (:func:`scene_grid`).
        depth_max: depth cap of the fusion, metres.
        cache_root: cache folder; ``None``: :func:`uniffield.io_utils.cache_root`.
    """

    def __init__(
        self, grid: VoxelGrid, depth_max: float, cache_root: str | Path | None = None
    ) -> None:
        self.grid = grid
        self.depth_max = float(depth_max)
        self.cache_root = cache_root
        self._full: Any = None
        #: seconds the first :meth:`full` call took (fusion, or reading the cache)
        self.seconds: float | None = None

    def full(self, scene: Scene, truncation_voxels: float) -> Any:
        """The :class:`~uniffield.data.gt_tsdf.GroundTruthTSDF` on the whole grid."""
        if self._full is None:
            from uniffield.data.gt_tsdf import ground_truth_tsdf
            from uniffield.io_utils import cache_root

            root = Path(self.cache_root) if self.cache_root is not None else cache_root()
            t0 = time.perf_counter()
            self._full = ground_truth_tsdf(
                scene, self.grid, truncation_voxels, self.depth_max, cache_root=root
            )
            self.seconds = time.perf_counter() - t0
            logger.info(
                "%s: ground-truth TSDF on %s voxels of %.3g m (depth up to %.3g m, %d frames): "
                "%.1f s, %.1f%% of the voxels observed",
                scene.name,
                "x".join(map(str, self.grid.dims)),
                self.grid.voxel_size,
                self.depth_max,
                len(scene),
                self.seconds,
                100.0 * float(self._full.observed.mean()),
            )
        return self._full

    def __call__(self, scene: Scene, grid: VoxelGrid, truncation_voxels: float) -> Any:
        from uniffield.data.gt_tsdf import GroundTruthTSDF

        full = self.full(scene, truncation_voxels)
        if grid == self.grid:
            return full
        offset = (grid.lower - self.grid.lower) / self.grid.voxel_size
        start = np.round(offset).astype(int)
        stop = start + np.asarray(grid.dims)
        if (
            abs(grid.voxel_size - self.grid.voxel_size) > 1e-9
            or np.abs(offset - start).max() > 1e-4
            or start.min() < 0
            or np.any(stop > np.asarray(self.grid.dims))
        ):
            raise ConfigError(f"{scene.name}: grid {grid} is not a crop of the scene grid")
        box = tuple(slice(int(a), int(b)) for a, b in zip(start, stop))
        return GroundTruthTSDF(
            np.ascontiguousarray(full.tsdf[box]),
            np.ascontiguousarray(full.observed[box]),
            grid,
            full.truncation,
            full.source,
        )


def interleave(n_synthetic: int, n_real: int) -> np.ndarray:
    """Which of ``n_synthetic + n_real`` sample positions are real: spread evenly (Bresenham),
    position ``i`` is real when ``floor((i + 1) * n_real / n) > floor(i * n_real / n)``, so every
    window of ``w`` consecutive positions holds ``w * n_real / n`` real ones up to one."""
    n = n_synthetic + n_real
    i = np.arange(n, dtype=np.int64)
    return ((i + 1) * n_real) // max(n, 1) > (i * n_real) // max(n, 1)


def real_sample_count(n_synthetic: int, fraction: float, n_real_scenes: int, per_scene: int) -> int:
    """Real samples per epoch so that they make ``fraction`` of it next to ``n_synthetic``
    synthetic samples; without synthetic samples (or ``fraction = 1``) each real scene gives
    ``per_scene``."""
    if n_real_scenes == 0 or fraction <= 0:
        return 0
    if n_synthetic == 0 or fraction >= 1:
        return n_real_scenes * per_scene
    return max(1, int(round(n_synthetic * fraction / (1.0 - fraction))))


class MixedSampleDataset(Dataset):
    """Synthetic samples and samples of real scans, interleaved.

    The epoch holds ``n_synthetic`` synthetic samples (exactly those of the
    :class:`SceneSampleDataset` given, in its order and with its seeds) and ``n_real`` real ones
    at the positions :func:`interleave` marks. Real sample ``k`` (the ``k``-th real position)
    comes from real scene ``k % len(real)`` with the random generator
    ``(seed, epoch, k, 1)``; the loader's shuffle (seeded by the run's seed) then mixes them.

    Args:
        synthetic: the synthetic samples, or ``None``.
        real: ``index -> Scene`` makers of the real scans (built on first use).
        n_real: real samples per epoch.
        cfg: what each real sample holds (``crop``, ``image_size``, ``ref_spacing``...).
        seed: base seed of the real samples.
        teacher: the teacher (real scans without labels get no features from a label teacher).
        cache_root: ground-truth TSDF cache (``None``: the default).
    """

    def __init__(
        self,
        synthetic: SceneSampleDataset | None,
        real: Sequence[Callable[[], Scene]],
        n_real: int,
        cfg: SampleConfig,
        seed: int = 0,
        teacher: Any = None,
        cache_root: str | Path | None = None,
    ) -> None:
        n_syn = len(synthetic) if synthetic is not None else 0
        if n_real and not real:
            raise ConfigError("data: real samples asked for, but data.real is empty")
        if n_syn + int(n_real) < 1:
            raise ConfigError("data: no samples (no synthetic scenes and no real scans)")
        self.synthetic = synthetic
        self.real = list(real)
        self.cfg = cfg
        self.seed = int(seed)
        self.teacher = teacher
        self.cache_root = cache_root
        self.is_real = interleave(n_syn, int(n_real))
        self._ordinal = np.cumsum(self.is_real) - self.is_real  # real positions before i
        self._scenes: dict[int, Scene] = {}
        self._targets: dict[int, FusedTargets] = {}
        self._epoch = 0

    @property
    def epoch(self) -> int:
        return self._epoch

    @epoch.setter
    def epoch(self, value: int) -> None:
        self._epoch = int(value)
        if self.synthetic is not None:
            self.synthetic.epoch = int(value)

    @property
    def n_real(self) -> int:
        return int(self.is_real.sum())

    def __len__(self) -> int:
        return len(self.is_real)

    def real_scene(self, r: int) -> tuple[Scene, FusedTargets]:
        """Real scan ``r`` and its fused targets (built once)."""
        if r not in self._scenes:
            scene = self.real[r]()
            grid = scene_grid(
                scene, self.cfg.voxel_size, self.cfg.multiple_of, self.cfg.gt_depth_max
            )
            self._scenes[r] = scene
            self._targets[r] = FusedTargets(grid, self.cfg.gt_depth_max, self.cache_root)
        return self._scenes[r], self._targets[r]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        index = int(index)
        k = int(self._ordinal[index])
        if not self.is_real[index]:
            assert self.synthetic is not None
            return self.synthetic[index - k]
        scene, targets = self.real_scene(k % len(self.real))
        rng = np.random.default_rng([self.seed, self._epoch, k, 1])
        return make_sample(
            scene, self.cfg, rng, self.teacher, targets, grid=targets.grid, real=True
        )
