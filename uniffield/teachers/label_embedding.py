"""The synthetic teacher (``teacher=label_embedding``): class-name embeddings at patch resolution.

Each labelled pixel gets the text embedding of its class name; the embeddings are averaged over
each ``patch`` x ``patch`` block (area pooling) and L2-normalised, so a patch inside one object
carries exactly that class's embedding and a patch on a boundary a mix, as MaskCLIP's dense
ViT-B/16 features are. Language queries encoded with the same text encoder are then real queries
in the synthetic world.

Rounding: the output grid is ``(ceil(H / patch), ceil(W / patch))``; patch ``(i, j)`` covers
pixels ``[i * patch, (i + 1) * patch)`` and the last row/column of patches pool only the pixels
inside the image. :func:`upsample_features` with ``patch`` undoes exactly this layout.

Resolution: a ViT teacher's grid is fixed by the image it sees, not by the frames a CPU run
configures down to. With ``reference_width`` set, ``patch`` is in pixels of a frame that wide and
scales with the frame (:meth:`LabelEmbeddingTeacher.patch_for`): ``patch=16, reference_width=640``
is MaskCLIP ViT-B/16's 40 x 30 grid on a 640 x 480 Kinect frame, so patch 4 on a 160 x 120 one.
Without it (``None``, what older checkpoints were trained with) ``patch`` is in the frame's own
pixels, and a 160 x 120 frame gets 10 x 8 patches, four times coarser than any real teacher's.

The maths is in small functions over arrays (:func:`pool_labels`, :func:`label_features`,
:func:`upsample_features`); :class:`LabelEmbeddingTeacher` holds the settings and the per-class
embedding table.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from uniffield.errors import ConfigError, InputError
from uniffield.interfaces import TextEncoder
from uniffield.types import RGBDFrame

#: How unlabeled pixels (class id < 0) enter a patch's mean.
UNLABELED = ("zero", "exclude")
#: Interpolation of :meth:`LabelEmbeddingTeacher.upsample`.
SMOOTHING = ("bilinear", "nearest")


def patch_grid(height: int, width: int, patch: int) -> tuple[int, int]:
    """The feature grid ``(ceil(height / patch), ceil(width / patch))`` of an image."""
    return math.ceil(height / patch), math.ceil(width / patch)


def l2_normalize(x: np.ndarray, axis: int = 0, eps: float = 1e-8) -> np.ndarray:
    """``x`` divided by its L2 norm along ``axis``; vectors shorter than ``eps`` become zero."""
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return np.where(n > eps, x / np.maximum(n, eps), 0.0).astype(np.float32)


def pool_labels(
    labels: np.ndarray, num_classes: int, patch: int, unlabeled: str = "zero"
) -> np.ndarray:
    """Per-patch class fractions (area pooling of the one-hot label image).

    Args:
        labels: ``(H, W)`` integer class ids; negative = unlabeled.
        num_classes: K; ids must be below it.
        patch: patch edge in pixels.
        unlabeled: ``"zero"``: unlabeled pixels count in the denominator (they contribute a zero
            vector); ``"exclude"``: the mean runs over labelled pixels only.

    Returns:
        ``(K, h, w)`` float32 weights, ``(h, w) = patch_grid(H, W, patch)``; each patch's weights
        sum to its labelled fraction (``"zero"``) or to 1 (``"exclude"``; 0 if none labelled).
    """
    lab = np.asarray(labels)
    if lab.ndim != 2 or not np.issubdtype(lab.dtype, np.integer):
        raise InputError(f"labels must be an (H, W) integer array, got {lab.dtype} {lab.shape}")
    if unlabeled not in UNLABELED:
        raise ConfigError(f"teacher.unlabeled must be one of {list(UNLABELED)}, got {unlabeled!r}")
    height, width = lab.shape
    h, w = patch_grid(height, width, patch)
    if lab.size and int(lab.max()) >= num_classes:
        raise InputError(
            f"labels hold class id {int(lab.max())} but only {num_classes} class names are known; "
            "are the teacher's class names those of this scene?"
        )
    cell = (np.arange(height)[:, None] // patch) * w + np.arange(width)[None, :] // patch  # [H, W]
    valid = lab >= 0
    index = lab[valid].astype(np.int64) * (h * w) + cell[valid]
    counts = np.bincount(index, minlength=num_classes * h * w).reshape(num_classes, h, w)
    if unlabeled == "zero":
        denom = np.bincount(cell.ravel(), minlength=h * w).reshape(h, w)
    else:
        denom = counts.sum(axis=0)
    return (counts / np.maximum(denom, 1)).astype(np.float32)


def label_features(
    labels: np.ndarray,
    table: np.ndarray,
    patch: int = 16,
    unlabeled: str = "zero",
    normalize: bool = True,
) -> np.ndarray:
    """Patch features of a label image: pooled one-hot weights contracted with the class table.

    Args:
        labels: ``(H, W)`` integer class ids; negative = unlabeled.
        table: ``(K, D)`` embedding of each class id.
        patch: patch edge in pixels.
        unlabeled: see :func:`pool_labels`.
        normalize: L2-normalise each output vector (patches without labels stay zero).

    Returns:
        ``(D, h, w)`` float32, ``(h, w) = patch_grid(H, W, patch)``.
    """
    tab = np.asarray(table, dtype=np.float32)
    if tab.ndim != 2:
        raise InputError(f"class embedding table must be (K, D), got shape {tab.shape}")
    weights = pool_labels(labels, tab.shape[0], patch, unlabeled)  # [K, h, w]
    k, h, w = weights.shape
    feats = (tab.T @ weights.reshape(k, h * w)).reshape(tab.shape[1], h, w)  # einsum khw,kd->dhw
    return l2_normalize(feats, axis=0) if normalize else feats.astype(np.float32)


def upsample_features(
    features: np.ndarray,
    size: tuple[int, int],
    mode: str = "bilinear",
    patch: int | None = None,
    normalize: bool = False,
) -> np.ndarray:
    """Resize patch features back to an image size.

    Args:
        features: ``(D, h, w)``.
        size: ``(H, W)`` output size in pixels.
        mode: ``"bilinear"`` (half-pixel centres, as ``align_corners=False``) or ``"nearest"``.
        patch: when the grid is :func:`patch_grid` of ``size`` (patches of ``patch`` pixels from
            the top-left corner, the last ones partial), resize to ``(h * patch, w * patch)`` and
            crop, so that every patch lands on its own pixels; ``None``: the grid spans the
            image exactly (an ONNX teacher run on a resized image).
        normalize: L2-normalise each output pixel (zero stays zero).

    Returns:
        ``(D, H, W)`` float32.
    """
    import torch
    import torch.nn.functional as F

    f = np.asarray(features, dtype=np.float32)
    if f.ndim != 3:
        raise InputError(f"features must be (D, h, w), got shape {f.shape}")
    if mode not in SMOOTHING:
        raise ConfigError(f"upsampling mode must be one of {list(SMOOTHING)}, got {mode!r}")
    height, width = int(size[0]), int(size[1])
    _, h, w = f.shape
    if patch is not None and patch_grid(height, width, patch) != (h, w):
        raise InputError(
            f"features of grid {h}x{w} do not match a {height}x{width} image with patch {patch} "
            f"(expected {patch_grid(height, width, patch)})"
        )
    target = (h * patch, w * patch) if patch is not None else (height, width)
    x = torch.from_numpy(np.ascontiguousarray(f))[None]
    if mode == "nearest":
        y = F.interpolate(x, size=target, mode="nearest")
    else:
        y = F.interpolate(x, size=target, mode="bilinear", align_corners=False)
    out = y[0, :, :height, :width].numpy()
    return l2_normalize(out, axis=0) if normalize else np.ascontiguousarray(out, dtype=np.float32)


def check_text_encoder(text_encoder: Any) -> TextEncoder:
    """``text_encoder`` if it is one (has ``dim`` and ``encode``); a :class:`ConfigError` otherwise.

    The teacher receives a built encoder: its factory (``teacher=label_embedding``, in
    :mod:`uniffield.builtin`) builds a configured name or mapping through the registries.
    """
    if isinstance(text_encoder, TextEncoder):
        return text_encoder
    hint = (
        " (a name or config is built by the teacher's factory: "
        "registries.build('teacher', {'name': 'label_embedding', 'text_encoder': ...}))"
        if isinstance(text_encoder, str | Mapping)
        else ""
    )
    raise ConfigError(
        "teacher=label_embedding: text_encoder must be a text encoder (an object with dim and "
        f"encode), got {type(text_encoder).__name__}{hint}"
    )


def resolve_text_encoder(text_encoder: Any, registries: Any = None) -> TextEncoder:
    """A text encoder from a registered name, a config mapping, or a ready object.

    Args:
        text_encoder: ``"minilm"`` / ``"hashing"`` (a registered ``text_encoder`` name), a
            mapping with a ``name`` key and the encoder's keys, or an object with ``dim`` and
            ``encode``.
        registries: the :class:`~uniffield.registry.Registries` that build a name or mapping
            (``uniffield.plugins.registries()``; the teacher's factory passes its own). This
            module does not import the plugin loader, so it is needed for names and mappings.
    """
    if isinstance(text_encoder, str | Mapping):
        if registries is None:
            raise ConfigError(
                f"resolve_text_encoder: building {text_encoder!r} needs registries= "
                "(e.g. uniffield.plugins.registries())"
            )
        cfg = {"name": text_encoder} if isinstance(text_encoder, str) else dict(text_encoder)
        built = registries.build("text_encoder", cfg)
        if built is None:
            raise ConfigError(
                "teacher=label_embedding needs a text encoder; text_encoder=none switches it off"
            )
        return built
    return check_text_encoder(text_encoder)


class LabelEmbeddingTeacher:
    """Class-name text embeddings of a frame's labels, pooled to patches and L2-normalised.

    Args:
        text_encoder: encodes class names; its ``dim`` is the teacher's. The registered factory
            (``teacher=label_embedding``) builds it from a name (``"minilm"``, ``"hashing"``) or a
            mapping; the class takes the built encoder.
        class_names: the name of every class id used in frame labels; ``None``: set at run time
            with :meth:`set_class_names` / :meth:`with_classes` / :meth:`for_scene` (the teacher
            is built from config before the scene is known).
        patch: patch edge in pixels (16: MaskCLIP ViT-B/16), of the frame itself or, with
            ``reference_width``, of a frame that wide.
        reference_width: ``None`` (the patch is in the frame's pixels) or the width, pixels,
            of the image the teacher's grid is defined on: frames of another width get
            :meth:`patch_for` their width (module docstring).
        smoothing: interpolation of :meth:`upsample`, ``"bilinear"`` or ``"nearest"``.
        unlabeled: ``"zero"`` or ``"exclude"`` (see :func:`pool_labels`). After normalisation both
            give the same directions; they differ when ``normalize`` is off.
        normalize: L2-normalise each patch vector (zero vectors stay zero).

    >>> from uniffield.text.hashing import HashingTextEncoder
    >>> teacher = LabelEmbeddingTeacher(HashingTextEncoder(), ["floor", "chair"], patch=4)
    >>> teacher.dim
    64
    >>> teacher.features(frame).shape  # (dim, ceil(H / 4), ceil(W / 4)) # doctest: +SKIP
    """

    #: features come from the frame's labels (teacher fusion runs only on labelled scenes)
    needs_labels = True

    def __init__(
        self,
        text_encoder: TextEncoder,
        class_names: Sequence[str] | None = None,
        patch: int = 16,
        smoothing: str = "bilinear",
        unlabeled: str = "zero",
        normalize: bool = True,
        reference_width: int | None = None,
    ) -> None:
        if int(patch) < 1:
            raise ConfigError(f"teacher.patch must be a positive number of pixels, got {patch}")
        if reference_width is not None and not (
            isinstance(reference_width, int | np.integer)
            and not isinstance(reference_width, bool)
            and int(reference_width) > 0
        ):
            raise ConfigError(
                "teacher.reference_width must be a positive number of pixels or null, got "
                f"{reference_width!r}"
            )
        if smoothing not in SMOOTHING:
            raise ConfigError(
                f"teacher.smoothing must be one of {list(SMOOTHING)}, got {smoothing!r}"
            )
        if unlabeled not in UNLABELED:
            raise ConfigError(
                f"teacher.unlabeled must be one of {list(UNLABELED)}, got {unlabeled!r}"
            )
        self.text_encoder = check_text_encoder(text_encoder)
        self.dim = int(self.text_encoder.dim)
        self.patch = int(patch)
        self.reference_width = None if reference_width is None else int(reference_width)
        self.smoothing = smoothing
        self.unlabeled = unlabeled
        self.normalize = bool(normalize)
        self._class_names: tuple[str, ...] | None = None
        self._table: np.ndarray | None = None
        if class_names is not None:
            self.set_class_names(class_names)

    # -- class names -------------------------------------------------------------------------
    @property
    def class_names(self) -> list[str] | None:
        """The class names, or ``None`` until they are set."""
        return list(self._class_names) if self._class_names is not None else None

    def set_class_names(self, names: Sequence[str]) -> None:
        """Use ``names`` (index = class id) from now on; the embedding table is recomputed."""
        if isinstance(names, str) or not all(isinstance(n, str) and n for n in names):
            raise ConfigError(
                f"teacher.class_names must be a list of non-empty strings, got {names!r}"
            )
        if len(names) == 0:
            raise ConfigError("teacher.class_names is empty")
        new = tuple(names)
        if new != self._class_names:
            self._class_names, self._table = new, None

    def with_classes(self, names: Sequence[str]) -> LabelEmbeddingTeacher:
        """A copy that uses ``names`` (sharing the text encoder); ``self`` is unchanged."""
        other = copy.copy(self)
        other._class_names, other._table = None, None
        other.set_class_names(names)
        return other

    def for_scene(self, scene: Any) -> LabelEmbeddingTeacher:
        """A copy with the class names of ``scene`` (a :class:`uniffield.data.base.Scene`)."""
        names = scene.class_names()
        if names is None:
            raise InputError(
                f"scene {getattr(scene, 'name', scene)!r} has no class names (it is not labelled); "
                "teacher=label_embedding needs labelled frames, e.g. dataset=synthetic"
            )
        return self.with_classes(names)

    def table(self) -> np.ndarray:
        """``(K, dim)`` float32 embedding of each class name (computed once per set of names)."""
        if self._class_names is None:
            raise ConfigError(
                "teacher=label_embedding has no class names: pass class_names, or call "
                "teacher.set_class_names(scene.class_names()) (or teacher.for_scene(scene)) "
                "before asking for features"
            )
        if self._table is None:
            tab = np.asarray(self.text_encoder.encode(list(self._class_names)), dtype=np.float32)
            if tab.shape != (len(self._class_names), self.dim):
                raise InputError(
                    f"text encoder returned {tab.shape} for {len(self._class_names)} names, "
                    f"expected ({len(self._class_names)}, {self.dim})"
                )
            tab.setflags(write=False)
            self._table = tab
        return self._table

    # -- features ----------------------------------------------------------------------------
    def patch_for(self, width: int) -> int:
        """The patch edge, pixels, on a frame ``width`` pixels wide: :attr:`patch`, or with
        :attr:`reference_width` ``patch * width / reference_width`` rounded (at least 1)."""
        if self.reference_width is None:
            return self.patch
        return max(1, round(self.patch * int(width) / self.reference_width))

    def grid_size(self, height: int, width: int) -> tuple[int, int]:
        """The feature grid ``(ceil(height / p), ceil(width / p))``, ``p`` =
        :meth:`patch_for` ``width``."""
        return patch_grid(height, width, self.patch_for(width))

    @property
    def space(self) -> str:
        """The embedding space of the features: its text encoder's (text queries need one of
        the same space)."""
        return str(getattr(self.text_encoder, "space", None) or type(self.text_encoder).__name__)

    def features_from_labels(self, labels: np.ndarray) -> np.ndarray:
        """``(dim, h, w)`` float32 features of an ``(H, W)`` label image (-1 = none)."""
        patch = self.patch_for(np.shape(labels)[-1])
        return label_features(labels, self.table(), patch, self.unlabeled, self.normalize)

    def features(self, frame: RGBDFrame) -> np.ndarray:
        """Patch features of ``frame``'s labels.

        Args:
            frame: a frame with ``labels`` ``(H, W)`` (the depth image's grid).

        Returns:
            ``(dim, ceil(H / p), ceil(W / p))`` float32 (``p`` = :meth:`patch_for` ``W``), unit
            vectors (zero where a patch has no labelled pixel).

        Raises:
            InputError: when the frame has no labels, or ids beyond the class names.
            ConfigError: when no class names are set.
        """
        if frame.labels is None:
            raise InputError(
                f"frame {frame.frame_id!r} has no per-pixel labels; teacher=label_embedding "
                "needs labelled frames (dataset=synthetic), or choose an image teacher "
                "(teacher=maskclip_onnx)"
            )
        try:
            return self.features_from_labels(frame.labels)
        except InputError as e:
            raise InputError(f"frame {frame.frame_id!r}: {e}") from None

    def upsample(self, features: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        """``(dim, h, w)`` patch features of a ``size = (H, W)`` frame back to ``(dim, H, W)``
        with :attr:`smoothing`. With :attr:`reference_width` a smaller ``size`` of the same
        aspect (teacher fusion's ``1 / stride`` maps) is the same grid on a frame that wide, so
        the features come back at the centres of ``stride x stride`` tiles; without it the
        grid must be :func:`patch_grid` of ``size`` (an :class:`InputError` otherwise)."""
        patch = self.patch_for(size[1])
        return upsample_features(features, size, self.smoothing, patch=patch)

    def cache_key(self) -> str:
        """A digest of every setting that changes the features (for :class:`TeacherCache`)."""
        from uniffield.teachers.cache import describe, settings_key

        return settings_key(
            {
                "teacher": "label_embedding",
                "version": 1,
                "patch": self.patch,
                **({"reference_width": self.reference_width} if self.reference_width else {}),
                "unlabeled": self.unlabeled,
                "normalize": self.normalize,
                "class_names": self.class_names,
                "text_encoder": describe(self.text_encoder),
            }
        )

    def __repr__(self) -> str:
        k = len(self._class_names) if self._class_names is not None else None
        return (
            f"LabelEmbeddingTeacher(text_encoder={type(self.text_encoder).__name__}, "
            f"dim={self.dim}, patch={self.patch}, reference_width={self.reference_width}, "
            f"classes={k}, unlabeled={self.unlabeled!r})"
        )
