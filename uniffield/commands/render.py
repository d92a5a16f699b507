"""``uniffield render field=<file.uff> camera=<cameras.json[:index]>``: render a saved learned
field at one or more cameras (``rgb``, ``depth``, ``feature``, the uncertainties).

Every rendered layer is written as a picture, ``<layer>_<k>.png`` (the feature layer as its
PCA); the layers in ``raw`` also as arrays, ``<layer>_<k>.npy``. By default ``raw`` holds the
small layers only: the raw feature map is ``H x W x D`` (384 floats a pixel with the shipped
checkpoint, 472 MB at 640x480 in float32), written only when asked (``raw=[feature]`` or
``raw=all``), in ``feature_dtype`` (float16 by default: half the size).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from omegaconf import DictConfig

from uniffield.commands.common import load_cameras, load_field, run_dir, say
from uniffield.commands.panels import colormap_image, feature_pca
from uniffield.errors import ConfigError
from uniffield.uncertainty.propagation import Propagation

#: The layers ``FeatureField.render`` gives (``raw`` entries are checked against them).
KNOWN_LAYERS = (
    "rgb",
    "depth",
    "surface_depth",
    "feature",
    "u_rgb",
    "u_feature",
    "u_tsdf",
    "opacity",
    "depth_variance",
    "u_depth",
    "u_rgb_total",
)
FEATURE_DTYPES = ("float16", "float32")


def raw_layers(value: Any) -> set[str] | None:
    """The ``raw`` setting as a set of layer names (``None``: every rendered layer, ``raw=all``).

    Raises:
        ConfigError: an unknown layer name.
    """
    if value is None:
        return set()
    if isinstance(value, str):
        if value == "all":
            return None
        value = [] if value in ("none", "") else [value]
    names = {str(x) for x in value}
    bad = sorted(names - set(KNOWN_LAYERS))
    if bad:
        import difflib

        guess = difflib.get_close_matches(bad[0], KNOWN_LAYERS, n=1)
        hint = f"did you mean {guess[0]}? " if guess else ""
        raise ConfigError(
            f"raw: unknown layer(s) {bad}; {hint}choose among {list(KNOWN_LAYERS)}, or raw=all"
        )
    return names


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield render field=<file> camera=<json>``: render layers of a saved field at one or
    more cameras; writes ``<layer>_<k>.png`` (colour-mapped; the feature layer as its PCA) and,
    for the layers in ``raw``, ``<layer>_<k>.npy`` (float32; the feature in ``feature_dtype``)."""
    from uniffield.eval.images import depth_to_rgb, save_png

    raw = raw_layers(cfg.get("raw"))
    feature_dtype = str(cfg.get("feature_dtype", "float16"))
    if feature_dtype not in FEATURE_DTYPES:
        raise ConfigError(
            f"feature_dtype must be one of {list(FEATURE_DTYPES)}, got {feature_dtype!r}"
        )
    out = run_dir(cfg)
    field = load_field(cfg, "render")
    field.uncertainty = Propagation.from_config(
        (cfg.get("model") or {}).get("uncertainty"), prefix="model.uncertainty"
    )
    if cfg.camera is None:
        raise ConfigError("uniffield render: camera=<cameras.json[:index]> is required")
    cameras = load_cameras(cfg.camera)
    layers = [str(x) for x in cfg.layers]
    if not field.model.feature_dim:
        layers = [x for x in layers if x not in ("feature", "u_feature")]
    times, written = [], set()
    for k, cam in enumerate(cameras):
        if cfg.width is not None and cfg.height is not None:
            cam = cam.scaled(int(cfg.width), int(cfg.height))
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=bool(cfg.fast))
        times.append(time.perf_counter() - t0)
        for name, m in maps.items():
            if raw is None or name in raw:
                np.save(
                    out / f"{name}_{k:02d}.npy", m.astype(feature_dtype) if name == "feature" else m
                )
                written.add(name)
            if name == "rgb":
                img = np.clip(m, 0, 1)
            elif name in ("depth", "surface_depth"):
                img = depth_to_rgb(m[..., 0])
            elif name == "feature":
                (img,) = feature_pca(
                    m, valid=[maps["depth"][..., 0] > 0] if "depth" in maps else None
                )
            else:
                img = colormap_image(m[..., 0])
            save_png(out / f"{name}_{k:02d}.png", img)
    metrics = {"render/views": len(cameras), "render/s_per_view": float(np.median(times))}
    from uniffield.io_utils import write_metrics

    write_metrics(out / "metrics.json", metrics)
    say(
        f"uniffield render: {len(cameras)} view(s) of {cfg.field} ({', '.join(layers)}), "
        f"{metrics['render/s_per_view']:.3g} s per view; outputs in {out.resolve()} (png: "
        f"{', '.join(maps)}; npy: {', '.join(x for x in maps if x in written) or 'none, see raw='})"
    )
    return metrics
