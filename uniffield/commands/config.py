"""The command line's side of the configuration: checking overrides before a run, and ``--help``.

Hydra composes each subcommand's config; two things it does not do well for our users are done
here, with Hydra's own compose API and override parser:

- a mistyped key (``grid.voxl_size=0.04``) gets "did you mean grid.voxel_size?" instead of
  Hydra's hint to append it with ``+``, and an appended key (``+grid.voxl_size=0.04``) that
  nothing reads is refused the same way instead of silently ignored. A ``+key`` under a
  component's group (``+backend.foo=1``) is accepted when the component's factory takes it;
  under ``trainer`` when Lightning's ``Trainer`` takes it;
- ``uniffield <subcommand> --help`` lists every component that can be chosen, those of plugins
  included (Hydra's own help lists only the config folders it was started with).
"""

from __future__ import annotations

import difflib
import inspect
import re
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from uniffield.errors import ConfigError
from uniffield.registry import KINDS

#: Hydra options that take a value (``--cfg job``).
_WITH_VALUE = {"--cfg", "-c", "--package", "-p"}
#: Hydra options that name another config (their value follows as the next argument).
_CONFIG_OPTIONS = {"--config-path", "-cp", "--config-name", "-cn", "--config-dir", "-cd"}
#: Hydra options after which we leave everything to Hydra (another config, shell completion...).
_HANDS_OFF = _CONFIG_OPTIONS | {
    "--shell-completion",
    "-sc",
    "--experimental-rerun",
    "--info",
    "-i",
    "--hydra-help",
}


#: Options whose value follows as the next argument.
_OPTION_VALUES = _WITH_VALUE | _CONFIG_OPTIONS | {"--experimental-rerun"}
#: ``--info``'s optional value.
_INFO_CHOICES = {"all", "config", "defaults", "defaults-tree", "plugins", "searchpath"}


#: the bare argument a subcommand takes before its overrides, in its usage line
POSITIONAL = {"query": '"<query text>" '}


def _scan(args: Sequence[str]) -> tuple[list[int], bool]:
    """The positions of the ``key=value`` overrides in a command line (options' values skipped),
    and whether an option hands the command line to Hydra alone (another config, ``--info``,
    shell completion, whose ``install=bash`` is not an override)."""
    found: list[int] = []
    hands_off = False
    i = 0
    while i < len(args):
        a = args[i]
        name = a.split("=", 1)[0]
        hands_off |= name in _HANDS_OFF
        if name in ("--shell-completion", "-sc"):
            break
        if name in _OPTION_VALUES and "=" not in a:
            i += 2
            continue
        if name in ("--info", "-i") and "=" not in a:
            i += 2 if i + 1 < len(args) and args[i + 1] in _INFO_CHOICES else 1
            continue
        if not a.startswith("-"):
            found.append(i)
        i += 1
    return found, hands_off


def plain_overrides(args: Sequence[str]) -> list[str] | None:
    """The ``key=value`` overrides of a command line, or ``None`` when an option hands the
    command line to Hydra alone (another config, ``--info``, shell completion)."""
    found, hands_off = _scan(args)
    return None if hands_off else [args[i] for i in found]


def with_extra_overrides(args: Sequence[str], extra: Sequence[str]) -> list[str]:
    """``args`` with ``extra`` overrides placed right before the user's first override (Hydra's
    parser takes the overrides as one run of positional arguments, so an option must not split
    them), or at the end when there is none."""
    found, _ = _scan(args)
    at = found[0] if found else len(args)
    return [*args[:at], *extra, *args[at:]]


def _searchpath_override(searchpath: Sequence[str]) -> list[str]:
    return ["hydra.searchpath=[" + ",".join(searchpath) + "]"] if searchpath else []


def compose(name: str, overrides: Sequence[str], searchpath: Sequence[str] = ()) -> Any:
    """The config ``uniffield <name> overrides...`` runs with (``hydra`` node included)."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module

    with initialize_config_module("uniffield.conf", version_base="1.3"):
        return hydra_compose(
            config_name=name,
            overrides=[*overrides, *_searchpath_override(searchpath)],
            return_hydra_config=True,
        )


def _first_values(overrides: Sequence[str]) -> list[Any] | None:
    """Parsed overrides, sweeps (``a=1,2``) reduced to their first value; ``hydra`` keys dropped.
    ``None`` when Hydra cannot parse them (it reports that itself)."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    try:
        parsed = OverridesParser.create().parse_overrides(list(overrides))
    except Exception:
        return None
    out = []
    for o in parsed:
        if o.key_or_group == "hydra" or o.key_or_group.startswith(("hydra.", "hydra/")):
            continue
        line = o.input_line
        if o.is_sweep_override():
            try:
                first = next(iter(o.sweep_string_iterator()))
            except Exception:  # glob() and other sweeps we cannot expand here
                return None
            line = f"{o.get_key_element()}={first}"
        out.append((o, line))
    return out


def _closest(word: str, choices: Sequence[str]) -> str | None:
    found = difflib.get_close_matches(word, list(choices), n=1, cutoff=0.6)
    return found[0] if found else None


def _unknown_key(key: str, parent_keys: Sequence[str], note: str = "") -> ConfigError:
    parent, _, leaf = key.rpartition(".")
    guess = _closest(leaf, parent_keys)
    where = f" in {parent}" if parent else ""
    if guess is not None:
        full = f"{parent}.{guess}" if parent else guess
        return ConfigError(f"{key}: no such key{where}; did you mean {full}?")
    keys = ", ".join(sorted(k for k in parent_keys if k != "name"))
    return ConfigError(f"{key}: no such key{where} (it has: {keys}){note}")


def _factory_keys(kind: str, cfg: Any) -> tuple[set[str], bool]:
    """The keys the selected component's factory takes, and whether it takes any (``**kw``)."""
    from uniffield import plugins

    try:
        spec = plugins.registries()[kind].get(str(cfg.get("name")))
        params = inspect.signature(spec.factory).parameters.values()
    except Exception:
        return set(), True
    named = {
        p.name
        for p in params
        if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    }
    return named, any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params)


#: ``lightning.Trainer`` arguments ``uniffield train`` sets itself (``+trainer.<them>`` clashes).
_TRAINER_OWN = {"callbacks", "logger", "default_root_dir", "enable_progress_bar"}
#: Config mappings whose keys are free-form (passed on as they are): anything may be added there.
OPEN_MAPPINGS = ("options", "data.scene_overrides")


def _trainer_keys() -> set[str]:
    import lightning as L

    return set(inspect.signature(L.Trainer.__init__).parameters) - {"self"} - _TRAINER_OWN


def _top_keys(cfg: Any) -> list[str]:
    return [str(k) for k in cfg if k != "hydra"]


def _appendable(key: str, node: Any) -> bool | None:
    """Whether a key absent from its parent's config is read anyway: ``True`` (the component's
    factory or ``lightning.Trainer`` takes it, or its parent is free-form), ``False`` (nothing
    reads it), ``None`` (a factory taking any keyword: it names what it refuses)."""
    parent, _, leaf = key.rpartition(".")
    group = key.split(".")[0]
    if any(parent == m or parent.startswith(m + ".") for m in OPEN_MAPPINGS):
        return True
    if parent == group and group in KINDS:
        named, takes_any = _factory_keys(group, node)
        if leaf in named:
            return True
        return None if takes_any else False
    if parent == "trainer" == group:
        return leaf in _trainer_keys()
    return False


def _keys_of(node: Any, base: Any) -> list[str]:
    """The keys of a config node (the root's without ``hydra``)."""
    return _top_keys(base) if node is base else [str(k) for k in node]


def _missing_part(key: str, base: Any) -> tuple[str, Any]:
    """The first part of ``key`` that ``base`` lacks (``model.foo`` of ``model.foo.bar``) and the
    node it is missing from."""
    from omegaconf import DictConfig, OmegaConf

    parts = key.split(".")
    node = base
    for i, part in enumerate(parts[:-1]):
        child = node.get(part) if isinstance(node, DictConfig) else None
        if child is None:
            return ".".join(parts[: i + 1]), node
        node = child
    return key, OmegaConf.select(base, ".".join(parts[:-1])) if len(parts) > 1 else base


def _check_added(key: str, base: Any) -> None:
    """An appended ``+key``: refused unless something reads it (see the module docstring)."""
    from omegaconf import DictConfig

    parent, _, leaf = key.rpartition(".")
    missing, node = _missing_part(key, base)
    if missing != key:  # an intermediate mapping does not exist
        if _appendable(key, None) is True:
            return
        raise _unknown_key(missing, _keys_of(node, base))
    if not isinstance(node, DictConfig) or leaf in node:
        return  # not ours to judge (Hydra reports an existing key itself)
    ok = _appendable(key, node)
    if ok is True:
        return
    if parent == "trainer":
        if leaf in _TRAINER_OWN:
            raise ConfigError(
                f"{key}: uniffield train sets it itself (checkpoints, logs, progress)"
            )
        raise _unknown_key(key, sorted(_trainer_keys()), "; see lightning.Trainer's arguments")
    group = key.split(".")[0]
    named = _factory_keys(group, node)[0] if group in KINDS else set()
    accepted = sorted(set(_keys_of(node, base)) | named)
    if ok is None and _closest(leaf, accepted) is None:
        return  # a factory taking any keyword, and no near miss: it names what it refuses
    raise _unknown_key(key, accepted)


def check_overrides(name: str, args: Sequence[str], searchpath: Sequence[str] = ()) -> None:
    """Refuse mistyped or unread keys of a command line before Hydra runs it.

    Raises:
        ConfigError: naming the key and the closest valid one.
    """
    from hydra.errors import ConfigCompositionException
    from omegaconf import OmegaConf

    overrides = plain_overrides(args)
    if not overrides:
        return
    parsed = _first_values(overrides)
    if parsed is None:
        return
    lines = [line for _, line in parsed]
    sweeps = [o for o, _ in parsed if o.is_sweep_override()]
    if sweeps:  # a sweep over a group choice: jobs compose differently; Hydra checks each one
        defaults = compose(name, [], searchpath)
        groups = set(OmegaConf.select(defaults, "hydra.runtime.choices") or {})
        if any(o.key_or_group in groups or "/" in o.key_or_group for o in sweeps):
            return
    try:
        cfg = compose(name, lines, searchpath)
    except ConfigCompositionException as e:
        found = re.search(r"Could not override '([^']+)'", str(e))
        if found is None:
            return  # Hydra's own message (unknown group option, bad value...) says it well
        key = found.group(1)
        rest = [line for o, line in parsed if o.key_or_group != key]
        try:
            base = compose(name, rest, searchpath)
        except ConfigCompositionException:
            return
        missing, node = _missing_part(key, base)
        if missing != key:
            raise _unknown_key(missing, _keys_of(node, base)) from None
        if _appendable(key, node):
            raise ConfigError(
                f"{key}: not in the config, but {key.split('.')[0]} takes it: append it with "
                f"+{key}=..."
            ) from None
        raise _unknown_key(key, _keys_of(node, base)) from None
    choices = OmegaConf.select(cfg, "hydra.runtime.choices") or {}
    added = [
        o
        for o, _ in parsed
        if o.is_add() and not o.is_force_add() and o.key_or_group not in choices
    ]
    if not added:
        return
    keep = [line for o, line in parsed if o not in added]
    try:
        base = compose(name, keep, searchpath)
    except ConfigCompositionException:
        return
    for o in added:
        _check_added(o.key_or_group, base)


# ----------------------------------------------------------------------------- help
def _group_options(group: str, searchpath: Sequence[str]) -> Iterator[str]:
    """The config files of ``group`` in our configs and the plugins' search path."""
    import importlib.resources

    roots: list[Any] = [importlib.resources.files("uniffield.conf")]
    for entry in searchpath:
        try:
            if entry.startswith("pkg://"):
                roots.append(importlib.resources.files(entry[len("pkg://") :].replace("/", ".")))
            elif entry.startswith("file://"):
                roots.append(Path(entry[len("file://") :]))
        except (ModuleNotFoundError, TypeError):
            continue
    for root in roots:
        d = root / group
        if d.is_dir():
            for f in d.iterdir():
                if f.name.endswith(".yaml"):
                    yield f.name[: -len(".yaml")]


def help_text(name: str, description: str, args: Sequence[str], report: Any) -> str:
    """``uniffield <name> --help``: the groups and every choosable component, then the config."""
    from omegaconf import OmegaConf

    overrides = [a for a in (plain_overrides(args) or []) if not a.startswith("hydra")]
    try:
        cfg = compose(name, overrides, report.searchpath)
    except Exception:  # overrides that do not compose: the help of the defaults
        cfg = compose(name, [], report.searchpath)
    choices = OmegaConf.to_container(cfg.hydra.runtime.choices) or {}
    regs = report.registries
    lines = [
        f"uniffield {name}: {description}",
        "",
        f"usage: uniffield {name} {POSITIONAL.get(name, '')}"
        "[group=option ...] [key=value ...] [-m key=a,b] [--cfg job]",
        "",
        "== Configuration groups ==",
        "Choose a component with group=option (its keys follow as group.key=value);",
        "components of installed plugins are included, with their distribution.",
        "",
    ]
    for group in sorted(g for g in choices if not g.startswith("hydra")):
        options = sorted(set(_group_options(group, report.searchpath)))
        if group in KINDS:
            labelled = []
            for opt in options:
                src = regs[group].get(opt).source if opt in regs[group] else None
                labelled.append(opt if src in (None, "uniffield") else f"{opt} ({src})")
            options = labelled
        chosen = choices.get(group)
        lines.append(f"{group}: {', '.join(options)}" + (f"   [now: {chosen}]" if chosen else ""))
    job = OmegaConf.masked_copy(cfg, [k for k in cfg if k != "hydra"])
    lines += [
        "",
        "== Config ==",
        "Override any key (foo.bar=value); `--cfg job` prints it resolved for a command line.",
        "",
        OmegaConf.to_yaml(job),
        "Hydra's own options: uniffield " + name + " --hydra-help",
    ]
    return "\n".join(lines)
