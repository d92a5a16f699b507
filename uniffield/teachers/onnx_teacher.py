"""A teacher that runs an ONNX image model (``teacher=onnx``, ``maskclip_onnx``, ``dino_onnx``).

No weights can be downloaded on the machines UniFField runs on, so MaskCLIP or DINO is exported
to ONNX once, elsewhere, with the scripts in ``contrib/`` (``export_maskclip_onnx.py``,
``export_dino_onnx.py``), and the file is passed as ``teacher.path``. The model takes one
``(1, 3, H, W)`` float32 image, normalised with ``mean`` / ``std``, and returns ``(1, C, h, w)``
dense features (NCHW); the teacher returns them L2-normalised per pixel. onnxruntime is imported,
and the file opened, on first use; its input and output signature are checked then.

Every teacher declares the *embedding space* of its features (:attr:`OnnxTeacher.space`): a text
query needs a text encoder of the same space (:mod:`uniffield.search.space`). The export scripts
write a sidecar ``<model>.json`` next to the ``.onnx`` file with the space, the feature size, the
normalisation and (MaskCLIP) the text tower's file; the teacher reads the space from it unless
``space`` is set.
"""

from __future__ import annotations

import json
import math
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.errors import ConfigError, InputError
from uniffield.teachers.label_embedding import l2_normalize, upsample_features
from uniffield.types import RGBDFrame

#: CLIP's image normalisation (MaskCLIP).
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
#: ImageNet normalisation (DINO).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

#: How to get a model file, for error messages.
EXPORT_HINT = (
    "any ONNX model mapping a (1, 3, H, W) image to a (1, D, h, w) feature map works; export "
    "MaskCLIP with contrib/export_maskclip_onnx.py or DINO with contrib/export_dino_onnx.py (on a "
    "machine with internet access, see contrib/README.md), copy the file here and pass "
    "teacher.path=/path/to/model.onnx"
)


def sidecar_path(model: str | os.PathLike[str]) -> Path:
    """The metadata file the export scripts write beside ``model``: ``<stem>.json``."""
    return Path(model).with_suffix(".json")


def read_sidecar(model: str | os.PathLike[str] | None) -> dict[str, Any]:
    """The export scripts' metadata of ``model`` (``{}`` when there is none).

    Raises:
        InputError: when the sidecar exists but is not a JSON object.
    """
    if model is None:
        return {}
    p = sidecar_path(Path(model).expanduser())
    if not p.is_file():
        return {}
    try:
        data = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(
            f"teacher: the model's metadata {str(p)!r} is not readable JSON ({e})"
        ) from None
    if not isinstance(data, dict):
        raise InputError(f"teacher: the model's metadata {str(p)!r} must be a JSON object")
    return data


def open_session(path: Path, threads: int | None, providers: Sequence[str] | None, who: str) -> Any:
    """An onnxruntime ``InferenceSession`` of ``path``: ``threads`` intra-op threads (``None``:
    onnxruntime's default), ``providers`` (``None``: CUDA when available, else CPU).

    Raises:
        ConfigError: without onnxruntime.
        InputError: when the file does not load; both messages start with ``who``.
    """
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ConfigError(f"{who} needs onnxruntime ({e}); pip install onnxruntime") from None
    opts = ort.SessionOptions()
    if threads is not None:
        opts.intra_op_num_threads = threads
    chosen = list(providers or [])
    if not chosen:
        available = ort.get_available_providers()
        chosen = [x for x in ("CUDAExecutionProvider", "CPUExecutionProvider") if x in available]
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=chosen)
    except Exception as e:  # onnxruntime raises its own exception types
        raise InputError(f"{who}: cannot load ONNX model {str(path)!r}: {e}") from None


def preprocess(
    rgb: np.ndarray, size: tuple[int, int], mean: Sequence[float], std: Sequence[float]
) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 image as a normalised ``(1, 3, size[0], size[1])`` float32 batch.

    Resizing is bilinear with antialiasing (``align_corners=False``).
    """
    import torch
    import torch.nn.functional as F

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 255.0
    if tuple(x.shape[-2:]) != tuple(size):
        x = F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return ((x - m) / s).numpy().astype(np.float32)


def tile_starts(length: int, tile: int, overlap: float, step: int) -> list[int]:
    """Start offsets of tiles of ``tile`` pixels covering ``length`` (a multiple of ``step``),
    neighbours overlapping by at least ``overlap`` of a tile, every start a multiple of ``step``
    (so that tiles' feature grids line up); the last tile ends at ``length``."""
    if length <= tile:
        return [0]
    stride = max(step, int(tile * (1.0 - overlap)) // step * step)
    n = math.ceil((length - tile) / stride) + 1
    starts = np.linspace(0, length - tile, n)
    return sorted({int(round(s / step)) * step for s in starts})


class OnnxTeacher:
    """Dense features of a frame's colour image from an ONNX model.

    Args:
        path: the ``.onnx`` file; ``None`` is allowed at build time (so configs compose) and
            fails with instructions on first use.
        input_size: ``(H, W)`` the image is resized to (the tile size with ``tile``); ``None``:
            the model's fixed input size, or, for a model with dynamic axes, the image size
            rounded to a multiple of ``multiple``.
        mean: per-channel mean of the normalisation, RGB in ``[0, 1]``.
        std: per-channel standard deviation.
        output: name of the model output holding the features; ``None``: the first output.
        dim: the feature size C, known before the model is opened (a feature head needs it);
            checked against the model on load. ``None``: read from the model (its output shape,
            or one dummy run).
        multiple: see ``input_size`` (the patch size: 16 for a ViT-B/16, 14 for a ViT-S/14).
        threads: onnxruntime intra-op threads; ``None``: onnxruntime's default.
        providers: onnxruntime execution providers; ``None``: CUDA when available, else CPU.
        tile: run the model on overlapping tiles of the model's input size instead of resizing
            the whole image to it (large images keep their detail and aspect ratio); the tiles'
            features are averaged where they overlap.
        tile_overlap: the least overlap of neighbouring tiles, a fraction of a tile.
        space: the embedding space of the features (``clip-vit-b16``, ``dino-vits14``...);
            ``None``: the model's sidecar metadata's, else ``default_space``.
        default_space: see ``space`` (the presets set it).
        name: the teacher's name in messages (``onnx``, ``maskclip_onnx``, ``dino_onnx``).
    """

    def __init__(
        self,
        path: str | os.PathLike[str] | None,
        input_size: Sequence[int] | None = None,
        mean: Sequence[float] = CLIP_MEAN,
        std: Sequence[float] = CLIP_STD,
        output: str | None = None,
        dim: int | None = None,
        multiple: int = 16,
        threads: int | None = None,
        providers: Sequence[str] | None = None,
        tile: bool = False,
        tile_overlap: float = 0.25,
        space: str | None = None,
        default_space: str = "onnx",
        name: str = "onnx",
    ) -> None:
        self.name = str(name)
        self.path = str(path) if path is not None else None
        if input_size is not None:
            size = tuple(int(v) for v in input_size)
            if len(size) != 2 or min(size) < 1:
                raise ConfigError(f"teacher.input_size must be [H, W] or null, got {input_size!r}")
            self.input_size: tuple[int, int] | None = (size[0], size[1])
        else:
            self.input_size = None
        self.mean = tuple(float(v) for v in mean)
        self.std = tuple(float(v) for v in std)
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ConfigError(
                f"teacher.mean and teacher.std must be 3 numbers each (std > 0), got {mean}, {std}"
            )
        if int(multiple) < 1:
            raise ConfigError(f"teacher.multiple must be >= 1, got {multiple}")
        if not 0.0 <= float(tile_overlap) < 1.0:
            raise ConfigError(f"teacher.tile_overlap must be in [0, 1), got {tile_overlap}")
        if space is not None and (not isinstance(space, str) or not space.strip()):
            raise ConfigError(f"teacher.space must be a non-empty name or null, got {space!r}")
        self.output = output
        self.multiple = int(multiple)
        self.threads = None if threads is None else int(threads)
        self.providers = None if providers is None else tuple(providers)
        self.tile = bool(tile)
        self.tile_overlap = float(tile_overlap)
        self._space = space
        self.default_space = str(default_space)
        self._dim = None if dim is None else int(dim)
        self._session: Any = None
        self._lock = threading.Lock()

    # -- what the features are -----------------------------------------------------------------
    @property
    def metadata(self) -> dict[str, Any]:
        """The export scripts' sidecar ``<model>.json`` (``{}`` without one)."""
        return read_sidecar(self.path)

    @property
    def space(self) -> str:
        """The embedding space of the features (a text query needs a text encoder of it)."""
        if self._space is not None:
            return self._space
        return str(self.metadata.get("space") or self.default_space)

    @property
    def text_model(self) -> Path | None:
        """The text tower exported with this image model (MaskCLIP), from the sidecar; ``None``
        for visual-only models (DINO)."""
        name = self.metadata.get("text_model")
        if not name or self.path is None:
            return None
        return Path(self.path).expanduser().parent / str(name)

    # -- model -------------------------------------------------------------------------------
    def _file(self) -> Path:
        if self.path is None:
            raise ConfigError(
                f"teacher={self.name}: no model file set (teacher.path is null); {EXPORT_HINT}"
            )
        p = Path(self.path).expanduser()
        if not p.is_file():
            raise InputError(
                f"teacher={self.name}: ONNX model file {str(p)!r} does not exist; {EXPORT_HINT}"
            )
        return p

    def session(self) -> Any:
        """The onnxruntime ``InferenceSession`` (created, and its signature checked, on first
        use)."""
        with self._lock:
            if self._session is not None:
                return self._session
            p = self._file()
            sess = open_session(p, self.threads, self.providers, f"teacher={self.name}")
            self._check_signature(sess, p)
            self._session = sess
            return sess

    def _check_signature(self, sess: Any, p: Path) -> None:
        """One float ``(1, 3, H, W)`` input and a 4-d feature output, or an error naming what
        was expected and what the file has."""
        inputs, outputs = sess.get_inputs(), sess.get_outputs()
        names = [o.name for o in outputs]
        if self.output is not None and self.output not in names:
            raise InputError(
                f"teacher.output={self.output!r} is not an output of {str(p)!r}; outputs: {names}"
            )
        out = outputs[names.index(self.output) if self.output is not None else 0]

        def fixed(v: Any, want: int) -> bool:
            return not isinstance(v, int) or v == want

        shape = list(inputs[0].shape) if len(inputs) == 1 else []
        ok_in = (
            len(inputs) == 1
            and len(shape) == 4
            and fixed(shape[0], 1)
            and fixed(shape[1], 3)
            and inputs[0].type == "tensor(float)"
        )
        ok_out = len(out.shape) == 4 and fixed(out.shape[0], 1)
        if not (ok_in and ok_out):
            has_in = ", ".join(f"{i.name} {i.type} {list(i.shape)}" for i in inputs)
            raise InputError(
                f"teacher={self.name}: ONNX model {str(p)!r} must take one float image "
                f"(1, 3, H, W) and return (1, C, h, w) features; it takes {has_in or 'nothing'} "
                f"and returns {out.name} {out.type} {list(out.shape)}"
            )

    def _output_index(self, sess: Any) -> int:
        names = [o.name for o in sess.get_outputs()]
        return names.index(self.output) if self.output is not None else 0

    def fixed_input_size(self) -> tuple[int, int] | None:
        """The model's own input ``(H, W)`` when its graph fixes it, else ``None``."""
        shape = self.session().get_inputs()[0].shape
        if isinstance(shape[2], int) and isinstance(shape[3], int):
            return int(shape[2]), int(shape[3])
        return None

    def model_input_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """The ``(H, W)`` an image of ``image_size`` is resized to before the model (without
        ``tile``) or the tile size (with it)."""
        if self.input_size is not None:
            return self.input_size
        fixed = self.fixed_input_size()
        if fixed is not None:
            return fixed
        m = self.multiple
        return tuple(max(m, round(s / m) * m) for s in image_size)  # type: ignore[return-value]

    @property
    def dim(self) -> int:
        """The feature size C (opens the model unless ``dim`` was given)."""
        if self._dim is None:
            self._dim = self._model_dim()
        return self._dim

    def _model_dim(self) -> int:
        sess = self.session()
        shape = sess.get_outputs()[self._output_index(sess)].shape
        if len(shape) == 4 and isinstance(shape[1], int):
            return int(shape[1])
        size = self.model_input_size((224, 224))
        dummy = np.zeros((1, 3, *size), dtype=np.float32)
        return int(self._run(dummy).shape[0])

    def run_model(self, batch: np.ndarray) -> np.ndarray:
        """The model's raw ``(C, h, w)`` output for a normalised ``(1, 3, H, W)`` batch."""
        return self._run(np.ascontiguousarray(batch, dtype=np.float32))

    def _run(self, batch: np.ndarray) -> np.ndarray:
        sess = self.session()
        out = sess.run(None, {sess.get_inputs()[0].name: batch})[self._output_index(sess)]
        out = np.asarray(out, dtype=np.float32)
        if out.ndim == 4 and out.shape[0] == 1:
            out = out[0]
        if out.ndim != 3:
            raise InputError(
                f"teacher={self.name}: ONNX model {self.path!r} must return (1, C, h, w) "
                f"features (NCHW), returned shape {out.shape}"
            )
        return out

    def _tiled(self, rgb: np.ndarray, tile: tuple[int, int]) -> np.ndarray:
        """Raw features of ``rgb`` from overlapping ``tile``-sized crops, averaged in overlaps.

        The image is resized (only) to a multiple of the model's output stride that is at least
        a tile in each dimension; tiles start on that stride, so their feature grids line up."""
        probe = self._run(np.zeros((1, 3, *tile), dtype=np.float32))
        th, tw = tile
        sh, sw = th // probe.shape[1], tw // probe.shape[2]
        if sh * probe.shape[1] != th or sw * probe.shape[2] != tw:
            raise InputError(
                f"teacher={self.name}: tiling needs an output grid that divides the tile; "
                f"{tile} gives {probe.shape[1:]} features"
            )
        h, w = rgb.shape[:2]
        H = max(th, round(h / sh) * sh)
        W = max(tw, round(w / sw) * sw)
        image = preprocess(rgb, (H, W), self.mean, self.std)
        total = np.zeros((probe.shape[0], H // sh, W // sw), np.float32)
        count = np.zeros((1, H // sh, W // sw), np.float32)
        for y in tile_starts(H, th, self.tile_overlap, sh):
            for x in tile_starts(W, tw, self.tile_overlap, sw):
                f = self._run(np.ascontiguousarray(image[:, :, y : y + th, x : x + tw]))
                fy, fx = y // sh, x // sw
                total[:, fy : fy + f.shape[1], fx : fx + f.shape[2]] += f
                count[:, fy : fy + f.shape[1], fx : fx + f.shape[2]] += 1.0
        return total / np.maximum(count, 1.0)

    # -- features ----------------------------------------------------------------------------
    def features(self, frame: RGBDFrame) -> np.ndarray:
        """Dense features of ``frame``'s colour image.

        Args:
            frame: any frame; its ``rgb`` ``(H_c, W_c, 3)`` is resized to the model's input size
                (or, with ``tile``, covered by tiles of it).

        Returns:
            ``(C, h, w)`` float32, unit vectors per pixel, over the whole colour image.

        Raises:
            ConfigError: when no model file is set.
            InputError: when the file is missing or not a dense image model, or its channel
                count differs from ``dim``.
        """
        h, w = frame.rgb.shape[:2]
        size = self.model_input_size((h, w))
        if self.tile and (h > size[0] or w > size[1]):
            out = self._tiled(frame.rgb, size)
        else:
            out = self._run(preprocess(frame.rgb, size, self.mean, self.std))
        if self._dim is None:
            self._dim = int(out.shape[0])
        elif out.shape[0] != self._dim:
            raise InputError(
                f"teacher={self.name}: ONNX model {self.path!r} gives {out.shape[0]}-d features "
                f"but teacher.dim={self._dim}; set teacher.dim={out.shape[0]} (or null to read it "
                "from the model)"
            )
        return l2_normalize(out, axis=0)

    def upsample(self, features: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """``(C, h, w)`` features to ``(C, H, W)`` (bilinear; the grid spans the whole image)."""
        return upsample_features(features, size, "bilinear")

    def cache_key(self) -> str:
        """A digest of the model file (path, size, mtime) and the preprocessing settings."""
        from uniffield.teachers.cache import settings_key

        st = self._file().stat()
        return settings_key(
            {
                "teacher": "onnx",
                "version": 1,
                "path": str(Path(self.path or "").resolve()),
                "size": st.st_size,
                "mtime_ns": st.st_mtime_ns,
                "input_size": self.input_size,
                "multiple": self.multiple,
                "mean": self.mean,
                "std": self.std,
                "output": self.output,
                **({"tile": self.tile_overlap} if self.tile else {}),
            }
        )

    def __repr__(self) -> str:
        return (
            f"OnnxTeacher(name={self.name!r}, path={self.path!r}, input_size={self.input_size}, "
            f"dim={self._dim}, tile={self.tile})"
        )
