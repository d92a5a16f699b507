"""A teacher that runs a user's ONNX image model (``teacher=maskclip_onnx``).

No weights can be downloaded on the machines UniFField runs on, so MaskCLIP (or DINO) is exported
to ONNX once, elsewhere, with the scripts in ``contrib/`` (see :data:`EXPORT_HINT`), and the file
is passed as ``teacher.path``. The model takes one ``(1, 3, H, W)`` float32 image, normalised with
``mean`` / ``std``, and returns ``(1, C, h, w)`` dense features (NCHW); the teacher returns them
L2-normalised per pixel. onnxruntime is imported, and the file opened, on first use.
"""

from __future__ import annotations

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
    "any ONNX model mapping a (1, 3, H, W) image to a (1, D, h, w) feature map works; MaskCLIP's "
    "export script (contrib/export_maskclip_onnx.py, run on a machine with internet access) comes "
    "with the language-query release (issue 14) and is not in this release yet; copy the file "
    "here and pass teacher.path=/path/to/maskclip.onnx"
)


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


class OnnxTeacher:
    """Dense features of a frame's colour image from an ONNX model.

    Args:
        path: the ``.onnx`` file; ``None`` is allowed at build time (so configs compose) and
            fails with instructions on first use.
        input_size: ``(H, W)`` the image is resized to; ``None``: the model's fixed input size,
            or, for a model with dynamic axes, the image size rounded to a multiple of
            ``multiple``.
        mean: per-channel mean of the normalisation, RGB in ``[0, 1]`` (CLIP's by default).
        std: per-channel standard deviation.
        output: name of the model output holding the features; ``None``: the first output.
        dim: the feature size C, known before the model is opened (a feature head needs it);
            checked against the model on load. ``None``: read from the model (its output shape,
            or one dummy run).
        multiple: see ``input_size`` (16 for a ViT-B/16).
        threads: onnxruntime intra-op threads; ``None``: onnxruntime's default.
        providers: onnxruntime execution providers; ``None``: CUDA when available, else CPU.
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
    ) -> None:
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
        self.output = output
        self.multiple = int(multiple)
        self.threads = None if threads is None else int(threads)
        self.providers = None if providers is None else tuple(providers)
        self._dim = None if dim is None else int(dim)
        self._session: Any = None
        self._lock = threading.Lock()

    # -- model -------------------------------------------------------------------------------
    def _file(self) -> Path:
        if self.path is None:
            raise ConfigError(
                f"teacher=maskclip_onnx: no model file set (teacher.path is null); {EXPORT_HINT}"
            )
        p = Path(self.path).expanduser()
        if not p.is_file():
            raise InputError(f"teacher: ONNX model file {str(p)!r} does not exist; {EXPORT_HINT}")
        return p

    def session(self) -> Any:
        """The onnxruntime ``InferenceSession`` (created on first use)."""
        with self._lock:
            if self._session is not None:
                return self._session
            p = self._file()
            try:
                import onnxruntime as ort
            except ImportError as e:
                raise ConfigError(
                    f"teacher=maskclip_onnx needs onnxruntime ({e}); pip install onnxruntime"
                ) from None
            opts = ort.SessionOptions()
            if self.threads is not None:
                opts.intra_op_num_threads = self.threads
            available = ort.get_available_providers()
            providers = list(self.providers or [])
            if not providers:
                providers = [
                    p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available
                ]
            try:
                sess = ort.InferenceSession(str(p), sess_options=opts, providers=providers)
            except Exception as e:  # onnxruntime raises its own exception types
                raise InputError(f"teacher: cannot load ONNX model {str(p)!r}: {e}") from None
            inputs = sess.get_inputs()
            if len(inputs) != 1 or len(inputs[0].shape) != 4:
                shapes = [(i.name, i.shape) for i in inputs]
                raise InputError(
                    f"teacher: ONNX model {str(p)!r} must take one (1, 3, H, W) image, has {shapes}"
                )
            names = [o.name for o in sess.get_outputs()]
            if self.output is not None and self.output not in names:
                raise InputError(
                    f"teacher.output={self.output!r} is not an output of {str(p)!r}; "
                    f"outputs: {names}"
                )
            self._session = sess
            return sess

    def _output_index(self, sess: Any) -> int:
        names = [o.name for o in sess.get_outputs()]
        return names.index(self.output) if self.output is not None else 0

    def model_input_size(self, image_size: tuple[int, int]) -> tuple[int, int]:
        """The ``(H, W)`` an image of ``image_size`` is resized to before the model."""
        if self.input_size is not None:
            return self.input_size
        shape = self.session().get_inputs()[0].shape
        if isinstance(shape[2], int) and isinstance(shape[3], int):
            return int(shape[2]), int(shape[3])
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

    def _run(self, batch: np.ndarray) -> np.ndarray:
        sess = self.session()
        out = sess.run(None, {sess.get_inputs()[0].name: batch})[self._output_index(sess)]
        out = np.asarray(out, dtype=np.float32)
        if out.ndim == 4 and out.shape[0] == 1:
            out = out[0]
        if out.ndim != 3:
            raise InputError(
                f"teacher: ONNX model {self.path!r} must return (1, C, h, w) features (NCHW), "
                f"returned shape {out.shape}"
            )
        return out

    # -- features ----------------------------------------------------------------------------
    def features(self, frame: RGBDFrame) -> np.ndarray:
        """Dense features of ``frame``'s colour image.

        Args:
            frame: any frame; its ``rgb`` ``(H_c, W_c, 3)`` is resized to the model's input size.

        Returns:
            ``(C, h, w)`` float32, unit vectors per pixel, over the whole colour image.

        Raises:
            ConfigError: when no model file is set.
            InputError: when the file is missing or not a dense image model, or its channel
                count differs from ``dim``.
        """
        h, w = frame.rgb.shape[:2]
        batch = preprocess(frame.rgb, self.model_input_size((h, w)), self.mean, self.std)
        out = self._run(batch)
        if self._dim is None:
            self._dim = int(out.shape[0])
        elif out.shape[0] != self._dim:
            raise InputError(
                f"teacher: ONNX model {self.path!r} gives {out.shape[0]}-d features but "
                f"teacher.dim={self._dim}; set teacher.dim={out.shape[0]} (or null to read it "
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
            }
        )

    def __repr__(self) -> str:
        return f"OnnxTeacher(path={self.path!r}, input_size={self.input_size}, dim={self._dim})"
