"""`SyntheticScene`: the embedded procedural data set, with an on-disk frame cache.

World frame: z up, floor at ``z = 0``, metres. Camera poses are camera-to-world with OpenCV axes.
Scene ``i`` of split ``s`` uses seed ``SPLIT_OFFSETS[s] + i``, so splits never share a scene.

Cache layout (under ``root``, default ``$UNIFFIELD_CACHE`` or ``~/.cache/uniffield``)::

    synthetic/<name>-<hash>/spec.json          parameters, room and object list
    synthetic/<name>-<hash>/frame_00000.npz    rgb, depth, labels, instances, pose, K

``<hash>`` covers every generation and rendering parameter and the generator version. Every file
is written to a temporary file in the same folder and moved into place with ``os.replace``.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.data.base import Scene
from uniffield.data.synthetic.geometry import SceneMesh, SceneSDF, build_scene_mesh
from uniffield.data.synthetic.layout import CLASS_NAMES, Layout, ObjectInfo, generate_layout
from uniffield.data.synthetic.noise import apply_depth_noise
from uniffield.data.synthetic.paths import camera_path
from uniffield.data.synthetic.sensor import KinectSensor, exposure_drift
from uniffield.errors import ConfigError, InputError
from uniffield.io_utils import atomic_write, cache_root
from uniffield.types import Camera, Mesh, RGBDFrame, VoxelGrid

#: Bump when generated content changes; part of the cache key.
GENERATOR_VERSION = 1
#: First seed of each split.
SPLIT_OFFSETS: dict[str, int] = {"train": 0, "val": 1_000_000, "test": 2_000_000}
#: Focal length of the default 640-pixel-wide camera (ScanNet depth camera), pixels.
DEFAULT_FX = 577.0
DEFAULT_WIDTH = 640
#: Margin added around the room in :meth:`SyntheticScene.bounds`, metres.
BOUNDS_MARGIN = 0.05
_FRAME_KEYS = ("rgb", "depth", "labels", "instances", "pose", "K")


def _check_int(key: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ConfigError(f"dataset.{key}: expected an integer, got {value!r}")
    if value < minimum:
        raise ConfigError(f"dataset.{key}: must be >= {minimum}, got {value}")
    return int(value)


def _check_pos_float(key: str, value: Any) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"dataset.{key}: expected a number, got {value!r}") from None
    if not np.isfinite(v) or v <= 0:
        raise ConfigError(f"dataset.{key}: must be a positive number, got {value!r}")
    return v


class SyntheticScene(Scene):
    """One procedurally generated indoor scan.

    Args:
        split: ``"train"``, ``"val"`` or ``"test"``.
        scene: scene index within the split (``>= 0``, ``< 1_000_000``).
        root: cache folder; ``None`` means :func:`uniffield.io_utils.cache_root`. Frames go to
            ``<root>/synthetic/``.
        num_frames: number of frames along the camera path.
        width: image width, pixels.
        height: image height, pixels.
        fx: focal length in pixels; ``None`` means ``577 * width / 640``.
        fy: vertical focal length; ``None`` means ``fx * ... `` scaled like ``fx`` (``577 *
            width / 640``, square pixels).
        noise: apply the depth sensor noise model (:mod:`uniffield.data.synthetic.noise`).
        noise_scale: multiplier of the noise model's Gaussian sigma (only with ``noise``).
        sensor: the Kinect-like sensor model of depth and colour
            (:mod:`uniffield.data.synthetic.sensor`): ``None`` / ``"none"`` (off, the default),
            ``"kinect"``, or a mapping of :class:`~uniffield.data.synthetic.sensor.KinectSensor`
            parameters (with an optional ``model: kinect``). Not with ``noise``.
        appearance: ``"basic"`` (the default) or ``"rich"``: image-like textures, dark materials,
            soft shadows and light falloff (:mod:`uniffield.data.synthetic.render`).
        depth_max: hits farther than this (metres) have no depth, labels or colour.
        cache: keep rendered frames on disk under ``root``.
        **ignored: other dataset config keys (e.g. ``name``), ignored.

    Raises:
        ConfigError: naming the key, for a bad argument.
    """

    def __init__(
        self,
        split: str = "test",
        scene: int = 0,
        root: str | os.PathLike[str] | None = None,
        num_frames: int = 60,
        width: int = 640,
        height: int = 480,
        fx: float | None = None,
        fy: float | None = None,
        noise: bool = False,
        noise_scale: float = 1.0,
        sensor: Any = None,
        appearance: str = "basic",
        depth_max: float = 10.0,
        cache: bool = True,
        **ignored: Any,
    ) -> None:
        if split not in SPLIT_OFFSETS:
            raise ConfigError(
                f"dataset.split: unknown split {split!r}; choose from {sorted(SPLIT_OFFSETS)}"
            )
        self.split = split
        self.scene = _check_int("scene", scene, 0)
        if self.scene >= 1_000_000:
            raise ConfigError(f"dataset.scene: must be < 1000000, got {scene}")
        self.num_frames = _check_int("num_frames", num_frames, 1)
        self.width = _check_int("width", width, 1)
        self.height = _check_int("height", height, 1)
        self.fx = (
            DEFAULT_FX * self.width / DEFAULT_WIDTH if fx is None else _check_pos_float("fx", fx)
        )
        self.fy = self.fx if fy is None else _check_pos_float("fy", fy)
        if not isinstance(noise, bool | np.bool_):
            raise ConfigError(f"dataset.noise: expected true or false, got {noise!r}")
        self.noise = bool(noise)
        self.noise_scale = _check_pos_float("noise_scale", noise_scale)
        self.sensor: KinectSensor | None = KinectSensor.from_config(sensor)
        self._glossy = (
            self.sensor.glossy_table(list(CLASS_NAMES)) if self.sensor is not None else None
        )
        if self.sensor is not None and self.noise:
            raise ConfigError(
                "dataset.noise: the sensor model (dataset.sensor) has its own depth noise; set "
                "dataset.noise=false with dataset.sensor, or dataset.sensor=null with noise"
            )
        if appearance not in ("basic", "rich"):
            raise ConfigError(
                f"dataset.appearance: unknown appearance {appearance!r}; choose from "
                "['basic', 'rich']"
            )
        self.appearance = str(appearance)
        self.depth_max = _check_pos_float("depth_max", depth_max)
        if not isinstance(cache, bool | np.bool_):
            raise ConfigError(f"dataset.cache: expected true or false, got {cache!r}")
        self.cache = bool(cache)
        self.seed = SPLIT_OFFSETS[split] + self.scene
        self.name = f"synthetic-{split}-{self.scene:04d}"
        self.intrinsics = Camera.from_fov(self.width, self.height, self.fx, self.fy)

        self.layout: Layout = generate_layout(self.seed)
        self.poses = camera_path(self.layout, self.num_frames)
        self._sdf = SceneSDF(self.layout)
        self._mesh: SceneMesh | None = None
        self._renderer: Any = None
        self.cache_dir: Path | None = None
        if self.cache:
            base = Path(root) if root is not None else cache_root()
            self.cache_dir = base / "synthetic" / f"{self.name}-{self.cache_key()[:12]}"
            spec = self.cache_dir / "spec.json"
            if not spec.exists():
                text = json.dumps(self.spec(), indent=1).encode()
                atomic_write(spec, lambda t: t.write_bytes(text))

    # -- parameters and cache ------------------------------------------------------------------

    def params(self) -> dict[str, Any]:
        """Every parameter that changes generated content.

        ``sensor`` and ``appearance`` appear only when not at their defaults, so the scenes (and
        cache folders) of before they existed keep their keys.
        """
        out = {
            "version": GENERATOR_VERSION, "split": self.split, "scene": self.scene,
            "seed": self.seed, "num_frames": self.num_frames, "width": self.width,
            "height": self.height, "fx": self.fx, "fy": self.fy, "noise": self.noise,
            "noise_scale": self.noise_scale, "depth_max": self.depth_max,
        }  # fmt: skip
        if self.sensor is not None:
            out["sensor"] = self.sensor.as_dict()
        if self.appearance != "basic":
            out["appearance"] = self.appearance
        return out

    def cache_key(self) -> str:
        """SHA-1 hex digest of :meth:`params`."""
        return hashlib.sha1(json.dumps(self.params(), sort_keys=True).encode()).hexdigest()

    def spec(self) -> dict[str, Any]:
        """A JSON-able description: parameters, room and objects."""
        room = self.layout.room
        return {
            "params": self.params(),
            "room": {"polygon": room.polygon.tolist(), "height": room.height,
                     "l_shaped": room.is_l_shaped},
            "objects": [
                {"class": o.class_name, "instance": o.instance_id,
                 "bbox_min": o.bbox_min.tolist(), "bbox_max": o.bbox_max.tolist(),
                 "support": o.support_instance}
                for o in self.objects()
            ],
        }  # fmt: skip

    def frame_path(self, index: int) -> Path | None:
        """Cache file of frame ``index`` (``None`` without a cache)."""
        if self.cache_dir is None:
            return None
        return self.cache_dir / f"frame_{index:05d}.npz"

    # -- Scene API -----------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.num_frames

    def get_frame(self, index: int) -> RGBDFrame:
        """Frame ``index``: loaded from the cache, or rendered (and cached).

        Raises:
            InputError: when ``index`` is out of range.
        """
        index = self.check_index(index)
        path = self.frame_path(index)
        data = self._load(path) if path is not None else None
        if data is None:
            data = self.render_frame(index)
            if path is not None:
                atomic_write(path, lambda t: np.savez_compressed(t, **data))
        return self._to_frame(index, data)

    def render_all(self) -> int:
        """Render every frame not yet in the cache; returns how many were rendered."""
        n = 0
        for i in range(self.num_frames):
            path = self.frame_path(i)
            if path is None or not path.exists():
                n += 1
            self.get_frame(i)
        return n

    def gt_mesh(self) -> Mesh:
        """The whole scene as a mesh with per-vertex procedural colour and per-face class ids."""
        m = self.scene_mesh()
        if self.appearance == "rich":
            from uniffield.data.synthetic.materials import RICH_DARK_CLASSES, AlbedoShader
            from uniffield.data.synthetic.render import material_classes

            ids = [CLASS_NAMES.index(c) for c in RICH_DARK_CLASSES]
            dark = np.isin(material_classes(m), ids)
            shader = AlbedoShader(m.materials, rich=True, always_dark=dark)
            colors = shader(m.vertices, m.vertex_material, m.normals)
        else:
            colors = m.vertex_colors()
        return Mesh(
            m.vertices.astype(np.float32),
            m.faces.astype(np.int32),
            colors,
            m.face_class.astype(np.int32),
        )

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Room box ``(lower (3,), upper (3,))`` (inner wall faces, floor, ceiling) + 5 cm."""
        lo, hi = self.layout.room.bounds()
        return lo - BOUNDS_MARGIN, hi + BOUNDS_MARGIN

    def class_names(self) -> list[str]:
        return list(CLASS_NAMES)

    def objects(self) -> list[ObjectInfo]:
        """Every object instance (not walls, floor, ceiling) with its world bounding box."""
        return [o.info() for o in self.layout.objects]

    def sdf(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (metres) of ``(N, 3)`` world points, ``(N,)`` float32.

        Positive in the room's free space, negative inside objects and behind walls, floor and
        ceiling; exact in free space (see :mod:`uniffield.data.synthetic.geometry`).
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise InputError(f"{self.name}: sdf points must be (N, 3), got shape {p.shape}")
        return self._sdf(p).astype(np.float32)

    def gt_tsdf(self, grid: VoxelGrid, truncation: float, block: int = 32) -> np.ndarray:
        """``clip(sdf(voxel centres) / truncation, -1, 1)`` as ``(X, Y, Z)`` float32.

        Evaluated in ``block`` x ``block`` x ``block/2`` voxel chunks (bounded memory).
        """
        if not (np.isfinite(truncation) and truncation > 0):
            raise InputError(f"{self.name}: truncation must be positive, got {truncation}")
        dims = grid.dims
        out = np.empty(dims, dtype=np.float32)
        axes = [grid.origin[a] + (np.arange(dims[a]) + 0.5) * grid.voxel_size for a in range(3)]
        bz = max(1, block // 2)
        for i in range(0, dims[0], block):
            for j in range(0, dims[1], block):
                for k in range(0, dims[2], bz):
                    ax = [axes[0][i : i + block], axes[1][j : j + block], axes[2][k : k + bz]]
                    pts = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
                    d = self._sdf.block(pts.reshape(-1, 3)).reshape(pts.shape[:3])
                    out[i : i + block, j : j + block, k : k + bz] = np.clip(d / truncation, -1, 1)
        return out

    # -- rendering -----------------------------------------------------------------------------

    def scene_mesh(self) -> SceneMesh:
        """The renderable mesh (built once)."""
        if self._mesh is None:
            self._mesh = build_scene_mesh(self.layout, self._sdf)
        return self._mesh

    def renderer(self) -> Any:
        """The Open3D ray-casting renderer (built once; imports Open3D)."""
        if self._renderer is None:
            from uniffield.data.synthetic.render import Renderer

            self._renderer = Renderer(
                self.scene_mesh(), self.layout.light_pos, self.layout.light_power, self.appearance
            )
        return self._renderer

    def render_frame(self, index: int) -> dict[str, np.ndarray]:
        """Render frame ``index`` (no cache) as a dict of arrays (keys of the cache files)."""
        pose = self.poses[index]
        out = self.renderer().render(self.intrinsics, pose, self.width, self.height, self.depth_max)
        depth, rgb = out.depth, out.rgb
        if self.noise:
            rng = np.random.default_rng([self.seed, index, 0xD3])
            depth = apply_depth_noise(depth, out.cos_view, rng, self.noise_scale)
        if self.sensor is not None and self._glossy is not None:
            glossy = self._glossy[out.labels]  # label -1 (nothing): the table's last entry
            rng = np.random.default_rng([self.seed, index, 0x5E, 0])
            depth = self.sensor.apply_depth(depth, out.cos_view, out.albedo, glossy, self.fx, rng)
            rng = np.random.default_rng([self.seed, index, 0x5E, 1])
            rgb = self.sensor.apply_color(rgb, index, exposure_drift(self.seed), rng)
        return {
            "rgb": rgb,
            "depth": depth,
            "labels": out.labels,
            "instances": out.instances,
            "pose": pose.copy(),
            "K": self.intrinsics.copy(),
        }

    def render_view(self, camera: Camera) -> dict[str, np.ndarray]:
        """Noise-free ground truth at any camera (no sensor model; the scene's appearance):
        ``rgb`` float32 in [0, 1], ``depth`` metres, ``labels`` (H, W) class ids (-1 = none)."""
        out = self.renderer().render(
            camera.intrinsics, camera.pose, camera.width, camera.height, self.depth_max
        )
        return {"rgb": out.rgb.astype(np.float32) / 255.0, "depth": out.depth, "labels": out.labels}

    def _load(self, path: Path) -> dict[str, np.ndarray] | None:
        if not path.exists():
            return None
        try:
            with np.load(path) as z:
                data = {k: z[k] for k in _FRAME_KEYS}
        except (OSError, KeyError, ValueError, zipfile.BadZipFile, EOFError):
            return None  # unreadable leftover: render again
        if data["depth"].shape != (self.height, self.width):
            return None
        return data

    def _to_frame(self, index: int, d: dict[str, np.ndarray]) -> RGBDFrame:
        cam = Camera(d["K"], self.width, self.height, d["pose"])
        return RGBDFrame(
            d["rgb"],
            d["depth"],
            cam,
            frame_id=f"{self.name}/{index:05d}",
            labels=d["labels"],
            instances=d["instances"],
        )
