"""The pictures of ``uniffield eval``: matplotlib figures written as PNG files.

Three pictures, each a ``plot_*`` function that writes a PNG (atomically: a temporary file in
the same folder, then ``os.replace``, via :func:`uniffield.io_utils.atomic_write`) and returns
its path, and a ``*_figure`` function that builds the same :class:`~matplotlib.figure.Figure`
without writing it (to inspect or to save elsewhere):

- :func:`plot_sparsification`: the sparsification curves of one or more methods, to compare how
  well each method's uncertainty ranks its errors. The error of the pixels kept, as the most
  uncertain ones are removed (solid, one per method, its AUSE in the legend), against the
  oracle that removes the largest errors first (dashed; drawn once when the methods share it).
  The closer a method's curve is to its oracle, the better its uncertainty. A mapping
  ``modality -> methods`` gives one panel per modality (rgb, feature, tsdf, ...).
- :func:`plot_error_uncertainty`: a few views side by side, one row each: the ground truth, the
  prediction, its error and its uncertainty, to see *where* the uncertainty is high and whether
  that is where the errors are.
- :func:`plot_tsdf_slice`: one slice of a 3D TSDF error volume next to the same slice of its
  uncertainty, the unobserved voxels greyed out, to check that the 3D uncertainty is high where
  the reconstruction is wrong (and on unobserved space).

Figures are built with :class:`matplotlib.figure.Figure` and drawn by
:class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`, never through ``pyplot``: no global
figure registry, no backend switch, nothing left open. matplotlib is imported only when a
picture is made. Bad input raises :class:`~uniffield.errors.InputError` naming the argument and
what is wrong, before any file is touched.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from uniffield.errors import InputError
from uniffield.io_utils import atomic_write

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.colors import Colormap
    from matplotlib.figure import Figure

__all__ = [
    "DPI",
    "MAX_VIEWS",
    "error_uncertainty_figure",
    "plot_error_uncertainty",
    "plot_sparsification",
    "plot_tsdf_slice",
    "sparsification_figure",
    "tsdf_slice_figure",
]

#: Pixels per inch of the PNG files.
DPI = 100
#: :func:`plot_error_uncertainty` shows at most this many views (rows).
MAX_VIEWS = 8
#: The colour of masked pixels and voxels (outside ``valid``, unobserved, non-finite).
MASKED_GREY = "0.6"
#: Colour maps: of errors (0 dark, large bright) and of uncertainties.
ERROR_CMAP = "magma"
UNCERTAINTY_CMAP = "viridis"
#: The keys of a view of :func:`plot_error_uncertainty`, in column order, and column titles.
VIEW_COLUMNS = {
    "target": "target",
    "rgb": "prediction",
    "error": "error",
    "uncertainty": "uncertainty",
}
_VIEW_KEYS = (*VIEW_COLUMNS, "valid")
_CURVE_KEYS = ("fractions", "oracle", "prediction")
_AXIS_NAMES = ("x", "y", "z")


# ----------------------------------------------------------------------------- shared helpers
def _figure(rows: int, cols: int, size: tuple[float, float]) -> tuple[Figure, np.ndarray]:
    """A constrained-layout figure of ``rows x cols`` axes, each panel ``size = (width,
    height)`` inches; returns ``(figure, axes)`` with ``axes`` a ``(rows, cols)`` object array.
    """
    from matplotlib.figure import Figure

    w, h = size
    fig = Figure(figsize=(cols * w, rows * h), dpi=DPI, layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, axes


def _save(fig: Figure, path: str | Path) -> Path:
    """Draw ``fig`` with the Agg canvas and write it to ``path`` as PNG, atomically (a partial
    file never replaces ``path``); returns ``path`` as a :class:`~pathlib.Path`."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            canvas.print_png(f)

    return atomic_write(path, write)


def _cmap(name: str) -> Colormap:
    """The colour map ``name`` with NaN (masked) shown grey."""
    from matplotlib import colormaps

    return colormaps[name].with_extremes(bad=MASKED_GREY)


def _float_array(name: str, value: Any) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise InputError(f"{name}: not a numeric array ({e})") from None


def _bool_mask(name: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a bool mask of ``shape`` (bool, or 0/1 integers)."""
    m = np.asarray(value)
    if m.dtype != bool:
        if not np.issubdtype(m.dtype, np.integer) or not np.isin(m, (0, 1)).all():
            raise InputError(f"{name}: must be a bool mask (or 0/1 integers), got dtype {m.dtype}")
        m = m.astype(bool)
    if m.shape != shape:
        raise InputError(f"{name}: shape {m.shape} does not match the shape {shape}")
    return m


def _robust_range(values: np.ndarray, lo_pct: float | None, hi_pct: float) -> tuple[float, float]:
    """``(lo, hi)`` colour limits from the finite ``values``: the ``lo_pct`` and ``hi_pct``
    percentiles (``lo_pct=None``: from 0, or the minimum when it is negative); ``(0, 1)`` when
    there is no finite value; ``hi > lo`` always."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return 0.0, 1.0
    lo = min(0.0, float(v.min())) if lo_pct is None else float(np.percentile(v, lo_pct))
    hi = float(np.percentile(v, hi_pct))
    if not hi > lo:
        hi = lo + max(abs(lo) * 1e-6, 1e-12)
    return lo, hi


def _no_ticks(ax: Axes) -> None:
    ax.set_xticks([])
    ax.set_yticks([])


# ----------------------------------------------------------------------------- sparsification
def _is_curve(value: Any) -> bool:
    """A sparsification curve (perhaps an incomplete one): a mapping with one of the keys
    ``fractions``, ``oracle``, ``prediction``, or an object (not a mapping) with one of those
    attributes."""
    if isinstance(value, Mapping):
        return any(k in value for k in _CURVE_KEYS)
    return any(hasattr(value, k) for k in _CURVE_KEYS)


def _curve_field(name: str, curve: Any, key: str) -> Any:
    if isinstance(curve, Mapping):
        if key not in curve:
            raise InputError(f"{name}: missing {key!r} (a curve needs {', '.join(_CURVE_KEYS)})")
        return curve[key]
    if not hasattr(curve, key):
        raise InputError(f"{name}: no attribute {key!r} (a curve needs {', '.join(_CURVE_KEYS)})")
    return getattr(curve, key)


def _optional_field(curve: Any, key: str) -> Any:
    return curve.get(key) if isinstance(curve, Mapping) else getattr(curve, key, None)


def _curve(name: str, curve: Any, metric: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """``(fractions, oracle, prediction, ause)`` of one curve, checked."""
    arrays = []
    for key in _CURVE_KEYS:
        a = _float_array(f"{name}.{key}", _curve_field(name, curve, key))
        if a.ndim != 1 or a.size < 2:
            raise InputError(f"{name}.{key}: must be 1-d with at least 2 values, got {a.shape}")
        if not np.isfinite(a).all():
            raise InputError(f"{name}.{key}: {int((~np.isfinite(a)).sum())} non-finite value(s)")
        arrays.append(a)
    f, oracle, prediction = arrays
    for key, a in zip(_CURVE_KEYS[1:], arrays[1:], strict=True):
        if a.size != f.size:
            raise InputError(
                f"{name}.{key}: length {a.size} does not match the length {f.size} of "
                f"{name}.fractions"
            )
    if (np.diff(f) <= 0).any():
        raise InputError(f"{name}.fractions: must be strictly increasing")
    own = _optional_field(curve, "metric")
    if own is not None and str(own) != metric:
        raise InputError(
            f"{name}: its metric {own!r} differs from metric={metric!r} (pass metric={own!r})"
        )
    ause = _optional_field(curve, "ause")
    if ause is None:
        ause = float(np.trapezoid(prediction - oracle, f))
    else:
        try:
            ause = float(ause)
        except (TypeError, ValueError):
            raise InputError(f"{name}.ause: not a number, got {ause!r}") from None
    return f, oracle, prediction, ause


def _panels(curves: Any) -> dict[str | None, dict[str, Any]]:
    """``{modality or None: {method: curve}}`` from either form of ``curves``."""
    if not isinstance(curves, Mapping):
        raise InputError(f"curves: must be a mapping method -> curve, got {type(curves).__name__}")
    if not curves:
        raise InputError("curves: empty (no method to plot)")
    kinds = set()
    for k, v in curves.items():
        if _is_curve(v):
            kinds.add("curve")
        elif isinstance(v, Mapping):
            kinds.add("modality")
        else:
            raise InputError(
                f"curves[{k!r}]: neither a curve (an object or dict with "
                f"{', '.join(_CURVE_KEYS)}) nor a mapping method -> curve, got {type(v).__name__}"
            )
    if len(kinds) > 1:
        raise InputError(
            "curves: mixes curves and modality mappings; give either method -> curve or "
            "modality -> (method -> curve)"
        )
    if kinds == {"curve"}:
        return {None: {str(k): v for k, v in curves.items()}}
    panels: dict[str | None, dict[str, Any]] = {}
    for mod, methods in curves.items():
        if not methods:
            raise InputError(f"curves[{mod!r}]: empty (no method to plot)")
        for k, v in methods.items():
            if not _is_curve(v):
                raise InputError(
                    f"curves[{mod!r}][{k!r}]: not a curve (an object or dict with "
                    f"{', '.join(_CURVE_KEYS)}), got {type(v).__name__}"
                )
        panels[str(mod)] = {str(k): v for k, v in methods.items()}
    return panels


def _same_oracle(a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> bool:
    return (
        a[0].shape == b[0].shape
        and np.allclose(a[0], b[0], rtol=1e-9, atol=1e-12)
        and np.allclose(a[1], b[1], rtol=1e-9, atol=1e-12)
    )


def _draw_sparsification(
    ax: Axes, methods: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, float]], metric: str
) -> None:
    from matplotlib import rcParams

    colours = rcParams["axes.prop_cycle"].by_key().get("color", ["C0"])
    colour = {m: colours[i % len(colours)] for i, m in enumerate(methods)}
    groups: list[tuple[tuple[np.ndarray, np.ndarray], list[str]]] = []
    for m, (f, oracle, _, _) in methods.items():
        for key, names in groups:
            if _same_oracle(key, (f, oracle)):
                names.append(m)
                break
        else:
            groups.append(((f, oracle), [m]))
    for (f, oracle), names in groups:
        shared = len(groups) == 1
        ax.plot(
            f,
            oracle,
            linestyle="--",
            linewidth=1.2,
            color="0.25" if shared else colour[names[0]],
            label="oracle" if shared else f"oracle ({', '.join(names)})",
        )
    for m, (f, _, prediction, ause) in methods.items():
        ax.plot(f, prediction, linewidth=1.8, color=colour[m], label=f"{m} (AUSE {ause:.4f})")
    ax.set_xlim(0.0, 1.0)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("fraction of pixels removed")
    ax.set_ylabel(f"normalised {metric.upper()}")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small", loc="best")


def sparsification_figure(
    curves: Mapping[str, Any], *, title: str | None = None, metric: str = "mae"
) -> Figure:
    """The figure of :func:`plot_sparsification`, not written (see there for the arguments).

    Returns:
        The figure: one axes per panel (``len(fig.axes)`` is the number of modalities, 1 for
        the single-panel form).
    """
    if not isinstance(metric, str) or not metric:
        raise InputError(f"metric: must be a non-empty string, got {metric!r}")
    panels = _panels(curves)
    checked: dict[str | None, dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, float]]] = {}
    for mod, methods in panels.items():
        prefix = "curves" if mod is None else f"curves[{mod!r}]"
        checked[mod] = {m: _curve(f"{prefix}[{m!r}]", c, metric) for m, c in methods.items()}
    n = len(checked)
    cols = min(n, 3)
    rows = math.ceil(n / cols)
    fig, axes = _figure(rows, cols, (4.8, 3.6))
    flat = list(axes.flat)
    for ax, (mod, methods) in zip(flat, checked.items(), strict=False):
        _draw_sparsification(ax, methods, metric)
        if mod is not None:
            ax.set_title(mod)
    for ax in flat[n:]:
        ax.remove()
    if title is not None:
        fig.suptitle(str(title))
    return fig


def plot_sparsification(
    curves: Mapping[str, Any],
    path: str | Path,
    *,
    title: str | None = None,
    metric: str = "mae",
) -> Path:
    """Write the sparsification curves of one or more methods as a PNG.

    Each panel shows, per method, its prediction curve (solid; the error of the pixels kept as
    the most uncertain ones are removed) with its AUSE in the legend, and the oracle curves
    (dashed; the largest errors removed first). Methods whose oracles are equal (same fractions
    and values, up to round-off) share one oracle curve, labelled "oracle" when all of them
    share it and "oracle (method, ...)" when the panel has several (methods that score the
    same predictions share the raw oracle, but each view's curves are normalised by the
    maximum of both, so normalised oracles usually differ). Curves are drawn as given:
    :class:`~uniffield.eval.uncertainty_metrics.SparsificationSummary` curves are already
    normalised (``x``: the fraction of pixels removed, ``y``: the normalised error).

    Args:
        curves: either ``method name -> curve`` (one panel) or ``modality -> (method name ->
            curve)`` (one panel per modality, e.g. ``rgb``, ``feature``, ``tsdf``; at most 3
            panels a row). A *curve* is an object with the attributes ``fractions``,
            ``oracle`` and ``prediction`` (1-d arrays of equal length, fractions strictly
            increasing; e.g. a ``SparsificationSummary`` or a ``Sparsification``) or a dict
            with those keys; the two forms are told apart by the values: a value with one of
            those keys or attributes is a curve, any other mapping a modality. Its AUSE
            is its ``ause`` attribute or key when present, else ``np.trapezoid(prediction -
            oracle, fractions)``. A curve with a ``metric`` must have ``metric``'s.
        path: the PNG file to write (its folder is created).
        title: the figure's title.
        metric: the error metric, named on the y axis (``"mae"``, ``"rmse"``, ...).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: ``curves`` is empty, mixes the two forms, or holds a curve with a missing
            field, arrays that are not 1-d, of unequal length or non-finite, or of another
            metric.
    """
    return _save(sparsification_figure(curves, title=title, metric=metric), path)


# ----------------------------------------------------------------------------- error / uncertainty
def _view(i: int, view: Any) -> dict[str, np.ndarray]:
    """View ``i`` checked: its images as float arrays (NaN outside ``valid`` and where not
    finite, RGB values clipped to [0, 1]) and ``valid`` as a bool mask."""
    name = f"views[{i}]"
    if not isinstance(view, Mapping):
        raise InputError(f"{name}: must be a dict, got {type(view).__name__}")
    unknown = [k for k in view if k not in _VIEW_KEYS]
    if unknown:
        raise InputError(f"{name}: unknown key(s) {unknown}; a view has some of {_VIEW_KEYS}")
    present = [k for k in VIEW_COLUMNS if view.get(k) is not None]
    if not present:
        raise InputError(f"{name}: has none of {tuple(VIEW_COLUMNS)} (nothing to show)")
    out: dict[str, np.ndarray] = {}
    shape: tuple[int, ...] | None = None
    source = ""
    for key in present:
        raw = np.asarray(view[key])
        a = _float_array(f"{name}[{key!r}]", raw)
        if key in ("rgb", "target"):
            if a.ndim != 3 or a.shape[-1] != 3:
                raise InputError(f"{name}[{key!r}]: must be (H, W, 3), got shape {a.shape}")
            if raw.dtype == np.uint8:
                a = a / 255.0
            pix = a.shape[:2]
        else:
            if a.ndim != 2:
                raise InputError(f"{name}[{key!r}]: must be (H, W), got shape {a.shape}")
            pix = a.shape
        if shape is None:
            shape, source = pix, key
        elif pix != shape:
            raise InputError(
                f"{name}[{key!r}]: pixel shape {pix} does not match the shape {shape} of "
                f"{name}[{source!r}]"
            )
        out[key] = a
    assert shape is not None
    valid = (
        np.ones(shape, bool)
        if view.get("valid") is None
        else _bool_mask(f"{name}['valid']", view["valid"], shape)
    )
    for key, a in out.items():
        if a.ndim == 3:
            bad = ~valid | ~np.isfinite(a).all(axis=-1)
            rgba = np.ones((*shape, 4))
            rgba[..., :3] = np.clip(np.nan_to_num(a), 0.0, 1.0)
            rgba[bad, 3] = 0.0  # transparent: the grey axes background shows
            out[key] = rgba
        else:
            out[key] = np.where(valid & np.isfinite(a), a, np.nan)
    return out


def error_uncertainty_figure(
    views: Sequence[Mapping[str, Any]], *, titles: Sequence[str] | None = None
) -> Figure:
    """The figure of :func:`plot_error_uncertainty`, not written (see there for the
    arguments)."""
    if isinstance(views, Mapping | str | bytes) or not isinstance(views, Sequence):
        raise InputError(f"views: must be a sequence of dicts, got {type(views).__name__}")
    if not views:
        raise InputError("views: empty (no view to show)")
    if len(views) > MAX_VIEWS:
        raise InputError(f"views: {len(views)} views; at most {MAX_VIEWS} can be shown")
    checked = [_view(i, v) for i, v in enumerate(views)]
    if titles is not None:
        if isinstance(titles, str) or not isinstance(titles, Sequence):
            raise InputError(f"titles: must be a sequence of strings, got {type(titles).__name__}")
        if len(titles) != len(checked):
            raise InputError(f"titles: {len(titles)} titles for {len(checked)} views")
    columns = [k for k in VIEW_COLUMNS if any(k in v for v in checked)]
    first = next(iter(checked[0].values()))
    aspect = float(np.clip(first.shape[0] / first.shape[1], 0.25, 4.0))
    cell_w = 2.8
    fig, axes = _figure(len(checked), len(columns), (cell_w, cell_w * aspect + 0.3))
    for r, view in enumerate(checked):
        for c, key in enumerate(columns):
            ax = axes[r, c]
            _no_ticks(ax)
            if r == 0:
                ax.set_title(VIEW_COLUMNS[key])
            if c == 0 and titles is not None:
                ax.set_ylabel(str(titles[r]))
            if key not in view:
                for s in ax.spines.values():
                    s.set_visible(False)
                ax.text(0.5, 0.5, "not given", ha="center", va="center", transform=ax.transAxes)
                continue
            a = view[key]
            if a.ndim == 3:
                ax.set_facecolor(MASKED_GREY)
                ax.imshow(a, interpolation="nearest")
                continue
            ax.set_facecolor(MASKED_GREY)
            if key == "error":
                lo, hi = _robust_range(a, None, 99.0)
                cmap = _cmap(ERROR_CMAP)
            else:
                lo, hi = _robust_range(a, 1.0, 99.0)
                cmap = _cmap(UNCERTAINTY_CMAP)
            im = ax.imshow(a, cmap=cmap, vmin=lo, vmax=hi, interpolation="nearest")
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    return fig


def plot_error_uncertainty(
    views: Sequence[Mapping[str, Any]],
    path: str | Path,
    *,
    titles: Sequence[str] | None = None,
) -> Path:
    """Write a grid of views as a PNG: one row per view; columns target, prediction, error,
    uncertainty (those that some view has; a view without one shows "not given" there).

    The error and the uncertainty have a colour bar each (per view): the error from 0 (or its
    minimum when negative) to its 99th percentile, the uncertainty from its 1st to its 99th
    percentile (robust to a few extreme values), both over the valid, finite pixels. Pixels
    outside ``valid`` (and non-finite ones) are grey.

    Args:
        views: at most :data:`MAX_VIEWS` (8) dicts, each with some of: ``target`` (``(H, W,
            3)`` ground truth), ``rgb`` (``(H, W, 3)``, the prediction), both float in
            ``[0, 1]`` (clipped) or uint8; ``error`` (``(H, W)`` float); ``uncertainty``
            (``(H, W)`` float, e.g. a log-variance); ``valid`` (``(H, W)`` bool, optional).
            All arrays of a view share the pixel shape ``(H, W)``; views may differ in size.
        path: the PNG file to write (its folder is created).
        titles: one row title per view.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: no view or more than 8, a view that is not a dict, has an unknown key or
            none to show, an array of the wrong shape, or ``titles`` of the wrong length.
    """
    return _save(error_uncertainty_figure(views, titles=titles), path)


# ----------------------------------------------------------------------------- TSDF slice
def _int(name: str, value: Any) -> int:
    if isinstance(value, bool):
        raise InputError(f"{name}: must be an integer, got {value!r}")
    try:
        return operator.index(value)
    except TypeError:
        raise InputError(f"{name}: must be an integer, got {value!r}") from None


def tsdf_slice_figure(
    error: Any,
    uncertainty: Any,
    *,
    axis: int = 2,
    index: int | None = None,
    observed: Any = None,
    voxel_size: float | None = None,
) -> Figure:
    """The figure of :func:`plot_tsdf_slice`, not written (see there for the arguments)."""
    e = _float_array("error", error)
    if e.ndim != 3:
        raise InputError(f"error: must be a 3-d (X, Y, Z) volume, got shape {e.shape}")
    u = _float_array("uncertainty", uncertainty)
    if u.shape != e.shape:
        raise InputError(
            f"uncertainty: shape {u.shape} does not match the shape {e.shape} of error"
        )
    obs = None if observed is None else _bool_mask("observed", observed, e.shape)
    ax_i = _int("axis", axis)
    if ax_i not in (0, 1, 2):
        raise InputError(f"axis: must be 0, 1 or 2 (x, y, z), got {axis!r}")
    n = e.shape[ax_i]
    if index is None:
        if obs is None:
            k = n // 2
        else:
            counts = obs.sum(axis=tuple(a for a in range(3) if a != ax_i))
            if not counts.any():
                raise InputError("observed: selects no voxel (nothing to show)")
            k = int(np.argmax(counts))
    else:
        k = _int("index", index)
        if not 0 <= k < n:
            raise InputError(
                f"index: {k} is out of range for axis {ax_i} ({_AXIS_NAMES[ax_i]}) of size {n}; "
                f"must be in [0, {n - 1}]"
            )
    if voxel_size is not None:
        try:
            vs = float(voxel_size)
        except (TypeError, ValueError):
            raise InputError(f"voxel_size: must be a number, got {voxel_size!r}") from None
        if not (math.isfinite(vs) and vs > 0):
            raise InputError(f"voxel_size: must be finite and > 0, got {voxel_size!r}")
    # The slice as (horizontal, vertical) = the two remaining axes in order; drawn transposed
    # with origin "lower", so the first remaining axis runs left to right.
    h_ax, v_ax = (a for a in range(3) if a != ax_i)
    es, us = np.take(e, k, axis=ax_i), np.take(u, k, axis=ax_i)
    keep = np.ones(es.shape, bool) if obs is None else np.take(obs, k, axis=ax_i)
    es = np.where(keep & np.isfinite(es), es, np.nan)
    us = np.where(keep & np.isfinite(us), us, np.nan)
    nh, nv = es.shape
    aspect = float(np.clip(nv / nh, 0.25, 4.0))
    fig, axes = _figure(1, 2, (4.2, 3.6 * aspect + 0.6))
    unit = "voxels" if voxel_size is None else "m"
    scale = 1.0 if voxel_size is None else vs
    extent = (0.0, nh * scale, 0.0, nv * scale)
    where = f"{_AXIS_NAMES[ax_i]} = {k}"
    if voxel_size is not None:
        where += f" ({(k + 0.5) * vs:.3f} m)"
    panels = (
        ("TSDF error", es, _robust_range(es, None, 99.0), ERROR_CMAP),
        ("uncertainty", us, _robust_range(us, 1.0, 99.0), UNCERTAINTY_CMAP),
    )
    for ax, (label, a, (lo, hi), cmap) in zip(axes[0], panels, strict=True):
        ax.set_facecolor(MASKED_GREY)
        im = ax.imshow(
            a.T,
            origin="lower",
            extent=extent,
            cmap=_cmap(cmap),
            vmin=lo,
            vmax=hi,
            interpolation="nearest",
        )
        ax.set_title(f"{label}, {where}")
        ax.set_xlabel(f"{_AXIS_NAMES[h_ax]} ({unit})")
        ax.set_ylabel(f"{_AXIS_NAMES[v_ax]} ({unit})")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    return fig


def plot_tsdf_slice(
    error: Any,
    uncertainty: Any,
    path: str | Path,
    *,
    axis: int = 2,
    index: int | None = None,
    observed: Any = None,
    voxel_size: float | None = None,
) -> Path:
    """Write one slice of a TSDF error volume next to the same slice of its uncertainty as a
    PNG.

    The slice is perpendicular to ``axis``; the remaining two axes run left to right and bottom
    to top, in order (for ``axis=2``: x to the right, y up). The error is coloured from 0 (or
    its minimum when negative) to its 99th percentile, the uncertainty from its 1st to its 99th
    percentile, both over the shown voxels; unobserved and non-finite voxels are grey.

    Args:
        error: ``(X, Y, Z)`` per-voxel TSDF error (e.g. ``|pred - gt|``).
        uncertainty: ``(X, Y, Z)`` per-voxel uncertainty (e.g. a log-variance).
        path: the PNG file to write (its folder is created).
        axis: the axis the slice is perpendicular to: 0, 1 or 2 (x, y, z).
        index: the slice, in ``[0, size - 1]`` along ``axis``; default: the one with the most
            observed voxels when ``observed`` is given (the first of equals), else the middle
            (``size // 2``).
        observed: ``(X, Y, Z)`` bool, the voxels that were observed; the others are greyed
            out.
        voxel_size: the voxel edge in metres; when given the axes are in metres from the
            volume's corner (voxel ``i`` spans ``[i, i + 1) * voxel_size``), else in voxels.

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: a volume that is not 3-d, volumes (or ``observed``) of different shapes, an
            ``axis`` not in 0-2, an ``index`` out of range, an ``observed`` that selects nothing
            (with no ``index``), or a ``voxel_size`` that is not a positive number.
    """
    fig = tsdf_slice_figure(
        error, uncertainty, axis=axis, index=index, observed=observed, voxel_size=voxel_size
    )
    return _save(fig, path)
