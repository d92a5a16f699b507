"""Loading trained models: ``torch.load(weights_only=True)`` only, with clear config errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uniffield.errors import InputError

#: Config sections that decide the shapes of the weights (a mismatch cannot load).
ARCHITECTURE_KEYS = ("encoder", "refiner", "head", "renderer", "model")


def _load_failure(e: BaseException) -> str:
    """Why ``torch.load(weights_only=True)`` refused a file, in one line, without torch's advice
    to load it with ``weights_only=False`` (which would execute the file's code)."""
    import re

    text = str(e)
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if found:
        return (
            f"it holds a Python object ({found.group(1)}) that only code execution could load; "
            "UniFField loads weights only: give a .ckpt written by `uniffield train`"
        )
    if isinstance(e, EOFError) or not text.strip():
        return f"{type(e).__name__}: the file is empty or truncated"
    first = next((ln.strip() for ln in text.splitlines() if ln.strip()), "")
    return f"not a torch checkpoint file ({type(e).__name__}: {first[:200]})"


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """The checkpoint's contents, loaded without executing code (``weights_only=True``)."""
    import torch

    p = Path(path).expanduser()
    if not p.is_file():
        raise InputError(f"model.checkpoint: {p} not found")
    try:
        ckpt = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # truncated files, pickles with code, other formats
        raise InputError(f"{p}: not a loadable UniFField checkpoint ({_load_failure(e)})") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "hyper_parameters" not in ckpt:
        raise InputError(
            f"{p}: not a UniFField training checkpoint (no state_dict/hyper_parameters)"
        )
    return ckpt


def load_module(path: str | Path, expect: dict[str, Any] | None = None) -> Any:
    """Rebuild the :class:`~uniffield.training.module.UniFFieldModule` of a checkpoint.

    Args:
        path: a ``.ckpt`` written by ``uniffield train``.
        expect: an optional config the caller intends to use; when its architecture sections
            (:data:`ARCHITECTURE_KEYS`) differ from the checkpoint's, the error lists every
            differing setting.

    Raises:
        InputError: unreadable file, differing settings, or weights that do not fit.
    """
    from uniffield.training.module import UniFFieldModule, checkpoint_config_diff

    ckpt = read_checkpoint(path)
    hp = ckpt["hyper_parameters"]
    config, feature_dim = hp["config"], int(hp.get("feature_dim", 0))
    if expect is not None:
        diff = checkpoint_config_diff(
            {k: config.get(k) for k in ARCHITECTURE_KEYS},
            {k: expect.get(k) for k in ARCHITECTURE_KEYS},
        )
        if diff:
            raise InputError(
                f"{path}: the checkpoint was trained with other settings; differing: "
                + "; ".join(diff)
            )
    module = UniFFieldModule(config, feature_dim)
    load_weights(module, ckpt["state_dict"], f"{path}: weights do not fit the model")
    return module.eval()


def init_weights(module: Any, path: str | Path) -> None:
    """Start ``module`` from the weights of the checkpoint at ``path`` (``init_from=``).

    Fine-tuning: unlike ``resume=``, the optimiser, step count and settings start afresh, so the
    checkpoint's config may differ in anything that leaves every weight's shape unchanged.

    Raises:
        InputError: unreadable file, or weights missing, extra or of another shape.
    """
    state = read_checkpoint(path)["state_dict"]
    load_weights(module, state, f"init_from={path}: weights do not fit this model")


def load_weights(module: Any, state: dict[str, Any], error: str) -> None:
    """Load ``state`` into ``module`` when every weight is there with its shape; otherwise raise
    ``InputError(error + " (missing [...], unexpected [...], other shapes [...])")``, the first
    five names of each."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(own[k].shape)}"
        for k in set(own) & set(state)
        if tuple(state[k].shape) != tuple(own[k].shape)
    )
    if missing or unexpected or shapes:
        raise InputError(
            f"{error} (missing {missing[:5]}, unexpected {unexpected[:5]}, "
            f"other shapes {shapes[:5]})"
        )
    module.load_state_dict(state, strict=True)


def slim_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Write the model part of a training checkpoint (weights, config; no optimiser or loop
    state) atomically to ``dst``: what ships, and what :func:`load_module` reads."""
    import torch

    from uniffield.io_utils import atomic_write

    ckpt = read_checkpoint(src)
    slim = {
        "state_dict": ckpt["state_dict"],
        "hyper_parameters": ckpt["hyper_parameters"],
        "global_step": int(ckpt.get("global_step", 0)),
        "format": "uniffield-model-1",
    }
    return atomic_write(dst, lambda t: torch.save(slim, t))
