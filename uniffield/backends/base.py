"""The volume backend interface: named multi-channel voxel volumes plus classical TSDF fusion.

A backend stores volumes ``(C, X, Y, Z)`` over a :class:`~uniffield.types.VoxelGrid`. The TSDF
fusion keeps three of them, ``"tsdf"`` (1 channel, units of the truncation distance, ``[-1, 1]``,
positive in observed free space, negative behind surfaces), ``"weight"`` (1 channel, 0 =
unobserved) and ``"color"`` (3 channels, ``[0, 1]``). The learned field adds its own (feature mean,
variance, count) with :meth:`VolumeBackend.add_volume`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any

import torch
from torch import Tensor

from uniffield.errors import ConfigError, InputError, MemoryBudgetError
from uniffield.types import Mesh, RGBDFrame, VoxelGrid


def torch_dtype(name: Any) -> torch.dtype:
    """``"float16"`` (or a torch dtype) to the torch dtype; a clear error otherwise."""
    if isinstance(name, torch.dtype):
        return name
    dtype = getattr(torch, str(name), None)
    if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
        raise ConfigError(
            f"backend.dtype: {name!r} is not a torch floating dtype (float16, bfloat16, float32)"
        )
    return dtype


#: Names of the volumes the TSDF fusion owns.
TSDF_VOLUMES = ("tsdf", "weight", "color")


def estimate_bytes(grid: VoxelGrid, channels: int, bytes_per_value: int = 4) -> int:
    """Bytes that ``channels`` dense volumes on ``grid`` need (before allocating them)."""
    return grid.num_voxels * int(channels) * int(bytes_per_value)


def check_memory_budget(
    grid: VoxelGrid, channels: dict[str, int], bytes_per_value: int, budget_gb: float
) -> int:
    """Refuse, before allocating, volumes that would need more than ``budget_gb``.

    Args:
        grid: the voxel grid.
        channels: channels per volume (``{"tsdf": 1, "weight": 1, "color": 3, "feature": 32}``).
        bytes_per_value: storage size of one value (4 for float32, 2 for float16).
        budget_gb: the budget in GB (1e9 bytes).

    Returns:
        The estimate in bytes.

    Raises:
        MemoryBudgetError: with the estimate and what to change.
    """
    total = sum(channels.values())
    need = estimate_bytes(grid, total, bytes_per_value)
    if need > budget_gb * 1e9:
        parts = ", ".join(f"{k} {v}" for k, v in channels.items())
        raise MemoryBudgetError(
            f"the grid {grid.dims} ({grid.num_voxels:,} voxels at {grid.voxel_size} m) with "
            f"{total} channels ({parts}) of {bytes_per_value} bytes needs about "
            f"{need / 1e9:.2f} GB, more than grid.memory_budget_gb={budget_gb:g}. Options: "
            "coarser voxels (grid.voxel_size; doubling it needs 8x less), a crop of the scene "
            "(grid.origin and grid.dims), fewer channels, a 16-bit storage dtype "
            "(backend.dtype=float16), or a larger budget"
        )
    return need


class VolumeBackend(ABC):
    """Storage of named voxel volumes and TSDF + colour fusion into them.

    :attr:`live_volumes` says whether :meth:`volume` returns the storage itself (writes reach
    the backend: the dense backend) or a dense copy (the sparse one).

    Args:
        grid: the voxel grid.
        truncation: truncation distance in voxels (metres: ``truncation * grid.voxel_size``).
        max_weight: cap of the per-voxel weight (``inf``, Open3D's behaviour, for none; a finite
            cap makes old observations fade so the volume can follow changes).
        depth_min: depths below this are ignored, metres.
        depth_max: depths above this are ignored, metres (pass the same to Open3D's
            ``depth_max`` when comparing).
        device: torch device of the volumes.
        dtype: storage dtype of the float volumes (arithmetic is float32).
    """

    #: :meth:`volume` returns live storage (see the class docstring).
    live_volumes: bool = True

    def __init__(
        self,
        grid: VoxelGrid,
        truncation: float = 3.0,
        max_weight: float = math.inf,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
    ) -> None:
        if not isinstance(grid, VoxelGrid):
            raise InputError(f"backend: grid must be a VoxelGrid, got {type(grid).__name__}")
        if not (truncation > 0 and math.isfinite(truncation)):
            raise InputError(
                f"backend: truncation must be a positive number of voxels, got {truncation}"
            )
        if not max_weight >= 1:
            raise InputError(f"backend: max_weight must be >= 1, got {max_weight}")
        if not 0 <= depth_min < depth_max:
            raise InputError(
                f"backend: need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}"
            )
        self.grid = grid
        self.truncation = float(truncation)
        self.max_weight = float(max_weight)
        self.depth_min = float(depth_min)
        self.depth_max = float(depth_max)
        self.device = torch.device(device)
        self.dtype = dtype
        self.frames_integrated = 0
        self._volumes: dict[str, Tensor] = {}
        self.add_volume("tsdf", 1, fill=1.0)
        self.add_volume("weight", 1, fill=0.0)
        self.add_volume("color", 3, fill=0.0)

    # ----------------------------------------------------------------- named volumes
    @property
    def truncation_m(self) -> float:
        """Truncation distance in metres."""
        return self.truncation * self.grid.voxel_size

    def add_volume(
        self, name: str, channels: int, fill: float = 0.0, dtype: torch.dtype | None = None
    ) -> Tensor:
        """Allocate a ``(channels, X, Y, Z)`` volume filled with ``fill`` and return it.

        Raises:
            InputError: when ``name`` exists already or ``channels < 1``.
        """
        if name in self._volumes:
            raise InputError(f"backend: volume {name!r} exists already")
        if int(channels) < 1:
            raise InputError(f"backend: volume {name!r} needs >= 1 channel, got {channels}")
        vol = self._allocate(int(channels), float(fill), dtype or self.dtype)
        self._volumes[name] = vol
        return vol

    def _allocate(self, channels: int, fill: float, dtype: torch.dtype) -> Tensor:
        return torch.full((channels, *self.grid.dims), fill, dtype=dtype, device=self.device)

    def volume(self, name: str) -> Tensor:
        """The ``(C, X, Y, Z)`` volume ``name`` (a live view: writes go to the backend).

        Raises:
            InputError: naming the available volumes when ``name`` is unknown.
        """
        try:
            return self._volumes[name]
        except KeyError:
            raise InputError(
                f"backend: no volume {name!r}; available: {sorted(self._volumes)}"
            ) from None

    def has_volume(self, name: str) -> bool:
        return name in self._volumes

    @property
    def volume_names(self) -> list[str]:
        return list(self._volumes)

    # ----------------------------------------------------------------- TSDF
    @abstractmethod
    def integrate(self, frame: RGBDFrame) -> None:
        """Fuse a frame's depth into the TSDF and its colour into the colour volume.

        Raises:
            InputError: naming the frame when it is malformed; the volumes are then unchanged.
        """

    def tsdf(self) -> Tensor:
        """``(X, Y, Z)`` TSDF in units of the truncation distance, ``[-1, 1]``."""
        return self.volume("tsdf")[0]

    def weight(self) -> Tensor:
        """``(X, Y, Z)`` fusion weight; 0 marks unobserved voxels."""
        return self.volume("weight")[0]

    def color(self) -> Tensor:
        """``(3, X, Y, Z)`` fused colour in ``[0, 1]``."""
        return self.volume("color")

    def extract_mesh(self, min_weight: float = 0.0) -> Mesh:
        """Coloured marching-cubes mesh of the zero level set over voxels with weight >
        ``min_weight`` (see :func:`uniffield.geometry.mesh.extract_mesh`)."""
        from uniffield.geometry.mesh import extract_mesh

        return extract_mesh(
            self.tsdf(), self.weight(), self.grid, color=self.color(), min_weight=min_weight
        )

    def memory_bytes(self) -> int:
        """Bytes held by all volumes."""
        return sum(v.numel() * v.element_size() for v in self._volumes.values())

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Tensor]:
        """Plain tensors: every volume as ``volumes.<name>``, the grid and the settings."""
        sd: dict[str, Tensor] = {f"volumes.{k}": v for k, v in self._volumes.items()}
        return {**sd, **self._state_header()}

    def _state_header(self) -> dict[str, Tensor]:
        """The entries of every backend's state: the grid, the frame count and the settings."""
        return {
            "grid.origin": torch.tensor(self.grid.origin, dtype=torch.float64),
            "grid.voxel_size": torch.tensor(self.grid.voxel_size, dtype=torch.float64),
            "grid.dims": torch.tensor(self.grid.dims, dtype=torch.int64),
            "frames_integrated": torch.tensor(self.frames_integrated, dtype=torch.int64),
            "settings": torch.tensor(
                [self.truncation, self.max_weight, self.depth_min, self.depth_max],
                dtype=torch.float64,
            ),
        }

    @staticmethod
    def _state_grid(state: dict[str, Any], who: str) -> VoxelGrid:
        """The grid of a state.

        Raises:
            InputError: naming ``who`` and the missing key.
        """
        try:
            return VoxelGrid(
                tuple(torch.as_tensor(state["grid.origin"]).tolist()),
                float(state["grid.voxel_size"]),
                tuple(torch.as_tensor(state["grid.dims"]).tolist()),
            )
        except KeyError as e:
            raise InputError(f"{who}: missing key {e}") from None

    def _restore_header(self, state: dict[str, Any]) -> None:
        """The settings and the frame count of a state (after it was checked)."""
        if "settings" in state:
            s = torch.as_tensor(state["settings"]).tolist()
            self.truncation, self.max_weight, self.depth_min, self.depth_max = map(float, s)
        self.frames_integrated = int(state.get("frames_integrated", 0))

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` output (volumes are copied to this backend's device).

        Raises:
            InputError: when the state's grid differs from this backend's or a volume has the
                wrong spatial shape.
        """
        grid = self._state_grid(state, "backend state")
        if grid != self.grid:
            raise InputError(f"backend state: grid {grid} differs from this backend's {self.grid}")
        vols = {k[len("volumes.") :]: v for k, v in state.items() if k.startswith("volumes.")}
        for name, v in vols.items():
            if tuple(v.shape[1:]) != self.grid.dims or v.ndim != 4:
                raise InputError(
                    f"backend state: volume {name!r} has shape {tuple(v.shape)}, "
                    f"expected (C, {', '.join(map(str, self.grid.dims))})"
                )
        self._volumes = {k: v.to(self.device).clone() for k, v in vols.items()}
        self._restore_header(state)
