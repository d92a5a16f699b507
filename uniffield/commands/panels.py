"""Novel-view panels of a learned field: rendered maps beside the ground truth, their errors and
their uncertainties, with the metrics they yield (PSNR, depth error, feature distance, and the
Spearman correlation of each uncertainty with its error)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from uniffield.types import Camera


def feature_pca(
    *maps: np.ndarray,
    valid: list[np.ndarray] | None = None,
    normalize: bool = True,
    reference: int | None = None,
    max_fit: int = 20000,
) -> list[np.ndarray]:
    """Project ``(H, W, D)`` feature maps on one basis, the first three principal components of
    all of them together (or of one reference map), with one scaling, so that the colours
    compare across the maps: equal features get equal colours in every map.

    Args:
        valid: per map, an ``(H, W)`` mask of the pixels that count (the others are black).
        normalize: L2-normalise every feature first (default), the cosine geometry the feature
            distance and the teachers use: a map and any positive multiple of it get the same
            colours, as do unit-norm teacher features and rendered ones of smaller norm (a
            volume-rendered feature is a weighted sum). Zero features are then left out (black).
        reference: fit the mean and the principal axes on this map's features only (e.g. the
            teacher's, so that the colours are its axes and the other maps are seen on them);
            ``None``: on all maps' features together.
        max_fit: the basis and mean are fitted on at most about this many features (an even
            stride through the valid ones of all maps).

    Returns:
        ``(H, W, 3)`` float32 images in ``[0, 1]``: the projections scaled by their 1st/99th
        percentiles over all the maps' valid pixels, one scaling for all.
    """
    flat = [np.asarray(m, np.float32).reshape(-1, m.shape[-1]) for m in maps]
    masks = [np.asarray(v).reshape(-1) for v in valid] if valid else [None] * len(flat)
    norms, keep = [], []
    for f, k in zip(flat, masks, strict=True):
        n = np.sqrt(np.einsum("ij,ij->i", f, f)) if normalize else None
        ok = np.ones(len(f), bool) if k is None else k.astype(bool)
        if n is not None:
            ok = ok & (n > 1e-12)
        norms.append(n)
        keep.append(ok)
    idx = [np.flatnonzero(k) for k in keep]
    fit_on = range(len(flat)) if reference is None else [reference]
    total = sum(len(idx[j]) for j in fit_on)
    if total < 4:
        return [np.zeros((*m.shape[:2], 3), np.float32) for m in maps]
    # the basis: an even stride through the valid features of the fitted maps in turn
    step, off, fit = max(1, total // max_fit), 0, []
    for j in fit_on:
        f, i, n = flat[j], idx[j], norms[j]
        pick = i[(-off) % step :: step]
        rows = f[pick].astype(np.float64)
        fit.append(rows / n[pick, None] if n is not None else rows)
        off += len(i)
    x = np.concatenate(fit)
    mu = x.mean(0)
    _, vecs = np.linalg.eigh((x - mu).T @ (x - mu))
    basis = vecs[:, ::-1][:, :3]
    basis *= np.sign(basis[np.abs(basis).argmax(0), range(basis.shape[1])])  # a fixed sign
    if basis.shape[1] < 3:
        basis = np.pad(basis, ((0, 0), (0, 3 - basis.shape[1])))
    b32, shift = basis.astype(np.float32), mu @ basis
    proj = []
    for f, n in zip(flat, norms, strict=True):
        p = (f @ b32).astype(np.float64)  # (f / |f|) @ B = (f @ B) / |f|: no normalised copy
        if n is not None:
            p /= np.maximum(n, 1e-12)[:, None]
        proj.append(p - shift)
    allp = np.concatenate([p[k] for p, k in zip(proj, keep, strict=True)])
    lo, hi = np.percentile(allp, 1, axis=0), np.percentile(allp, 99, axis=0)
    out = []
    for p, k, m in zip(proj, keep, maps, strict=True):
        img = np.clip((p - lo) / np.maximum(hi - lo, 1e-9), 0, 1)
        img[~k] = 0.0
        out.append(img.reshape(*m.shape[:2], 3).astype(np.float32))
    return out


def _spearman(u: np.ndarray, err: np.ndarray) -> float | None:
    from scipy.stats import spearmanr

    if u.size < 10 or np.ptp(u) == 0 or np.ptp(err) == 0:
        return None
    return float(spearmanr(u, err).statistic)


def colormap_image(
    values: np.ndarray, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
    from uniffield.eval.images import colormap

    return colormap(values.reshape(-1), lo, hi).reshape(*values.shape[:2], 3)


def _depth_top(depth: np.ndarray) -> float:
    """The top of :func:`uniffield.eval.images.depth_to_rgb`'s default scale of ``depth``."""
    d = np.asarray(depth, np.float64)
    ok = np.isfinite(d) & (d > 0)
    return float(np.percentile(d[ok], 99)) if ok.any() else 1.0


@dataclass
class Tile:
    """One tile of a panel: an ``(H, W, 3)`` image in ``[0, 1]`` (``None``: a dark tile saying
    :data:`NO_GT`), its title, and below it either a colour bar (``bar``: ``(lo, hi, unit,
    colors)``, see :func:`uniffield.eval.images.colorbar`) or a one-line ``caption`` (or
    nothing)."""

    image: np.ndarray | None
    title: str
    bar: tuple[float, float, str, Any] | None = None
    caption: str = ""


#: What a tile without ground truth says.
NO_GT = "no ground truth"

#: Tiles less than this many pixels high are scaled up (nearest neighbour) by an integer factor
#: before labelling, so that their titles fit.
MIN_TILE_HEIGHT = 96


def tile_scale(height: int) -> int:
    """The integer factor tiles ``height`` pixels high are scaled up by in a panel."""
    return max(1, -(-MIN_TILE_HEIGHT // max(1, int(height))))


def compose_panel(rows: list[list[Tile]], gap: int = 2) -> np.ndarray:
    """Lay out rows of equally sized tiles, each with its title strip above and its colour bar
    (or caption, or a blank strip of the same height) below, ``gap`` white pixels apart.

    Tiles less than :data:`MIN_TILE_HEIGHT` pixels high are first scaled up by the integer
    factor :func:`tile_scale` (nearest neighbour: every rendered pixel stays a square block).
    """
    from uniffield.eval.images import colorbar, label_size, text_tile, title_strip

    h, w = next(t.image for r in rows for t in r if t.image is not None).shape[:2]
    f = tile_scale(h)
    size = label_size(h * f)
    bar_size = max(10, size - 1)
    below_h = colorbar(w * f, 0.0, 1.0, size=bar_size).shape[0]
    cells = []
    for row in rows:
        line = []
        for t in row:
            if t.image is None:
                img = text_tile(NO_GT, h * f, w * f, size)
            else:
                img = np.asarray(t.image, np.float32)
            if f > 1 and t.image is not None:
                img = img.repeat(f, axis=0).repeat(f, axis=1)
            if t.bar is not None:
                lo, hi, unit, colors = t.bar
                below = colorbar(w * f, lo, hi, unit=unit, colors=colors, size=bar_size)
            elif t.caption:
                below = title_strip(t.caption, w * f, size=bar_size)
                below = np.pad(below, ((0, below_h - len(below)), (0, 0), (0, 0)), "edge")
            else:
                below = np.ones((below_h, w * f, 3), np.float32)
            line.append(np.concatenate([title_strip(t.title, w * f, size), img, below[:below_h]]))
        cells.append(line)
    cell_h, cell_w = cells[0][0].shape[:2]
    ncol = max(len(r) for r in cells)
    panel = np.ones(
        (len(cells) * cell_h + (len(cells) - 1) * gap, ncol * cell_w + (ncol - 1) * gap, 3),
        np.float32,
    )
    for i, line in enumerate(cells):
        for j, c in enumerate(line):
            y, x = i * (cell_h + gap), j * (cell_w + gap)
            panel[y : y + cell_h, x : x + cell_w] = c
    return panel


def mapped_tile(
    values: np.ndarray, title: str, lo: Any = None, hi: Any = None, unit: str = ""
) -> Tile:
    """A colour-mapped (viridis) tile of ``(H, W)`` values with a colour bar of its range (the
    2nd/98th percentiles, or ``lo``/``hi``)."""
    from uniffield.eval.images import colormap_range

    a, b = colormap_range(values, lo, hi)
    return Tile(colormap_image(values, lo, hi), title, (a, b, unit, None))


def depth_tile_of(d: np.ndarray, vmax: float, title: str) -> Tile:
    """A depth tile (:func:`~uniffield.eval.images.depth_to_rgb`, 0 black) with its bar in m."""
    from uniffield.eval.images import depth_colors, depth_to_rgb

    return Tile(depth_to_rgb(d, vmax), title, (0.0, vmax, "m", depth_colors))


def render_panels(
    field: Any,
    scene: Any,
    cameras: list[Camera],
    out: Path,
    teacher: Any = None,
    fast: bool = True,
) -> dict[str, Any]:
    """Render ``cameras`` and write one PNG panel per view (:func:`compose_panel`):

    - row 1: ground-truth rgb | rendered rgb | rgb error | ``u_rgb`` | ``u_rgb_total``;
    - row 2: ground-truth depth | rendered depth | depth error | ``u_tsdf`` | ``u_depth``;
    - row 3: teacher feature PCA | rendered feature PCA | feature cosine distance | ``u_feature``

    each tile titled, each colour-mapped one with a colour bar of its range (metres for depth and
    depth error; log-variances for the uncertainties, scaled by their 2nd/98th percentiles); the
    two feature tiles share one projection and scaling of the L2-normalised features on the
    teacher's principal axes (:func:`feature_pca`), so equal colours mean equal feature
    directions. Tiles without ground
    truth say so. Returns the metrics: PSNR, depth L1, feature cosine distance and, per
    uncertainty, the Spearman correlation of the rendered log-variance with the error over the
    pixels that have ground truth.
    """
    from uniffield.eval.images import psnr, save_png

    mapped, depth_tile = mapped_tile, depth_tile_of
    has_feat = int(field.model.feature_dim) > 0
    layers = ["rgb", "depth", "u_rgb", "u_tsdf", "opacity", "u_rgb_total", "u_depth"] + (
        ["feature", "u_feature"] if has_feat else []
    )
    acc: dict[str, list[float]] = {}
    pooled: dict[str, list[np.ndarray]] = {}
    t_render = []
    for k, cam in enumerate(cameras):
        t0 = time.perf_counter()
        maps = field.render(cam, layers, fast=fast)
        t_render.append(time.perf_counter() - t0)
        h, w = cam.height, cam.width
        rgb = np.clip(maps["rgb"], 0, 1)
        depth = maps["depth"][..., 0]
        gt = scene.render_view(cam) if scene is not None else None
        rows: list[list[Tile]] = []
        if gt is not None:
            valid = (gt["depth"] > 0) & (depth > 0)
            rgb_err = np.abs(rgb - gt["rgb"]).mean(-1)
            d_err = np.abs(depth - gt["depth"])
            if valid.any():
                acc.setdefault("psnr", []).append(psnr(rgb[valid], gt["rgb"][valid]))
                acc.setdefault("depth_l1", []).append(float(d_err[valid].mean()))
                pooled.setdefault("u_rgb", []).append(
                    np.stack([maps["u_rgb"][..., 0][valid], rgb_err[valid]])
                )
                pooled.setdefault("u_tsdf", []).append(
                    np.stack([maps["u_tsdf"][..., 0][valid], d_err[valid]])
                )
                for name, err in (("u_rgb_total", rgb_err), ("u_depth", d_err)):
                    u = maps[name][..., 0]
                    sel = valid & np.isfinite(u)  # NaN where the render found no surface
                    pooled.setdefault(name, []).append(np.stack([u[sel], err[sel]]))
            vmax = float(np.percentile(gt["depth"][gt["depth"] > 0], 99)) if valid.any() else None
            if vmax is None:  # what depth_to_rgb falls back to: the 99th percentile of each
                vmax = _depth_top(gt["depth"])
            rows.append(
                [
                    Tile(gt["rgb"], "ground truth"),
                    Tile(rgb, "rendered rgb"),
                    mapped(np.where(valid, rgb_err, 0), "|rgb error|", 0, 0.5),
                ]
            )
            rows.append(
                [
                    depth_tile(gt["depth"], vmax, "depth (gt)"),
                    depth_tile(depth, vmax, "rendered depth"),
                    mapped(np.where(valid, d_err, 0), "|depth error|", 0, 0.2, "m"),
                ]
            )
        else:
            valid = depth > 0
            rows.append(
                [
                    Tile(None, "ground truth"),
                    Tile(rgb, "rendered rgb"),
                    Tile(None, "|rgb error|"),
                ]
            )
            rows.append(
                [
                    Tile(None, "depth (gt)"),
                    depth_tile(depth, _depth_top(depth), "rendered depth"),
                    Tile(None, "|depth error|"),
                ]
            )
        rows[0].append(mapped(maps["u_rgb"][..., 0], "u_rgb (log-var)"))
        rows[1].append(mapped(maps["u_tsdf"][..., 0], "u_tsdf (log-var)"))
        rows[0].append(mapped(maps["u_rgb_total"][..., 0], "u_rgb_total (log-var)"))
        rows[1].append(mapped(maps["u_depth"][..., 0], "u_depth (log m^2)"))
        if has_feat:
            feat = maps["feature"]
            labels = gt.get("labels") if gt is not None else None
            if teacher is not None and labels is not None:
                tf = teacher.upsample(teacher.features_from_labels(labels), (h, w))
                tf = np.moveaxis(np.asarray(tf, np.float32), 0, -1)
                tvalid = (np.linalg.norm(tf, axis=-1) > 1e-6) & valid
                num = (feat * tf).sum(-1)
                den = np.linalg.norm(feat, axis=-1) * np.linalg.norm(tf, axis=-1) + 1e-9
                cos_d = 1.0 - num / den
                if tvalid.any():
                    acc.setdefault("feature_cos_dist", []).append(float(cos_d[tvalid].mean()))
                    pooled.setdefault("u_feature", []).append(
                        np.stack([maps["u_feature"][..., 0][tvalid], cos_d[tvalid]])
                    )
                pca_t, pca_o = feature_pca(tf, feat, valid=[tvalid, valid], reference=0)
                rows.append(
                    [
                        Tile(pca_t, "teacher PCA", caption="teacher's PCA axes"),
                        Tile(pca_o, "rendered PCA", caption="teacher's PCA axes"),
                        mapped(np.where(tvalid, cos_d, 0), "cosine distance", 0, 1),
                    ]
                )
            else:
                (pca_o,) = feature_pca(feat, valid=[valid])
                rows.append(
                    [
                        Tile(None, "teacher PCA"),
                        Tile(pca_o, "rendered PCA"),
                        Tile(None, "cosine distance"),
                    ]
                )
            rows[2].append(mapped(maps["u_feature"][..., 0], "u_feature (log-var)"))
        save_png(out / f"view_{k:02d}.png", compose_panel(rows))
    metrics: dict[str, Any] = {f"render/{k}": float(np.mean(v)) for k, v in acc.items()}
    for name, parts in pooled.items():
        both = np.concatenate(parts, axis=1)
        rho = _spearman(both[0], both[1])
        if rho is not None:
            metrics[f"uncertainty/spearman_{name}"] = rho
    metrics["render/views"] = len(cameras)
    if t_render:
        metrics["render/s_per_view"] = float(np.median(t_render))
    return metrics


# ----------------------------------------------------------------------------- held-out views
#: Layers of the learned field a held-out view needs (no feature head: real frames have no
#: teacher features to compare with, and it is the widest head).
HELDOUT_LAYERS = ("rgb", "depth", "u_rgb", "u_tsdf", "opacity", "u_rgb_total", "u_depth")


def render_learned_view(field: Any, camera: Camera, fast: bool = True, **options: Any) -> Any:
    """The learned field at a held-out camera as a :class:`~uniffield.eval.heldout.Render`: a
    pixel has a surface where the fast renderer's cheap pass found one (``surface_depth > 0``;
    with ``fast=False``, where the opacity exceeds 0.5).

    With ``fast``, ``depth`` is that surface's z-depth, the field's zero crossing: the geometry
    the mesh is extracted from, the point the colour is decoded and painted at, and the quantity
    the classical mesh's ray cast (:func:`render_mesh_view`) reports of the mesh. The
    volume-rendered expected depth is ``expected_depth``; it is pulled towards the camera by the
    density in front of a surface and blends depths at silhouettes (``docs/metrics.md``)."""
    from uniffield.eval.heldout import Render

    layers = list(HELDOUT_LAYERS)
    viewed = getattr(field, "views", None) is not None
    if viewed:
        layers += ["rgb_field", "u_rgb_views", "u_rgb_field", "u_tsdf_field"]
    if fast:
        layers.append("surface_depth")
        options = {"surface_depth": True, **options}
    maps = field.render(camera, layers, fast=fast, **options)
    surface = maps["surface_depth"][..., 0] if fast else None
    hit = surface > 0 if surface is not None else maps["opacity"][..., 0] > 0.5
    expected = maps["depth"][..., 0]
    return Render(
        rgb=np.clip(maps["rgb"], 0.0, 1.0),
        depth=surface if surface is not None else expected,
        hit=hit,
        u_rgb=maps["u_rgb"][..., 0],
        u_tsdf=maps["u_tsdf"][..., 0],
        surface_depth=surface,
        u_rgb_total=maps["u_rgb_total"][..., 0],
        u_depth=maps["u_depth"][..., 0],
        rgb_field=np.clip(maps["rgb_field"], 0.0, 1.0) if viewed else None,
        u_rgb_views=maps["u_rgb_views"][..., 0] if viewed else None,
        u_rgb_field=maps["u_rgb_field"][..., 0] if viewed else None,
        u_tsdf_field=maps["u_tsdf_field"][..., 0] if viewed else None,
        expected_depth=expected if surface is not None else None,
    )


def view_coloured(render: Any, views: Any, camera: Camera) -> Any:
    """``render`` (its surface: ``depth`` where ``hit``) with the colour of the stored frames
    ``views`` (:class:`~uniffield.rendering.views.ViewColour`) where one sees the surface; the
    classical mesh under the learned field's view colour, to tell the two apart."""
    from dataclasses import replace

    return replace(render, rgb=views.paint(camera, render.rgb, render.depth, render.hit)[0])


def render_mesh_view(caster: Any, camera: Camera) -> Any:
    """A mesh ray-cast (:class:`~uniffield.rendering.mesh_raycast.MeshRaycaster`, or ``None``
    for an empty mesh: no surface anywhere) as a :class:`~uniffield.eval.heldout.Render`."""
    from uniffield.eval.heldout import Render

    h, w = camera.height, camera.width
    if caster is None:
        return Render(
            np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.float32), np.zeros((h, w), bool)
        )
    r = caster.render(camera)
    return Render(r["rgb"], r["depth"], r["depth"] > 0)


def _fmt(v: float, unit: str, digits: int = 1) -> str:
    return "n/a" if not np.isfinite(v) else f"{v:.{digits}f}{unit}"


def heldout_panel(view: Any, renders: dict[str, Any], row: dict[str, Any], key: Any) -> np.ndarray:
    """The panel of one held-out view (:func:`compose_panel`):

    - row 1: real rgb | each method's rgb | each method's ``|rgb error|`` | ``u_rgb`` |
      ``u_rgb_total``;
    - row 2: real depth | each method's depth | each method's ``|depth error|`` | ``u_tsdf`` |
      ``u_depth``

    (the uncertainty tiles when the first method has them). Errors are shown where the real
    depth is valid and that method has a surface (elsewhere black), on 0..0.5 (rgb, mean over
    channels) and 0..0.2 m (depth); depths share one scale, the real depth's 99th percentile.
    Titles give each method's PSNR and depth L1 on the common pixels (``row``, from
    :meth:`~uniffield.eval.heldout.HeldoutScores.add`; ``key(method, name)`` its keys).
    """
    valid = view.valid
    vmax = _depth_top(view.depth)
    top = [Tile(view.rgb, f"real rgb ({view.frame_id})")]
    bottom = [depth_tile_of(view.depth, vmax, "real depth")]
    errs_top, errs_bottom = [], []
    for name, r in renders.items():
        psnr_v = row.get(key(name, "psnr"), float("nan"))
        l1 = row.get(key(name, "depth_l1"), float("nan"))
        top.append(Tile(np.clip(r.rgb, 0, 1), f"{name} rgb, {_fmt(psnr_v, ' dB')}"))
        bottom.append(depth_tile_of(r.depth * r.hit, vmax, f"{name} depth, L1 {_fmt(l1, ' m', 3)}"))
        ok = valid & r.hit
        rgb_err = np.abs(np.clip(r.rgb, 0, 1) - view.rgb).mean(-1)
        d_err = np.abs(r.depth - view.depth)
        errs_top.append(mapped_tile(np.where(ok, rgb_err, 0), f"{name} |rgb error|", 0, 0.5))
        errs_bottom.append(
            mapped_tile(np.where(ok, d_err, 0), f"{name} |depth error|", 0, 0.2, "m")
        )
    top += errs_top
    bottom += errs_bottom
    first = next(iter(renders.values()))
    if first.u_rgb is not None:
        top.append(mapped_tile(first.u_rgb, "u_rgb (log-var)"))
    if first.u_tsdf is not None:
        bottom.append(mapped_tile(first.u_tsdf, "u_tsdf (log-var)"))
    if first.u_rgb_total is not None:
        top.append(mapped_tile(first.u_rgb_total, "u_rgb_total (log-var)"))
    if first.u_depth is not None:
        bottom.append(mapped_tile(first.u_depth, "u_depth (log m^2)"))
    return compose_panel([top, bottom])


def render_heldout(
    frames: Any,
    out: Path,
    *,
    field: Any = None,
    mesh: Any = None,
    fast: bool = True,
    image_scale: float = 1.0,
    max_panels: int = 8,
    options: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Render every held-out frame of ``frames`` (an iterable of real
    :class:`~uniffield.types.RGBDFrame`, with ``indices`` to count them) with the learned
    ``field`` (when given) and by ray-casting ``mesh`` (the classical fusion of the same
    frames, when given), and score each against the real frame
    (:class:`~uniffield.eval.heldout.HeldoutScores`, ``docs/metrics.md``).

    Writes ``heldout_XX.png`` (:func:`heldout_panel`) for at most ``max_panels`` held-out
    frames, evenly spaced (``XX`` the held-out frame's position among them). Returns the
    ``heldout/*`` metrics (the learned field's plain, the mesh's as ``heldout/classical_*`` when
    both are given) and the per-frame rows (with ``camera``, the frame's own full-size camera).
    """
    from uniffield.eval.heldout import HeldoutScores, Render, target_view
    from uniffield.eval.images import save_png

    methods = (["learned"] if field is not None else []) + (
        ["classical"] if mesh is not None else []
    )
    if not methods:
        return {}, []
    caster = None
    if mesh is not None and not mesh.is_empty:
        from uniffield.rendering.mesh_raycast import MeshRaycaster

        caster = MeshRaycaster(mesh)
    if field is not None and mesh is not None and caster is None:
        methods = ["learned"]  # an empty classical mesh covers nothing: score the field alone
    views = getattr(field, "views", None) if field is not None else None
    if views is not None:
        # the view colour's share: the learned field with its own colour, the classical mesh
        # with the same view colour
        methods += ["field_colour"] + (["classical_views"] if "classical" in methods else [])
    scores = HeldoutScores(methods)
    n = len(getattr(frames, "indices", [])) or None
    panels = set()
    if n and max_panels > 0:
        panels = set(np.linspace(0, n - 1, min(max_panels, n)).round().astype(int).tolist())
    times: dict[str, list[float]] = {m: [] for m in methods}
    size = None
    for k, frame in enumerate(frames):
        view = target_view(frame, image_scale)
        size = (view.camera.width, view.camera.height)
        renders: dict[str, Any] = {}
        for m in methods:
            t0 = time.perf_counter()
            if m == "learned":
                renders[m] = render_learned_view(field, view.camera, fast, **(options or {}))
            elif m == "classical":
                renders[m] = render_mesh_view(caster, view.camera)
            elif m == "field_colour":
                r = renders["learned"]
                renders[m] = Render(r.rgb_field, r.depth, r.hit, surface_depth=r.surface_depth)
            else:
                renders[m] = view_coloured(renders["classical"], views, view.camera)
            times[m].append(time.perf_counter() - t0)
        row = scores.add(view, renders)
        row["index"] = k
        row["camera"] = frame.camera
        if k in panels or (n is None and k < max_panels):
            shown = {m: renders[m] for m in methods[:2]}  # the learned field and the mesh
            save_png(out / f"heldout_{k:02d}.png", heldout_panel(view, shown, row, scores.key))
    metrics = scores.metrics()
    for m in methods:
        if times[m]:
            metrics[scores.key(m, "s_per_view")] = float(np.median(times[m]))
    metrics["heldout/image_scale"] = float(image_scale)
    if field is not None:  # which depth of the field heldout/depth_l1 scores
        metrics["heldout/depth"] = "surface" if fast else "expected"
    if size is not None:
        metrics["heldout/width"], metrics["heldout/height"] = size
    return metrics, scores.rows
