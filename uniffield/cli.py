"""The ``uniffield`` command: ``uniffield <subcommand> [hydra overrides]``.

``uniffield --help`` answers without importing torch, open3d or Hydra. Each Hydra subcommand
composes its primary config ``conf/<subcommand>.yaml`` and accepts the usual Hydra options
(``--cfg job``, ``-m`` for sweeps, ``--help``).
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

SUBCOMMANDS: dict[str, str] = {
    "demo": "the whole pipeline on an unseen synthetic test scene (the main job)",
    "eval": "the paper's evaluation: image, feature, geometry and uncertainty metrics of a "
    "checkpoint and an uncertainty method on unseen synthetic test scenes (tables, plots)",
    "export": "write a scene (default: synthetic) in a real-data layout (scannet, tum, ...)",
    "fuse": "fuse a scene's RGB-D frames into a volume (or, with model.checkpoint, a learned "
    "field), extract and score the mesh",
    "mesh": "the mesh of a saved learned field, coloured by rgb or an uncertainty",
    "plugins": "list registered components by kind, their distributions, and plugin errors",
    "query": "where is it? a language query of a saved field: relevancy at its surface, the top "
    "3D clusters, 2D relevancy maps",
    "render": "render a saved learned field (rgb, depth, feature, uncertainties) at cameras",
    "report": "tables (Markdown, CSV) and sparsification plots of an evaluation sweep's runs",
    "train": "train the learned field (Lightning); experiment=synthetic_small on a CPU",
}

USAGE = """\
usage: uniffield <subcommand> [key=value ...] [hydra options]

UniFField: generalizable, uncertainty-aware neural feature fields from posed RGB-D frames.

subcommands:
{commands}

examples:
  uniffield demo
  uniffield fuse dataset=synthetic dataset.split=test dataset.scene=0 out=runs/fuse-synthetic
  uniffield fuse dataset=sevenscenes dataset.root=../shared/data/7scenes-redkitchen
  uniffield fuse model.checkpoint=shipped dataset.width=160 dataset.height=120 out=runs/field
  uniffield render field=runs/field/field.uff camera=runs/field/cameras.json:0
  uniffield mesh field=runs/field/field.uff color=u_tsdf
  uniffield query "bottle on the shelf" field=runs/field/field.uff
  uniffield export layout=tum dataset.scene=3 out=runs/export-tum
  uniffield fuse --cfg job          # print the composed config
  uniffield fuse -m grid.voxel_size=0.04,0.08   # a sweep
  uniffield eval model.checkpoint=shipped eval.scenes=10 uncertainty=mc_dropout out=runs/eval-mc
  uniffield eval -m uncertainty=heteroscedastic,random eval.m_ref=10,25 out=runs/my-sweep
  uniffield report runs/my-sweep   # tables and plots of a sweep's metrics.json files

Configuration groups: dataset, backend, encoder, teacher, text_encoder, refiner, head,
uncertainty, renderer, policy, experiment, trainer, debug (see docs/configuration.md).
"""


def _usage() -> str:
    width = max(len(k) for k in SUBCOMMANDS)
    lines = "\n".join(f"  {k.ljust(width)}  {v}" for k, v in SUBCOMMANDS.items())
    return USAGE.format(commands=lines)


def _plugins_command(args: list[str]) -> int:
    from uniffield import plugins
    from uniffield.registry import KIND_DESCRIPTIONS

    if args and args[0] in ("-h", "--help"):
        print("usage: uniffield plugins\n\nLists every registered component by kind.")
        return 0
    if args:
        print(f"uniffield plugins: unexpected arguments {args}", file=sys.stderr)
        return 2
    rep = plugins.report()
    from rich.console import Console
    from rich.table import Table

    console = Console(width=max(100, Console().width))
    status = "on" if rep.autoload else f"off ({plugins.DISABLE_ENV} is set)"
    console.print(f"[bold]UniFField components[/bold] (plugin auto-loading {status})")
    table = Table(show_lines=False)
    for col in ("kind", "name", "distribution", "description"):
        table.add_column(col)
    for reg in rep.registries:
        for i, spec in enumerate(reg.specs()):
            table.add_row(reg.kind if i == 0 else "", spec.name, spec.source, spec.description)
        if not len(reg):
            table.add_row(reg.kind, "-", "-", KIND_DESCRIPTIONS[reg.kind])
    console.print(table)
    console.print("[bold]Plugins[/bold]")
    for p in rep.plugins:
        state = "[red]FAILED[/red]" if p.error else "[green]ok[/green]"
        console.print(
            f"  {p.name} ({p.distribution} {p.version}, {p.module}, API {p.api_version}): {state}"
        )
        if p.error:
            console.print(f"    error: {p.error}", markup=False, highlight=False)
    return 0


REPORT_DESCRIPTION = """\
Collects every metrics.json under SWEEP_DIR (the run directories of a sweep, e.g. of
`uniffield eval -m ...`), writes tables.md, alignment.csv, uncertainty.csv, tsdf3d.csv and
sparsification_<modality>_mref<M>.png (where curves.json files exist) to --out, and prints the
Markdown tables and the paths written. Run directories without metrics.json (interrupted runs)
are skipped and listed. See docs/evaluation.md."""


def _report_command(args: list[str]) -> int:
    import argparse
    from pathlib import Path

    parser = argparse.ArgumentParser(
        prog="uniffield report",
        description=REPORT_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("sweep_dir", type=Path, help="the sweep (or run) folder")
    parser.add_argument(
        "--out", type=Path, default=None, help="output folder (default: SWEEP_DIR itself)"
    )
    try:
        ns = parser.parse_args(args)
    except SystemExit as e:  # --help, or a usage error (argparse printed it)
        return e.code if isinstance(e.code, int) else 2
    from uniffield.errors import UniFFieldError
    from uniffield.eval import report

    sweep: Path = ns.sweep_dir
    if not sweep.is_dir():
        _error("report", UniFFieldError(f"{sweep} is not a folder"))
        return 2
    try:
        rows = report.collect(sweep)
        if not rows:
            _error("report", UniFFieldError(f"no metrics.json under {sweep}"))
            return 2
        skipped = report.incomplete_runs(sweep)
        paths = report.write_report(rows, ns.out or sweep, sweep_dir=sweep, skipped=skipped)
    except UniFFieldError as e:
        _error("report", e)
        return 2
    if skipped:
        print(
            f"uniffield report: skipped {len(skipped)} run(s) without metrics.json: "
            + ", ".join(skipped),
            file=sys.stderr,
        )
    print(paths["tables"].read_text())
    for path in paths.values():
        print(f"wrote {path}")
    return 0


def _hydra_command(name: str, args: list[str]) -> int:
    """Run subcommand ``name`` under Hydra with ``args`` as its command line."""
    import hydra
    from omegaconf import DictConfig

    from uniffield import plugins
    from uniffield.commands import config
    from uniffield.errors import UniFFieldError

    rep = plugins.report()
    if "--help" in args or "-h" in args:
        print(config.help_text(name, SUBCOMMANDS[name], args, rep))
        return 0
    try:
        config.check_overrides(name, args, rep.searchpath)
    except UniFFieldError as e:
        _error(name, e)
        return 2
    extra = []
    if rep.searchpath and not any(a.startswith("hydra.searchpath") for a in args):
        extra.append("hydra.searchpath=[" + ",".join(rep.searchpath) + "]")
    result: dict[str, Any] = {}

    def task(cfg: DictConfig) -> None:
        import importlib
        import logging

        fn: Callable[[DictConfig], Any] = importlib.import_module(f"uniffield.commands.{name}").run
        logging.captureWarnings(True)  # warnings (skipped frames...) into the run's log too
        try:
            from uniffield.threads import configure_threads, tune_allocator

            tune_allocator()
            configure_threads(cfg.get("threads"))  # fuse, eval, render, ...: auto
            result["value"] = fn(cfg)
        except UniFFieldError as e:
            _error(name, e)
            logging.getLogger("uniffield.file").error("uniffield %s: error: %s", name, e)
            result["error"] = e
            _remove_if_empty()
            if _in_multirun():  # a launcher's job (maybe another process): Hydra reports it
                raise
        finally:
            logging.captureWarnings(False)

    argv = sys.argv
    sys.argv = [f"uniffield-{name}", *config.with_extra_overrides(args, extra)]
    try:
        hydra.main(version_base="1.3", config_path="conf", config_name=name)(task)()
    except SystemExit as e:  # Hydra exits on --help, --cfg and config errors
        if e.code not in (0, None):
            _explain_missing_config(rep)
        return int(e.code or 0) if not isinstance(e.code, str) else 1
    finally:
        sys.argv = argv
    return 1 if "error" in result else 0


def _in_multirun() -> bool:
    """Whether the running Hydra job is one of a sweep (``-m``)."""
    try:
        from hydra.core.hydra_config import HydraConfig
        from hydra.types import RunMode

        return HydraConfig.get().mode == RunMode.MULTIRUN
    except Exception:
        return False


def _error(name: str, e: BaseException) -> None:
    """``uniffield <name>: error: <message>`` on stderr, without repeating the prefix when the
    message starts with it."""
    msg = str(e)
    for prefix in (f"uniffield {name}: error: ", f"uniffield {name}: "):
        if msg.startswith(prefix):
            msg = msg[len(prefix) :]
            break
    print(f"uniffield {name}: error: {msg}", file=sys.stderr)


def _remove_if_empty() -> None:
    """Remove what a failed run wrote when it wrote no output: Hydra's ``.hydra/config.yaml``,
    ``hydra.yaml``, ``overrides.yaml`` and the run's ``<job>.log``, then the folders if that
    left them empty. Nothing else is touched (a folder holding anything else stays as it is)."""
    import logging
    from pathlib import Path

    from hydra.core.hydra_config import HydraConfig

    try:
        hc = HydraConfig.get()
    except ValueError:
        return
    out, job_name = Path(hc.runtime.output_dir), str(hc.job.name)
    meta = out / ".hydra"
    ours = {meta, out / f"{job_name}.log"}
    bookkeeping = {meta / n for n in ("config.yaml", "hydra.yaml", "overrides.yaml")}
    if not out.is_dir() or any(p not in ours for p in out.iterdir()):
        return
    if meta.exists() and (not meta.is_dir() or any(p not in bookkeeping for p in meta.iterdir())):
        return
    names = ("", "uniffield.out", "uniffield.file", "py.warnings")
    for lg in map(logging.getLogger, names):
        for h in list(lg.handlers):
            if isinstance(h, logging.FileHandler) and Path(h.baseFilename).parent == out:
                lg.removeHandler(h)
                h.close()
    for p in [*bookkeeping, out / f"{job_name}.log"]:
        if p.is_file():
            p.unlink()
    for d in (meta, out):
        try:
            d.rmdir()
        except OSError:
            return


def _explain_missing_config(rep: Any) -> None:
    if rep.failures:
        print(
            "note: these plugins failed to load and may provide the missing option: "
            + "; ".join(f"{k}: {v}" for k, v in sorted(rep.failures.items())),
            file=sys.stderr,
        )


def hydra_quote(text: str) -> str:
    """``text`` as a quoted Hydra override value (any characters)."""
    return "'" + text.replace("\\", "\\\\").replace("'", "\\'") + "'"


def query_arguments(args: list[str]) -> list[str]:
    """``uniffield query "a red mug" key=value ...``: the first argument that is neither an
    override nor an option is the query (``text=...``)."""
    from uniffield.commands.config import _INFO_CHOICES, _OPTION_VALUES

    skip = False
    for i, a in enumerate(args):
        if skip:
            skip = False
            continue
        if a in _OPTION_VALUES or (
            a in ("--info", "-i") and args[i + 1 : i + 2] and args[i + 1] in _INFO_CHOICES
        ):
            skip = True
            continue
        if "=" not in a and not a.startswith("-"):
            return [*args[:i], "text=" + hydra_quote(a), *args[i + 1 :]]
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``uniffield`` console script."""
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if args[0] in ("-V", "--version"):
        from uniffield import __version__

        print(f"uniffield {__version__}")
        return 0
    sub, rest = args[0], args[1:]
    if sub not in SUBCOMMANDS:
        print(f"uniffield: unknown subcommand {sub!r}\n", file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    try:
        if sub == "plugins":
            return _plugins_command(rest)
        if sub == "report":
            return _report_command(rest)
        if sub == "query":
            rest = query_arguments(rest)
        return _hydra_command(sub, rest)
    except BrokenPipeError:  # the output went to `head` or similar, which stopped reading
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
