"""How close the synthetic frames are to real Kinect frames: the statistics the sensor model cares
about, for real sequences and for synthetic frames with and without the sensor model, side by side.

Real sequences (from ``../shared/data``, skipped when absent): the 7-Scenes kitchen (Kinect v1,
raw depth, millimetres) and the three TUM RGB-D folders (Kinect v1, depth registered to colour,
value / 5000 m). ``--real`` frames are taken evenly spread over each sequence.

Synthetic columns (640x480, ``--scenes`` val scenes x ``--frames`` frames each): ``clean`` (the
default, today's frames), ``noise`` (``noise=true``), ``kinect`` (``sensor=kinect``, depth and
colour), ``rich`` (``appearance=rich``) and ``kinect+rich`` (``sensor=kinect appearance=rich``).

Statistics, all computed the same way on every column:

- ``missing``: fraction of pixels without depth; ``missing_edge`` / ``missing_flat``: the same
  within 2 px of a depth discontinuity and elsewhere. A pixel is within 2 px of a discontinuity
  when its 5x5 window spans more than 10 % (``max > 1.1 min``) in the depth whose holes are
  filled with the nearest valid depth (a hole between a near and a far surface holds a
  discontinuity at its middle);
- ``missing_dark`` / ``missing_mid``: the same for pixels of grey level below 32 and from 64 up
  (not in the band, not within 20 px of the border);
- ``flying``: of the valid pixels in that band, the fraction whose depth lies in the middle half
  between the window's nearest and farthest depth (mixed / flying pixels);
- ``shadow_left``: of the missing pixels that have nearer depth on one side and farther depth on
  the other (within 4 px along the row), the fraction whose nearer side is on the right (a
  projector to the right of the camera casts its shadow on the left of a foreground object);
- ``z_p1`` / ``z_p50`` / ``z_p99`` / ``z_max``: percentiles of the valid depth (metres), and
  ``z_lt_0.5`` / ``z_gt_4.5`` the fractions of valid depth nearer than 0.5 m or farther than 4.5 m;
- ``dz_1m`` / ``dz_2m`` / ``dz_3m``: median step between distinct depth values within 5 % of
  1, 2 and 3 m in a frame (mm): the depth quantisation;
- ``grad_p50`` / ``grad_p90``: gradient magnitude of the grey image (0-255, Sobel / 8);
- ``noise_sigma``: Immerkaer's estimate of the grey image's noise (0-255);
- ``saturation``: mean HSV saturation; ``brightness``: mean grey level in [0, 1];
  ``brightness_cv``: coefficient of variation of the frame means; ``vignette``: mean grey level
  at the image corners (radius > 0.8) over the centre (radius < 0.3);
- ``ms_per_frame``: synthetic only, median render time of one frame (``render_frame``, no cache).

``--timing`` prints instead the render time per frame of every synthetic column at 320x240 and
640x480, measured in interleaved rounds (so that a busy machine slows all columns alike), as
one JSON line per size with the ratio of each column to ``clean``.

Usage::

    OMP_NUM_THREADS=1 python bench/realism.py [--real 24] [--scenes 4] [--frames 6] [--json]
    OMP_NUM_THREADS=1 python bench/realism.py --timing [--rounds 5] [--frames 6]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
from PIL import Image
from scipy import ndimage

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
TUM = ("rgbd_dataset_freiburg3_teddy", "rgbd_dataset_freiburg1_rpy", "rgbd_dataset_freiburg1_rpy_b")
SYNTHETIC: dict[str, dict] = {
    "clean": {},
    "noise": {"noise": True},
    "kinect": {"sensor": "kinect"},
    "rich": {"appearance": "rich"},
    "kinect+rich": {"sensor": "kinect", "appearance": "rich"},
}
ROWS = (
    "missing", "missing_edge", "missing_flat", "missing_dark", "missing_mid", "flying",
    "shadow_left",
    "z_p1", "z_p50", "z_p99", "z_max", "z_lt_0.5", "z_gt_4.5", "dz_1m", "dz_2m", "dz_3m",
    "grad_p50", "grad_p90", "noise_sigma", "saturation", "brightness", "brightness_cv",
    "vignette", "ms_per_frame",
)  # fmt: skip
EDGE_REL = 1.1
_IMMERKAER = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float64)


# -- frames ------------------------------------------------------------------------------------


def _spread(n_total: int, n: int) -> list[int]:
    return sorted({int(round(x)) for x in np.linspace(0, n_total - 1, min(n, n_total))})


def sevenscenes_frames(root: Path, n: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(rgb uint8, depth metres)`` of ``n`` frames spread over a 7-Scenes sequence."""
    stems = sorted(p.name[: -len(".pose.txt")] for p in root.glob("frame-*.pose.txt"))
    for i in _spread(len(stems), n):
        rgb = np.asarray(Image.open(root / f"{stems[i]}.color.jpg").convert("RGB"))
        raw = np.asarray(Image.open(root / f"{stems[i]}.depth.png")).astype(np.float32)
        raw[raw == 65535] = 0
        yield rgb, raw / 1000.0


def tum_frames(root: Path, n: int) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(rgb uint8, depth metres)`` of ``n`` frames spread over a TUM RGB-D sequence."""
    pairs = []
    for line in (root / "associations.txt").read_text().splitlines():
        parts = line.split()
        if len(parts) >= 4 and not line.startswith("#"):
            pairs.append((parts[1], parts[3]))
    for i in _spread(len(pairs), n):
        rgb = np.asarray(Image.open(root / pairs[i][0]).convert("RGB"))
        raw = np.asarray(Image.open(root / pairs[i][1])).astype(np.float32)
        yield rgb, raw / 5000.0


def synthetic_frames(
    kwargs: dict, scenes: int, frames: int, times: list[float]
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Frames of ``scenes`` val scenes (``frames`` each, 640x480), timing each render."""
    from uniffield.data.synthetic import SyntheticScene

    for s in range(scenes):
        scene = SyntheticScene(split="val", scene=s, num_frames=frames, cache=False, **kwargs)
        scene.render_frame(0)  # warm-up: mesh and ray-casting structure
        for i in range(frames):
            t0 = time.perf_counter()
            d = scene.render_frame(i)
            times.append(time.perf_counter() - t0)
            yield d["rgb"], d["depth"]


# -- statistics --------------------------------------------------------------------------------


def filled(depth: np.ndarray) -> np.ndarray:
    """Depth with every missing pixel set to its nearest valid pixel's depth."""
    valid = np.isfinite(depth) & (depth > 0)
    if not valid.any():
        return np.zeros(depth.shape, dtype=np.float64)
    idx = ndimage.distance_transform_edt(~valid, return_distances=False, return_indices=True)
    return depth[idx[0], idx[1]].astype(np.float64)


def edge_band(depth: np.ndarray, radius: int = 2, rel: float = EDGE_REL) -> np.ndarray:
    """Pixels within ``radius`` px of a depth discontinuity: the ``(2 radius + 1)^2`` window of
    the hole-filled depth (:func:`filled`) spans more than ``rel`` (max > rel * min)."""
    z = filled(depth)
    size = 2 * radius + 1
    zmax = ndimage.maximum_filter(z, size=size)
    zmin = ndimage.minimum_filter(z, size=size)
    return (zmin > 0) & (zmax > rel * zmin)


def depth_frame_stats(depth: np.ndarray, rgb: np.ndarray) -> dict[str, float]:
    """Per-frame depth statistics (see the module docstring); NaN where undefined."""
    valid = np.isfinite(depth) & (depth > 0)
    band = edge_band(depth)
    grey = rgb.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
    inner = np.zeros(valid.shape, dtype=bool)
    inner[20:-20, 20:-20] = True
    dark, mid = inner & ~band & (grey < 32), inner & ~band & (grey >= 64)
    out = {
        "missing_dark": float(1 - valid[dark].mean()) if dark.sum() > 100 else np.nan,
        "missing_mid": float(1 - valid[mid].mean()) if mid.sum() > 100 else np.nan,
        "missing": float(1 - valid.mean()),
        "missing_edge": float(1 - valid[band].mean()) if band.any() else np.nan,
        "missing_flat": float(1 - valid[~band].mean()) if (~band).any() else np.nan,
    }
    zf = filled(depth)
    zmax = ndimage.maximum_filter(zf, size=5)
    zmin = ndimage.minimum_filter(zf, size=5)
    sel = band & valid
    if sel.any():
        t = (depth[sel] - zmin[sel]) / np.maximum(zmax[sel] - zmin[sel], 1e-6)
        out["flying"] = float(((t > 0.25) & (t < 0.75)).mean())
    else:
        out["flying"] = np.nan
    # one-sided holes: nearer valid depth on one side of a missing pixel, farther on the other
    r = 4
    z = np.where(valid, depth, np.nan)
    left = np.full(z.shape, np.nan)
    right = np.full(z.shape, np.nan)
    for k in range(1, r + 1):  # nearest valid depth within r px to the left / right
        sh = np.full(z.shape, np.nan)
        sh[:, k:] = z[:, :-k]
        left = np.where(np.isnan(left), sh, left)
        sh = np.full(z.shape, np.nan)
        sh[:, :-k] = z[:, k:]
        right = np.where(np.isnan(right), sh, right)
    hole = ~valid & np.isfinite(left) & np.isfinite(right)
    near_right = hole & (right * EDGE_REL < left)
    near_left = hole & (left * EDGE_REL < right)
    n_sided = near_right.sum() + near_left.sum()
    out["shadow_left"] = float(near_right.sum() / n_sided) if n_sided else np.nan
    for c in (1, 2, 3):
        u = np.unique(depth[valid & (np.abs(depth - c) < 0.05 * c)])
        out[f"dz_{c}m"] = float(np.median(np.diff(u)) * 1000) if len(u) > 10 else np.nan
    return out


def color_frame_stats(rgb: np.ndarray) -> dict[str, float]:
    """Per-frame colour statistics (see the module docstring)."""
    f = rgb.astype(np.float64)
    grey = 0.299 * f[..., 0] + 0.587 * f[..., 1] + 0.114 * f[..., 2]
    gx = ndimage.sobel(grey, axis=1) / 8.0
    gy = ndimage.sobel(grey, axis=0) / 8.0
    g = np.hypot(gx, gy)[1:-1, 1:-1]
    conv = ndimage.convolve(grey, _IMMERKAER)[1:-1, 1:-1]
    sigma = np.sqrt(np.pi / 2) * np.abs(conv).sum() / (6.0 * conv.size)
    mx, mn = f.max(axis=2), f.min(axis=2)
    sat = np.where(mx > 0, (mx - mn) / np.maximum(mx, 1e-6), 0.0)
    h, w = grey.shape
    yy, xx = np.mgrid[0:h, 0:w]
    rad = np.hypot((xx - (w - 1) / 2) / (w / 2), (yy - (h - 1) / 2) / (h / 2)) / np.sqrt(2)
    centre, corner = grey[rad < 0.3].mean(), grey[rad > 0.8].mean()
    return {
        "grad_p50": float(np.median(g)),
        "grad_p90": float(np.percentile(g, 90)),
        "noise_sigma": float(sigma),
        "saturation": float(sat.mean()),
        "brightness": float(grey.mean() / 255.0),
        "vignette": float(corner / max(centre, 1e-6)),
    }


def column_stats(frames: Iterator[tuple[np.ndarray, np.ndarray]]) -> dict[str, float]:
    """The statistics of one column: per-frame statistics (medians over frames) and the pooled
    depth distribution."""
    per: dict[str, list[float]] = {}
    zs = []
    for rgb, depth in frames:
        for k, v in {**depth_frame_stats(depth, rgb), **color_frame_stats(rgb)}.items():
            per.setdefault(k, []).append(v)
        zs.append(depth[np.isfinite(depth) & (depth > 0)][::7])
    out = {k: float(np.nanmedian(v)) if np.isfinite(v).any() else np.nan for k, v in per.items()}
    out["missing"] = float(np.mean(per["missing"]))
    b = np.asarray(per["brightness"])
    out["brightness_cv"] = float(b.std() / b.mean())
    z = np.concatenate(zs)
    out.update(
        z_p1=float(np.percentile(z, 1)),
        z_p50=float(np.percentile(z, 50)),
        z_p99=float(np.percentile(z, 99)),
        z_max=float(z.max()),
        **{"z_lt_0.5": float((z < 0.5).mean()), "z_gt_4.5": float((z > 4.5).mean())},
    )
    return out


def timing(width: int, height: int, frames: int, rounds: int) -> dict[str, float]:
    """Median milliseconds per frame of each synthetic column, interleaved rounds."""
    from uniffield.data.synthetic import SyntheticScene

    scenes = {
        name: SyntheticScene(split="val", scene=0, num_frames=frames, width=width,
                             height=height, cache=False, **kw)
        for name, kw in SYNTHETIC.items()
    }  # fmt: skip
    for s in scenes.values():
        s.render_frame(0)  # warm-up: mesh and ray-casting structure
    times: dict[str, list[float]] = {name: [] for name in scenes}
    for _ in range(rounds):
        for name, s in scenes.items():
            t0 = time.perf_counter()
            for i in range(frames):
                s.render_frame(i)
            times[name].append(1000 * (time.perf_counter() - t0) / frames)
    return {name: statistics.median(t) for name, t in times.items()}


# -- table -------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--real", type=int, default=24, help="frames per real sequence")
    ap.add_argument("--scenes", type=int, default=4, help="synthetic val scenes")
    ap.add_argument("--frames", type=int, default=6, help="frames per synthetic scene")
    ap.add_argument("--only", nargs="*", default=None, help="synthetic columns to compute")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    ap.add_argument("--timing", action="store_true", help="render time per frame only")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of --timing")
    a = ap.parse_args()
    if a.timing:
        for w, h in ((320, 240), (640, 480)):
            ms = timing(w, h, a.frames, a.rounds)
            out = {f"{k}_ms": round(v, 1) for k, v in ms.items()}
            out.update({f"{k}_ratio": round(v / ms["clean"], 3) for k, v in ms.items()})
            print(json.dumps({"size": f"{w}x{h}", **out}), flush=True)
        return
    cols: dict[str, dict[str, float]] = {}
    kitchen = SHARED / "7scenes-redkitchen"
    if kitchen.is_dir():
        cols["7sc-kitchen"] = column_stats(sevenscenes_frames(kitchen, a.real))
    for name in TUM:
        if (SHARED / name / "associations.txt").is_file():
            short = name.replace("rgbd_dataset_freiburg", "tum-fr")
            cols[short] = column_stats(tum_frames(SHARED / name, a.real))
    for name, kwargs in SYNTHETIC.items():
        if a.only is not None and name not in a.only:
            continue
        times: list[float] = []
        cols[f"syn-{name}"] = column_stats(synthetic_frames(kwargs, a.scenes, a.frames, times))
        cols[f"syn-{name}"]["ms_per_frame"] = 1000 * statistics.median(times)
    if a.json:
        print(json.dumps({c: {k: round(v, 4) for k, v in st.items()} for c, st in cols.items()}))
        return
    names = list(cols)
    width = max(11, *(len(n) + 1 for n in names))
    print(f"{'statistic':<14}" + "".join(f"{n:>{width}}" for n in names))
    for row in ROWS:
        vals = [cols[n].get(row, np.nan) for n in names]
        print(f"{row:<14}" + "".join(f"{v:>{width}.4g}" for v in vals))


if __name__ == "__main__":
    main()
