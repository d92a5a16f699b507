"""Tables and figures of an evaluation sweep: ``uniffield report <sweep dir>``.

``uniffield eval`` writes one flat ``metrics.json`` per run directory (``meta/*`` keys say what
ran: ``meta/uncertainty``, ``meta/m_ref``, ``meta/depth_guidance``, ...) and a ``curves.json``
beside it (the mean sparsification curves per modality). :func:`collect` reads every
``metrics.json`` under a sweep folder; :func:`write_report` turns the rows into

- ``alignment.csv``: visual, semantic and geometry alignment, one row per
  (depth guidance, ``M_ref``). These metrics hardly depend on the uncertainty method, so where
  several methods ran the same setting the row is taken from one of them: ``heteroscedastic``
  if it ran, else the first in :data:`METHOD_ORDER` (column ``method`` says which);
- ``uncertainty.csv``: one row per (method, ``M_ref``, and depth guidance where both values
  occur) with, per modality, AUSE (MAE, MSE, RMSE), mean Spearman rho, the share of
  significant rho and the NLL, and the modality correlations (``corr/*``);
- ``tsdf3d.csv``: the 3D TSDF uncertainty metrics (``tsdf3d_*``), where any run has them;
- ``tables.md``: the same tables in Markdown (best uncertainty value per column in bold);
- ``sparsification_<modality>_mref<M>.png``: the sparsification curves of every method, one
  figure per (modality, ``M_ref``), where ``curves.json`` files exist and
  ``uniffield.eval.plots.plot_sparsification`` is available.

Where ``meta/dataset``, ``meta/checkpoint`` or ``meta/scenes`` take several values, they become
key columns too. Runs with the same key (repeated runs) are averaged (column ``runs`` counts
them). Missing values are empty in CSV and an em dash in Markdown.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uniffield.errors import InputError
from uniffield.io_utils import atomic_write, atomic_write_text

log = logging.getLogger(__name__)

#: Uncertainty methods in the order the tables list them; others follow alphabetically.
METHOD_ORDER = (
    "heteroscedastic",
    "mc_dropout",
    "mc_dropout_epistemic",
    "ensemble",
    "ensemble_epistemic",
    "indicator_only",
    "random",
)
#: Modalities of the uncertainty table, in order.
MODALITIES = ("rgb", "feature", "tsdf", "rgb_total", "depth")
#: Columns of the alignment table.
ALIGNMENT_COLUMNS = (
    "psnr",
    "ssim",
    "feature_cosine",
    "depth_l1",
    "depth_abs_rel",
    "depth_rmse",
    "depth_delta1",
    "fscore",
)
#: Columns of real-data runs (``uniffield eval`` on a scan): the classical fusion of the same
#: frames, and the learned field on the pixels both render; shown where a run has them.
CLASSICAL_COLUMNS = (
    "psnr_common",
    "classical_psnr",
    "depth_l1_common",
    "classical_depth_l1",
    "classical_fscore",
)
#: Per-modality columns of the uncertainty table (``<metric>/<modality>`` keys).
UNCERTAINTY_METRICS = (
    "ause_mae",
    "ause_mse",
    "ause_rmse",
    "spearman",
    "spearman_significant",
    "nll",
)
#: Metrics of the 3D TSDF rows (``tsdf3d_<set>/<metric>``), in this order; others follow.
TSDF3D_METRICS = ("ause_mae", "ause_mse", "ause_rmse", "aurg_mae", "spearman", "nll")
#: Meta keys that become key columns when they take several values in a sweep.
EXTRA_KEYS = ("meta/dataset", "meta/checkpoint", "meta/scenes")

METHOD, M_REF, GUIDANCE, RUN = "meta/uncertainty", "meta/m_ref", "meta/depth_guidance", "meta/run"
METRICS_FILE, CURVES_FILE = "metrics.json", "curves.json"
DASH = "\u2014"

_HEADERS = {
    METHOD: "method",
    M_REF: "M_ref",
    GUIDANCE: "depth guidance",
    "meta/dataset": "dataset",
    "meta/checkpoint": "checkpoint",
    "meta/scenes": "scenes",
    "psnr": "PSNR \u2191",
    "ssim": "SSIM \u2191",
    "feature_cosine": "feature cos",
    "depth_l1": "depth L1 \u2193",
    "depth_abs_rel": "AbsRel \u2193",
    "depth_rmse": "depth RMSE \u2193",
    "depth_delta1": "\u03b4 < 1.25 \u2191",
    "fscore": "F-score \u2191",
    "psnr_common": "PSNR, shared pixels \u2191",
    "classical_psnr": "classical PSNR",
    "depth_l1_common": "depth L1, shared pixels \u2193",
    "classical_depth_l1": "classical depth L1",
    "classical_fscore": "classical F-score",
    "ause_mae": "AUSE MAE \u2193",
    "ause_mse": "AUSE MSE \u2193",
    "ause_rmse": "AUSE RMSE \u2193",
    "aurg_mae": "AURG MAE \u2191",
    "spearman": "\u03c1 \u2191",
    "spearman_significant": "\u03c1 significant \u2191",
    "nll": "NLL \u2193",
}


# ----------------------------------------------------------------------------- reading
def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a readable JSON file ({e})") from e


def collect(sweep_dir: str | Path) -> list[dict[str, Any]]:
    """Every ``metrics.json`` under ``sweep_dir`` (recursively), sorted by path.

    Args:
        sweep_dir: a sweep folder (Hydra's multirun folder, or a single run directory).

    Returns:
        One dict per file: its keys, plus ``"meta/run"``, the file's folder relative to
        ``sweep_dir`` (POSIX style; ``"."`` for ``sweep_dir`` itself).

    Raises:
        InputError: ``sweep_dir`` is not a folder, or a ``metrics.json`` is not a JSON object
            (the message names the file).
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise InputError(f"{root} is not a folder")
    rows = []
    for path in sorted(root.rglob(METRICS_FILE), key=lambda p: p.relative_to(root).parts):
        if not path.is_file():
            continue
        data = _load_json(path)
        if not isinstance(data, dict):
            raise InputError(
                f"{path}: expected a JSON object of metrics, got {type(data).__name__}"
            )
        rows.append({**data, RUN: path.parent.relative_to(root).as_posix()})
    return rows


def incomplete_runs(sweep_dir: str | Path) -> list[str]:
    """Hydra run directories under ``sweep_dir`` (folders with a ``.hydra`` folder) without a
    ``metrics.json`` in or below them: runs that were interrupted or failed.

    Returns:
        Their paths relative to ``sweep_dir`` (POSIX style), sorted.
    """
    root = Path(sweep_dir)
    out = []
    for meta in sorted(root.rglob(".hydra")):
        run = meta.parent
        if meta.is_dir() and not any(p.is_file() for p in run.rglob(METRICS_FILE)):
            out.append(run.relative_to(root).as_posix())
    return out


# ----------------------------------------------------------------------------- values
def _number(v: Any) -> float | None:
    """A metric value as a float (``"inf"`` / ``"-inf"`` / ``"nan"`` strings too), or ``None``."""
    if isinstance(v, bool) or v is None:
        return None
    if isinstance(v, int | float):
        return float(v)
    if isinstance(v, str) and v.strip().lower() in ("inf", "+inf", "-inf", "nan"):
        return float(v)
    return None


def _method_rank(method: Any) -> tuple[int, str]:
    name = "" if method is None else str(method)
    if name in METHOD_ORDER:
        return METHOD_ORDER.index(name), ""
    return len(METHOD_ORDER), name


def _value_rank(v: Any) -> tuple[int, float, str]:
    """Missing last, numbers (and booleans) by value, anything else by its text."""
    if v is None:
        return 2, 0.0, ""
    if isinstance(v, bool | int | float):
        return 0, float(v), ""
    return 1, 0.0, str(v)


def _row_order(row: Mapping[str, Any], keys: Sequence[str]) -> tuple:
    parts: list[Any] = []
    for k in keys:
        parts.append(_method_rank(row.get(k)) if k == METHOD else _value_rank(row.get(k)))
    parts.append(str(row.get(RUN, "")))
    return tuple(parts)


def sort_rows(rows: Sequence[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
    """``rows`` by method (:data:`METHOD_ORDER`, then others alphabetically), ``M_ref``, depth
    guidance, the :data:`EXTRA_KEYS` and run."""
    return sorted(rows, key=lambda r: _row_order(r, (METHOD, M_REF, GUIDANCE, *EXTRA_KEYS)))


def _varying(rows: Sequence[Mapping[str, Any]], key: str) -> bool:
    return len({json.dumps(r.get(key), sort_keys=True, default=str) for r in rows}) > 1


def _group(
    rows: Sequence[Mapping[str, Any]], keys: Sequence[str]
) -> list[tuple[tuple, list[Mapping[str, Any]]]]:
    """``rows`` grouped by the values of ``keys``: groups sorted by ``keys`` (methods in
    :data:`METHOD_ORDER`), each group's rows in :func:`sort_rows` order."""
    groups: dict[str, tuple[tuple, list[Mapping[str, Any]]]] = {}
    for r in sort_rows(rows):
        values = tuple(r.get(k) for k in keys)
        key = json.dumps(values, sort_keys=True, default=str)
        groups.setdefault(key, (values, []))[1].append(r)
    return sorted(groups.values(), key=lambda g: _row_order(g[1][0], keys))


def _mean(rows: Sequence[Mapping[str, Any]], key: str) -> float | None:
    """The mean of ``key`` over the rows that have it (``None`` if none has)."""
    values = [x for x in (_number(r.get(key)) for r in rows) if x is not None]
    return math.fsum(values) / len(values) if values else None


# ----------------------------------------------------------------------------- tables
@dataclass
class Table:
    """A table of the report.

    Attributes:
        name: the stem of its CSV file (``alignment``, ``uncertainty``, ``tsdf3d``).
        title: its Markdown heading.
        columns: the CSV column names: key columns (``method``, ``m_ref``...), then the metric
            keys of ``metrics.json``, then ``runs`` (how many runs a row averages) and ``run``
            (their ``meta/run``, ``;``-separated).
        headers: the Markdown column headers, one per column.
        rows: one list of cells per row, as ``columns`` (``None``: missing).
        best: ``column index -> "min" / "max"`` where the best value is set in bold.
        notes: lines printed under the Markdown table.
    """

    name: str
    title: str
    columns: list[str]
    headers: list[str]
    rows: list[list[Any]] = field(default_factory=list)
    best: dict[int, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def column(self, name: str) -> list[Any]:
        """The cells of column ``name``."""
        i = self.columns.index(name)
        return [r[i] for r in self.rows]

    def select(self, names: Sequence[str], title: str) -> Table:
        """A table of the columns ``names`` (in that order) of this one, titled ``title``."""
        idx = [self.columns.index(n) for n in names]
        return Table(
            self.name,
            title,
            [self.columns[i] for i in idx],
            [self.headers[i] for i in idx],
            [[r[i] for i in idx] for r in self.rows],
            {j: self.best[i] for j, i in enumerate(idx) if i in self.best},
        )


def _direction(metric: str) -> str | None:
    """``"min"`` / ``"max"`` for the uncertainty metrics whose best value is the lowest / the
    highest, from the metric's name (``ause_mae/rgb``, ``tsdf3d_all/spearman``...)."""
    name = metric.split("/")[-1] if metric.startswith("tsdf3d") else metric.split("/")[0]
    if name.endswith("_p"):  # a p-value: the lowest is the strongest evidence
        return "min"
    if name.startswith(("ause", "nll", "miscalibration")):
        return "min"
    if name.startswith(("spearman", "aurg")):
        return "max"
    return None


def _column_name(key: str) -> str:
    """The CSV column of a key column: ``method`` for ``meta/uncertainty``, else the meta key
    without ``meta/`` (``m_ref``, ``depth_guidance``...)."""
    return "method" if key == METHOD else key.removeprefix("meta/")


def _key_columns(rows: Sequence[Mapping[str, Any]], base: Sequence[str]) -> list[str]:
    return [*base, *(k for k in EXTRA_KEYS if k not in base and _varying(rows, k))]


def _method_keys(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    guidance = (GUIDANCE,) if _varying(rows, GUIDANCE) else ()
    return _key_columns(rows, (METHOD, M_REF, *guidance))


def _build(
    name: str,
    title: str,
    rows: Sequence[Mapping[str, Any]],
    keys: Sequence[str],
    metrics: Sequence[str],
    headers: Sequence[str],
    pick: Callable[[list[Mapping[str, Any]]], list[Mapping[str, Any]]] = lambda m: m,
) -> tuple[Table, list[list[Mapping[str, Any]]]]:
    """A table of one row per value of ``keys``: the means of ``metrics`` over the runs that
    ``pick`` chooses from each group (all of them by default)."""
    table = Table(
        name,
        title,
        [_column_name(k) for k in keys] + list(metrics) + ["runs", "run"],
        [_HEADERS[k] for k in keys] + list(headers) + ["runs", "run"],
    )
    chosen = []
    for values, members in _group(rows, keys):
        runs = pick(members)
        table.rows.append(
            [
                *values,
                *(_mean(runs, m) for m in metrics),
                len(runs),
                ";".join(str(r.get(RUN, "")) for r in runs),
            ]
        )
        chosen.append(runs)
    table.best = {
        i: d for i, c in enumerate(table.columns) if c in metrics and (d := _direction(c))
    }
    if any(len(r) > 1 for r in chosen):
        table.notes.append("Rows with *runs* > 1 are the mean over repeated runs of one setting.")
    return table, chosen


def alignment_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """The visual, semantic and geometry alignment table: one row per (depth guidance,
    ``M_ref``) with :data:`ALIGNMENT_COLUMNS`, from the ``heteroscedastic`` run where several
    methods ran the setting, else from the first method in :data:`METHOD_ORDER`."""

    def first_method(members: list[Mapping[str, Any]]) -> list[Mapping[str, Any]]:
        return [r for r in members if r.get(METHOD) == members[0].get(METHOD)]  # method order

    keys = _key_columns(rows, (GUIDANCE, M_REF))
    columns = [*ALIGNMENT_COLUMNS, *(c for c in CLASSICAL_COLUMNS if any(c in r for r in rows))]
    table, chosen = _build(
        "alignment",
        "Visual, semantic and geometry alignment",
        rows,
        keys,
        columns,
        [_HEADERS[c] for c in columns],
        first_method,
    )
    at = len(keys)  # the method each row comes from, after the key columns
    table.columns.insert(at, "method")
    table.headers.insert(at, "from")
    table.best = {}
    for cells, runs in zip(table.rows, chosen):
        cells.insert(at, runs[0].get(METHOD))
    if any(len({str(r.get(METHOD)) for r in m}) > 1 for _, m in _group(rows, keys)):
        table.notes.insert(
            0,
            "These metrics hardly depend on the uncertainty method: where several methods ran "
            "a setting, the row is that of the `heteroscedastic` run, else of the first method "
            "in the order " + ", ".join(f"`{m}`" for m in METHOD_ORDER) + " (column *from*).",
        )
    return table


def uncertainty_table(rows: Sequence[Mapping[str, Any]]) -> Table:
    """The uncertainty table: one row per (method, ``M_ref``[, depth guidance where both values
    occur]) with every modality's :data:`UNCERTAINTY_METRICS` (``<metric>/<modality>`` columns)
    and the ``corr/*`` keys."""
    metrics = [f"{k}/{m}" for m in MODALITIES for k in UNCERTAINTY_METRICS]
    corr = sorted({k for r in rows for k in r if k.startswith("corr/")})
    headers = [f"{m.split('/')[1]} {_HEADERS[m.split('/')[0]]}" for m in metrics] + corr
    table, _ = _build(
        "uncertainty", "Uncertainty", rows, _method_keys(rows), metrics + corr, headers
    )
    return table


def _tsdf3d_order(key: str) -> tuple:
    prefix, _, metric = key.partition("/")
    sets = ("tsdf3d_observed", "tsdf3d_all")
    known = TSDF3D_METRICS.index(metric) if metric in TSDF3D_METRICS else len(TSDF3D_METRICS)
    return (sets.index(prefix) if prefix in sets else len(sets), prefix, known, metric)


def tsdf3d_table(rows: Sequence[Mapping[str, Any]]) -> Table | None:
    """The 3D TSDF uncertainty rows (every ``tsdf3d_*`` key, one row per method as in
    :func:`uncertainty_table`), or ``None`` if no run has one."""
    metrics = sorted({k for r in rows for k in r if k.startswith("tsdf3d")}, key=_tsdf3d_order)
    if not metrics:
        return None

    def header(m: str) -> str:
        prefix, _, metric = m.partition("/")
        return f"{prefix.removeprefix('tsdf3d_')} {_HEADERS.get(metric, metric)}"

    headers = [header(m) for m in metrics]
    table, _ = _build("tsdf3d", "3D TSDF uncertainty", rows, _method_keys(rows), metrics, headers)
    return table


# ----------------------------------------------------------------------------- formatting
def format_number(v: float) -> str:
    """``v`` for Markdown: 4 significant digits (``25.12``, ``0.8123``, ``0.0002123``), one
    decimal from 1000 on, ``inf`` / ``-inf`` / ``nan`` as such."""
    if not math.isfinite(v):
        return str(v)
    if v == 0:
        return "0"
    if abs(v) >= 1000:
        return f"{v:.1f}"
    return f"{v:.4g}"


def _md_cell(v: Any) -> str:
    if v is None:
        return DASH
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return format_number(v)
    return str(v).replace("|", "\\|")


def _csv_cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)  # floats: repr, full precision


def _best(values: Sequence[Any], direction: str) -> float | None:
    nums = [x for x in values if isinstance(x, float) and not math.isnan(x)]
    if len(set(nums)) < 2:  # nothing to compare: no bold
        return None
    return min(nums) if direction == "min" else max(nums)


def to_markdown(table: Table) -> str:
    """``table`` as a Markdown section: heading, table, notes. The best value of each column of
    ``table.best`` is bold (where the column holds different values); ``run`` is left out, and
    ``runs`` where every row is one run."""
    keep = [
        i
        for i, c in enumerate(table.columns)
        if c != "run" and (c != "runs" or any(r[i] != 1 for r in table.rows))
    ]
    best = {i: _best([r[i] for r in table.rows], d) for i, d in table.best.items()}
    lines = [f"## {table.title}", ""]
    lines.append("| " + " | ".join(table.headers[i] for i in keep) + " |")
    lines.append("|" + "|".join("---" for _ in keep) + "|")
    for r in table.rows:
        cells = []
        for i in keep:
            s = _md_cell(r[i])
            if best.get(i) is not None and r[i] == best[i]:
                s = f"**{s}**"
            cells.append(s)
        lines.append("| " + " | ".join(cells) + " |")
    if table.notes:
        lines += ["", *table.notes]
    return "\n".join(lines) + "\n"


def to_csv(table: Table) -> str:
    """``table`` as CSV text (missing cells empty, numbers at full precision)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.columns)
    for r in table.rows:
        w.writerow([_csv_cell(v) for v in r])
    return buf.getvalue()


def _uncertainty_markdown(table: Table) -> str:
    """The uncertainty table in Markdown: one table per modality that has values, then the
    modality correlations (``corr/*``)."""
    keys = [c for c in table.columns if "/" not in c and c not in ("runs", "run")]
    parts = []
    missing = []
    for m in MODALITIES:
        cols = [f"{k}/{m}" for k in UNCERTAINTY_METRICS]
        sub = table.select([*keys, *cols, "runs"], f"Uncertainty: {m}")
        if all(r[len(keys) + j] is None for r in sub.rows for j in range(len(cols))):
            missing.append(m)
            continue
        sub.headers[len(keys) : len(keys) + len(cols)] = [_HEADERS[k] for k in UNCERTAINTY_METRICS]
        parts.append(to_markdown(sub))
    if missing:
        parts.append(f"No uncertainty metrics for: {', '.join(missing)}.\n")
    corr = [c for c in table.columns if c.startswith("corr/")]
    if corr:
        parts.append(to_markdown(table.select([*keys, *corr, "runs"], "Modality correlation")))
    if table.notes:
        parts.append("\n".join(table.notes) + "\n")
    return "\n".join(parts)


# ----------------------------------------------------------------------------- plots
PlotFunction = Callable[..., Any]


def plot_function() -> PlotFunction | None:
    """``uniffield.eval.plots.plot_sparsification``, or ``None`` (with a logged reason) where
    that module, the function or its dependencies (matplotlib) are not available."""
    try:
        from uniffield.eval import plots
    except ImportError as e:
        log.warning("sparsification plots skipped: uniffield.eval.plots is not available (%s)", e)
        return None
    fn = getattr(plots, "plot_sparsification", None)
    if not callable(fn):
        log.warning("sparsification plots skipped: uniffield.eval.plots has no plot_sparsification")
        return None
    return fn


def _label(row: Mapping[str, Any], keys: Sequence[str]) -> str:
    parts = [str(row.get(METHOD, "?"))]
    for k in keys:
        v = row.get(k)
        if k == GUIDANCE:
            parts.append("depth guidance" if v else "no depth guidance")
        else:
            parts.append(f"{k.removeprefix('meta/')}={v}")
    return parts[0] + (f" ({', '.join(parts[1:])})" if parts[1:] else "")


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _is_curve(c: Any) -> bool:
    return isinstance(c, Mapping) and all(k in c for k in ("fractions", "oracle", "prediction"))


def write_plots(
    rows: Sequence[Mapping[str, Any]], out_dir: str | Path, sweep_dir: str | Path
) -> dict[str, Path]:
    """One sparsification figure per (modality, ``M_ref``) across the runs' ``curves.json``.

    Args:
        rows: rows of :func:`collect` (their ``meta/run`` locates ``curves.json``).
        out_dir: where the figures go (``sparsification_<modality>_mref<M>.png``; without the
            ``_mref<M>`` part where the runs have no ``meta/m_ref``).
        sweep_dir: the folder ``meta/run`` is relative to.

    Returns:
        ``file stem -> path`` of the figures written (empty where no run has ``curves.json`` or
        :func:`plot_function` finds no plotting function). A figure whose curves the plotting
        function refuses (``ValueError``, ``TypeError``) is skipped with a logged warning.

    Raises:
        InputError: a ``curves.json`` is not a JSON object (the message names the file).
    """
    root, out = Path(sweep_dir), Path(out_dir)
    found: list[tuple[Mapping[str, Any], Path]] = []
    for row in sort_rows(rows):
        path = root / str(row.get(RUN, ".")) / CURVES_FILE
        if path.is_file():
            found.append((row, path))
    if not found:
        return {}
    plot = plot_function()
    if plot is None:
        return {}
    label_keys = [k for k in (GUIDANCE, *EXTRA_KEYS) if _varying(rows, k)]
    figures: dict[tuple[str, Any], dict[str, Any]] = {}
    for row, path in found:
        data = _load_json(path)
        if not isinstance(data, dict):
            raise InputError(f"{path}: expected a JSON object of curves, got {type(data).__name__}")
        for modality, curve in data.items():
            if not _is_curve(curve):
                log.warning("%s: %r is not a curve (fractions, oracle, prediction)", path, modality)
                continue
            curves = figures.setdefault((str(modality), row.get(M_REF)), {})
            label = _label(row, label_keys)
            if label in curves:
                label = f"{label} [{row.get(RUN)}]"
            curves[label] = curve
    written: dict[str, Path] = {}
    for (modality, m_ref), curves in sorted(
        figures.items(), key=lambda kv: (kv[0][0], _value_rank(kv[0][1]))
    ):
        stem = f"sparsification_{_safe(modality)}" + ("" if m_ref is None else f"_mref{m_ref}")
        title = f"Sparsification: {modality}" + ("" if m_ref is None else f", M_ref = {m_ref}")

        def draw(tmp: Path, curves: dict[str, Any] = curves, title: str = title) -> None:
            plot(curves, tmp, title=title, metric="mae")

        try:
            written[stem] = atomic_write(out / f"{stem}.png", draw)
        except (ValueError, TypeError) as e:  # curves the plot refuses: the tables still stand
            log.warning("%s.png skipped: %s", stem, e)
    return written


# ----------------------------------------------------------------------------- the report
def markdown_report(
    rows: Sequence[Mapping[str, Any]], *, source: str | None = None, skipped: Sequence[str] = ()
) -> str:
    """The Markdown of :func:`write_report`'s ``tables.md``.

    Args:
        rows: rows of :func:`collect`.
        source: the sweep folder, named in the heading line.
        skipped: run directories left out (no ``metrics.json``), listed under the heading.
    """
    if not rows:
        raise InputError("no runs to report (no metrics.json)")
    head = f"{len(rows)} run{'s' if len(rows) != 1 else ''}"
    head += f" from `{source}`." if source else "."
    lines = ["# Evaluation report", "", head]
    if skipped:
        lines.append("Skipped (no metrics.json; interrupted?): " + ", ".join(skipped) + ".")
    parts = ["\n".join(lines) + "\n"]
    parts.append(to_markdown(alignment_table(rows)))
    parts.append(_uncertainty_markdown(uncertainty_table(rows)))
    t3 = tsdf3d_table(rows)
    if t3 is not None:
        parts.append(to_markdown(t3))
    return "\n".join(parts)


def write_report(
    rows: Sequence[Mapping[str, Any]],
    out_dir: str | Path,
    *,
    sweep_dir: str | Path | None = None,
    skipped: Sequence[str] = (),
) -> dict[str, Path]:
    """Write ``tables.md``, ``alignment.csv``, ``uncertainty.csv``, ``tsdf3d.csv`` (where any run
    has 3D metrics) and the sparsification figures (see the module docstring), atomically.

    Args:
        rows: rows of :func:`collect`.
        out_dir: the output folder (created if needed).
        sweep_dir: the folder the rows' ``meta/run`` are relative to, where the ``curves.json``
            files are; default ``out_dir``.
        skipped: run directories left out, noted in ``tables.md`` (see :func:`incomplete_runs`).

    Returns:
        ``file stem -> path`` of every file written (``tables``, ``alignment``, ...).

    Raises:
        InputError: ``rows`` is empty, or a ``curves.json`` is broken.
    """
    out = Path(out_dir)
    root = out if sweep_dir is None else Path(sweep_dir)
    md = markdown_report(rows, source=str(root), skipped=skipped)
    written = {"tables": atomic_write_text(out / "tables.md", md)}
    for table in (alignment_table(rows), uncertainty_table(rows), tsdf3d_table(rows)):
        if table is not None:
            written[table.name] = atomic_write_text(out / f"{table.name}.csv", to_csv(table))
    written.update(write_plots(rows, out, root))
    return written
