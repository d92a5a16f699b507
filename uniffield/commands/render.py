"""``uniffield render field=<file.uff> camera=<cameras.json[:index]>``: render a saved learned
field at one or more cameras (``rgb``, ``depth``, ``feature``, the uncertainties)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from omegaconf import DictConfig

from uniffield.commands.common import load_cameras, load_field, run_dir, say
from uniffield.commands.panels import colormap_image, feature_pca
from uniffield.errors import ConfigError


def run(cfg: DictConfig) -> dict[str, Any]:
    """``uniffield render field=<file> camera=<json>``: render layers of a saved field at one or
    more cameras; writes ``<layer>_<k>.png`` (colour-mapped) and ``<layer>_<k>.npy`` (raw)."""
    from uniffield.eval.images import depth_to_rgb, save_png

    out = run_dir(cfg)
    field = load_field(cfg, "render")
    if cfg.camera is None:
        raise ConfigError("uniffield render: camera=<cameras.json[:index]> is required")
    cameras = load_cameras(cfg.camera)
    layers = [str(x) for x in cfg.layers]
    if not field.model.feature_dim:
        layers = [x for x in layers if x not in ("feature", "u_feature")]
    times = []
    for k, cam in enumerate(cameras):
        if cfg.width is not None and cfg.height is not None:
            cam = cam.scaled(int(cfg.width), int(cfg.height))
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=bool(cfg.fast))
        times.append(time.perf_counter() - t0)
        for name, m in maps.items():
            np.save(out / f"{name}_{k:02d}.npy", m)
            if name == "rgb":
                img = np.clip(m, 0, 1)
            elif name == "depth":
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
        f"{metrics['render/s_per_view']:.3g} s per view; outputs in {out.resolve()}"
    )
    return metrics
