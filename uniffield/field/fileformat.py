"""The field file format: versioned, checksummed files, no pickle, nothing executed on load.

Two layers: the container (:func:`save_field_file`, :func:`load_field_file`: named tensors and a
JSON metadata dict, any content) and the layout of a :class:`~uniffield.field.FeatureField` in it
(:data:`FIELD_FORMAT`, :func:`field_state`, :func:`field_metadata`, :func:`read_field`,
:func:`field_arguments`, :func:`field_volumes`; what :meth:`FeatureField.save` and
:meth:`FeatureField.load` use). ``uniffield.field_io`` is this module under its former name.

The container
-------------
A field file holds named tensors and a JSON metadata dict (the grid, the model config, its
:func:`config_hash`...). Its suffix is ``.uff`` (:data:`FIELD_SUFFIX`, "UniFField field"); the
suffix is a convention, not checked. Every field file is a valid `safetensors
<https://github.com/huggingface/safetensors>`_ file, so any safetensors reader opens it too::

    bytes [0, 8)         N, the header length: unsigned 64-bit little-endian integer
    bytes [8, 8 + N)     the header: UTF-8 JSON, padded with spaces to a multiple of 8 bytes
    bytes [8 + N, end)   the tensors' raw little-endian bytes, back to back, no gaps

The header is ``{"__metadata__": {...}, "<name>": {"dtype": "F32", "shape": [2, 3],
"data_offsets": [begin, end]}, ...}`` (offsets relative to byte ``8 + N``; tensors are laid out
by decreasing item size, then by name, so each one is aligned to its item size). Its
``__metadata__`` holds four strings:

- ``format``: ``"uniffield-field"`` (:data:`FORMAT_NAME`);
- ``format_version``: ``"2"`` (:data:`FORMAT_VERSION`); newer versions are refused on load,
  older ones load (version 2 stores the field's running statistics voxel-major,
  ``(X, Y, Z, C)``, metadata ``statistics_layout``; version 1 files are channel-major and are
  transposed on load, :func:`upgrade_statistics`);
- ``metadata``: the user metadata as canonical JSON (sorted keys, no spaces, ASCII);
- ``checksum``: ``"sha256:<64 hex digits>"`` of the 8-byte little-endian length of a manifest,
  the manifest (canonical JSON ``{"format", "format_version", "metadata", "tensors": [[name,
  dtype, shape], ...]}`` with the tensors sorted by name), then every tensor's bytes in name
  order. It covers names, dtypes, shapes, bytes and metadata; the offsets are checked apart.

:func:`save_field_file` writes through :func:`uniffield.io_utils.atomic_write`: a save killed
half-way leaves the previous file intact. :func:`load_field_file` checks the header, the layout
and the checksum before it returns anything, and raises :class:`~uniffield.errors.InputError`
naming the file and the fault otherwise. Large tensors are neither copied on save (their
buffers are hashed and written as they are) nor held twice on load (each tensor's bytes are read
straight into its final buffer, and hashed there), so loading needs about 1x the file's size.

Example::

    from uniffield.field.fileformat import config_hash, load_field_file, save_field_file
    save_field_file("runs/x/field.uff", {"features": feats, "sdf": sdf},
                    {"grid": {"origin": [0, 0, 0], "voxel": 0.02}, "config_hash": config_hash(cfg)})
    tensors, metadata = load_field_file("runs/x/field.uff")

The field in the container
--------------------------
The metadata of a field file holds ``format`` (:data:`FIELD_FORMAT`), the model's training
``config`` and its :func:`config_hash`, ``feature_dim``, the ``grid`` (:meth:`VoxelGrid.to_dict`),
the field's settings (``mode``, ``chunk``, ``dtype``, ``refined_dtype``, ``block_size``,
``average_batch``), ``frames_integrated`` and ``has_refined``. The tensors are the model's weights
as ``model.<state_dict key>`` and the field's volumes as ``field.<name>`` (``mean``, ``m2``,
``count``, ``tsdf``, ``weight``, ``color``, ``avg_weight``, and ``refined`` when ``has_refined``),
never the change mask or the decoded-TSDF cache.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import struct
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import torch

from uniffield.errors import ConfigError, InputError
from uniffield.io_utils import atomic_write
from uniffield.types import VoxelGrid

FORMAT_NAME = "uniffield-field"
FORMAT_VERSION = 2
FIELD_SUFFIX = ".uff"

#: safetensors dtype codes of the dtypes a field file holds.
_DTYPES: dict[str, torch.dtype] = {
    "F64": torch.float64,
    "F32": torch.float32,
    "F16": torch.float16,
    "BF16": torch.bfloat16,
    "I64": torch.int64,
    "I32": torch.int32,
    "I16": torch.int16,
    "I8": torch.int8,
    "U8": torch.uint8,
    "BOOL": torch.bool,
}
for _code, _name in [
    ("U64", "uint64"),
    ("U32", "uint32"),
    ("U16", "uint16"),
    ("F8_E4M3", "float8_e4m3fn"),
    ("F8_E5M2", "float8_e5m2"),
]:
    if hasattr(torch, _name):
        _DTYPES[_code] = getattr(torch, _name)
_CODES: dict[torch.dtype, str] = {v: k for k, v in _DTYPES.items()}

_META_KEY = "__metadata__"
_HEADER_KEYS = frozenset({"format", "format_version", "metadata", "checksum"})
_ENTRY_KEYS = frozenset({"dtype", "shape", "data_offsets"})
_MAX_HEADER = 100 * 1024 * 1024  # the limit safetensors itself enforces
_CHUNK = 16 * 1024 * 1024  # bytes per read/write call
_NOT_LOADED = "the file was not loaded"

#: Format tag of the files :meth:`FeatureField.save` writes (the ``format`` of their metadata).
FIELD_FORMAT = "uniffield-field-1"


def _canonical_json(obj: Any) -> str:
    return json.dumps(
        obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )


def config_hash(config: Mapping[str, Any]) -> str:
    """A short, stable hash of a configuration: equal configs give equal hashes on any machine.

    The config is serialised as canonical JSON (keys sorted at every level, no spaces, ASCII) and
    hashed with sha256. Key order does not matter; value types do (``1`` and ``1.0`` differ, a
    tuple hashes like a list). An OmegaConf ``DictConfig`` is resolved to a dict first.

    Args:
        config: a JSON-serialisable dict (str keys; values None, bool, int, finite float, str,
            lists and dicts of those), or an OmegaConf ``DictConfig``.

    Returns:
        The first 16 hex digits of the sha256 of the canonical JSON.

    Raises:
        ConfigError: ``config`` is not a dict or holds a value JSON cannot represent.
    """
    if not isinstance(config, dict):
        from omegaconf import DictConfig, OmegaConf

        if isinstance(config, DictConfig):
            config = OmegaConf.to_container(config, resolve=True)  # type: ignore[assignment]
    if not isinstance(config, dict):
        raise ConfigError(f"config_hash: expected a dict, got {type(config).__name__}")
    try:
        text = _canonical_json(config)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"config_hash: the config is not JSON-serialisable: {e}") from None
    return hashlib.sha256(text.encode("ascii")).hexdigest()[:16]


def _byte_view(t: torch.Tensor) -> memoryview:
    """The bytes of a contiguous CPU tensor, as a flat memoryview (no copy)."""
    flat = t.reshape(-1)
    if flat.dtype != torch.uint8:
        flat = flat.view(torch.uint8)
    return flat.numpy().data


def _hasher(
    meta_json: str, entries: list[tuple[str, str, list[int]]], version: int = FORMAT_VERSION
) -> Any:
    """A sha256 fed with the manifest (of a file of format ``version``); the caller feeds the
    tensors' bytes in name order."""
    manifest = _canonical_json(
        {
            "format": FORMAT_NAME,
            "format_version": int(version),
            "metadata": meta_json,
            "tensors": [list(e) for e in sorted(entries)],
        }
    ).encode("ascii")
    h = hashlib.sha256(struct.pack("<Q", len(manifest)))
    h.update(manifest)
    return h


def _write_chunk(f: IO[bytes], chunk: memoryview) -> None:
    f.write(chunk)


def save_field_file(path: str | Path, tensors: Mapping[str, torch.Tensor], metadata: dict) -> Path:
    """Write tensors and metadata to a field file, atomically (see the module docstring).

    Tensors on another device are copied to the CPU and non-contiguous ones made contiguous
    (copies); contiguous CPU tensors are hashed and written from their own memory.

    Args:
        path: the file to write (conventionally ``*.uff``); its folder is created if needed. An
            existing file is replaced only once the new one is completely written and synced.
        tensors: name -> tensor of any shape (0-d and empty included) and a dtype among float64,
            float32, float16, bfloat16, int64, int32, int16, int8, uint8, bool (and uint16/32/64,
            float8_e4m3fn, float8_e5m2 where torch has them). Names are non-empty strings other
            than ``"__metadata__"``. May be empty.
        metadata: a JSON-serialisable dict (grid, model config, config hash, ...). It comes back
            from :func:`load_field_file` as JSON gives it back (tuples as lists).

    Returns:
        ``path`` as a :class:`~pathlib.Path`.

    Raises:
        InputError: ``path`` is a folder; a name, tensor or dtype is not accepted; or
            ``metadata`` is not a JSON-serialisable dict (NaN and infinity are not).
        OSError: the file could not be written (the previous file, if any, is left as it was).
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(
            f"{p}: is a folder; give a file path such as {p / ('field' + FIELD_SUFFIX)}"
        )
    if not isinstance(tensors, Mapping):
        raise InputError(
            f"{p}: tensors must be a dict of name -> tensor, got {type(tensors).__name__}"
        )
    if not isinstance(metadata, dict):
        raise InputError(f"{p}: metadata must be a dict, got {type(metadata).__name__}")
    try:
        meta_json = _canonical_json(metadata)
    except (TypeError, ValueError) as e:
        raise InputError(f"{p}: metadata is not JSON-serialisable: {e}") from None

    prepared: list[tuple[str, str, list[int], memoryview, int]] = []
    for name, t in tensors.items():
        if not isinstance(name, str) or not name or name == _META_KEY:
            raise InputError(
                f"{p}: tensor names must be non-empty strings other than {_META_KEY!r}, "
                f"got {name!r}"
            )
        if not isinstance(t, torch.Tensor):
            raise InputError(f"{p}: tensor {name!r} is a {type(t).__name__}, not a torch.Tensor")
        code = _CODES.get(t.dtype)
        if code is None:
            raise InputError(
                f"{p}: tensor {name!r} has dtype {t.dtype}, which a field file cannot hold "
                f"(supported: {', '.join(str(d) for d in _CODES)})"
            )
        t = t.detach().to("cpu").contiguous()
        prepared.append((name, code, list(t.shape), _byte_view(t), t.element_size()))

    h = _hasher(meta_json, [(n, c, s) for n, c, s, _, _ in prepared])
    for _, _, _, view, _ in sorted(prepared, key=lambda e: e[0]):
        h.update(view)
    header_obj: dict[str, Any] = {
        _META_KEY: {
            "format": FORMAT_NAME,
            "format_version": str(FORMAT_VERSION),
            "metadata": meta_json,
            "checksum": "sha256:" + h.hexdigest(),
        }
    }
    layout = sorted(prepared, key=lambda e: (-e[4], e[0]))  # aligned: big items first
    offset = 0
    for name, code, shape, view, _ in layout:
        header_obj[name] = {
            "dtype": code,
            "shape": shape,
            "data_offsets": [offset, offset + view.nbytes],
        }
        offset += view.nbytes
    header = json.dumps(header_obj, separators=(",", ":"), ensure_ascii=True).encode("ascii")
    header += b" " * (-len(header) % 8)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            f.write(struct.pack("<Q", len(header)))
            f.write(header)
            for _, _, _, view, _ in layout:
                for start in range(0, view.nbytes, _CHUNK):
                    _write_chunk(f, view[start : start + _CHUNK])

    return atomic_write(p, write)


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out = dict(pairs)
    if len(out) != len(pairs):
        raise ValueError("duplicate keys")
    return out


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _read_header(p: Path, f: IO[bytes], size: int) -> tuple[int, dict[str, str], list[tuple]]:
    """Parse and check the header.

    Returns ``(N, __metadata__, [(name, dtype code, shape, begin, end), ...])``.
    """

    def bad(what: str) -> InputError:
        return InputError(f"{p}: {what}; {_NOT_LOADED}")

    if size < 8:
        raise bad(f"only {size} bytes, too short for a {FORMAT_NAME} file (truncated or empty)")
    (n,) = struct.unpack("<Q", f.read(8))
    if n > _MAX_HEADER or 8 + n > size:
        raise bad(
            f"header length {n} does not fit the file's {size} bytes "
            f"(not a {FORMAT_NAME} file, or corrupted or truncated)"
        )
    try:
        obj = json.loads(f.read(n).decode("utf-8"), object_pairs_hook=_no_duplicates)
    except (UnicodeDecodeError, ValueError) as e:
        raise bad(
            f"header is not valid JSON (not a {FORMAT_NAME} file, or corrupted): {e}"
        ) from None
    if not isinstance(obj, dict):
        raise bad(f"header is a JSON {type(obj).__name__}, not an object (corrupted)")
    meta = obj.pop(_META_KEY, None)
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt != FORMAT_NAME:
        raise bad(f"not a {FORMAT_NAME} file (its header's format is {fmt!r})")
    version = meta.get("format_version")
    if not (isinstance(version, str) and version.isascii() and version.isdigit()):
        raise bad(f"format_version {version!r} is not a whole number (corrupted)")
    if int(version) > FORMAT_VERSION:
        raise bad(
            f"format_version {int(version)} is newer than this uniffield reads "
            f"(up to {FORMAT_VERSION}); upgrade uniffield to load it"
        )
    if int(version) < 1:
        raise bad(f"format_version {int(version)} is not valid (corrupted)")
    if set(meta) != _HEADER_KEYS or not all(isinstance(v, str) for v in meta.values()):
        raise bad(
            f"header entries {sorted(meta)} are not the expected string entries "
            f"{sorted(_HEADER_KEYS)} (corrupted)"
        )

    entries = []
    for name, desc in obj.items():
        if not (isinstance(desc, dict) and set(desc) == _ENTRY_KEYS):
            raise bad(f"header entry {name!r} is not a tensor description (corrupted)")
        code, shape, offs = desc["dtype"], desc["shape"], desc["data_offsets"]
        if code not in _DTYPES:
            raise bad(f"tensor {name!r} has unknown dtype {code!r} (corrupted, or a newer file)")
        if not (isinstance(shape, list) and all(_is_count(s) for s in shape)):
            raise bad(f"tensor {name!r} has an invalid shape {shape!r} (corrupted)")
        if not (isinstance(offs, list) and len(offs) == 2 and all(_is_count(o) for o in offs)):
            raise bad(f"tensor {name!r} has invalid data offsets {offs!r} (corrupted)")
        nbytes = math.prod(shape) * _DTYPES[code].itemsize
        if offs[1] - offs[0] != nbytes:
            raise bad(
                f"tensor {name!r} spans bytes {offs}, but {code} of shape {shape} needs "
                f"{nbytes} (corrupted)"
            )
        entries.append((name, code, shape, offs[0], offs[1]))

    end = 0
    for name, _, _, begin, stop in sorted(entries, key=lambda e: (e[3], e[4])):
        if begin != end:
            raise bad(f"tensor {name!r} starts at data byte {begin}, expected {end} (corrupted)")
        end = stop
    data = size - 8 - n
    if end > data:
        raise bad(f"truncated: the header describes {8 + n + end} bytes, the file has only {size}")
    if end < data:
        raise bad(f"{data - end} unexpected bytes after the tensor data (corrupted)")
    return n, meta, entries


def _read_into(p: Path, f: IO[bytes], view: memoryview) -> None:
    pos = 0
    while pos < view.nbytes:
        got = f.readinto(view[pos : pos + _CHUNK])  # type: ignore[attr-defined]
        if not got:
            raise InputError(f"{p}: ended while reading tensor data (truncated); {_NOT_LOADED}")
        pos += got


def load_field_file(
    path: str | Path, *, device: str | torch.device = "cpu"
) -> tuple[dict[str, torch.Tensor], dict]:
    """Read and verify a field file written by :func:`save_field_file`.

    Nothing is returned unless the header, the layout and the sha256 checksum (over names,
    dtypes, shapes, bytes and metadata) all check out. Each tensor is read straight into its own
    buffer, so loading needs about the file's size in memory (plus a copy on ``device`` when it
    is not the CPU).

    Args:
        path: a field file (conventionally ``*.uff``).
        device: where the returned tensors live (``"cpu"``, ``"cuda"``, a ``torch.device``).

    Returns:
        ``(tensors, metadata)``: name -> tensor with the saved dtype and shape (contiguous,
        sorted by name), and the saved metadata dict as JSON gives it back.

    Raises:
        InputError: the path is missing or not a regular file, the file cannot be read, is not
            a field file, has a newer ``format_version``, is truncated, or is corrupted
            (header or data; a checksum mismatch). The message names the file and the fault.
    """
    p = Path(path)
    if not p.exists():
        raise InputError(f"{p}: no such file; {_NOT_LOADED}")
    if not p.is_file():
        raise InputError(f"{p}: not a regular file (a folder?); {_NOT_LOADED}")
    try:
        with open(p, "rb") as f:
            n, meta, entries = _read_header(p, f, os.fstat(f.fileno()).st_size)
            h = _hasher(
                meta["metadata"],
                [(name, code, shape) for name, code, shape, _, _ in entries],
                int(meta["format_version"]),
            )
            tensors: dict[str, torch.Tensor] = {}
            for name, code, shape, begin, stop in sorted(entries):
                buf = torch.empty(stop - begin, dtype=torch.uint8)
                view = buf.numpy().data
                f.seek(8 + n + begin)
                _read_into(p, f, view)
                h.update(view)
                tensors[name] = buf.view(_DTYPES[code]).reshape(shape)
    except OSError as e:
        raise InputError(f"{p}: cannot be read ({e.strerror or e}); {_NOT_LOADED}") from None
    if not hmac.compare_digest("sha256:" + h.hexdigest(), meta["checksum"]):
        raise InputError(f"{p}: checksum mismatch (file corrupted or truncated); {_NOT_LOADED}")
    try:
        metadata = json.loads(meta["metadata"])
    except ValueError as e:
        raise InputError(f"{p}: metadata is not valid JSON ({e}); {_NOT_LOADED}") from None
    if not isinstance(metadata, dict):
        raise InputError(
            f"{p}: metadata is a JSON {type(metadata).__name__}, not an object; {_NOT_LOADED}"
        )
    if torch.device(device).type != "cpu":
        tensors = {k: v.to(device) for k, v in tensors.items()}
    return tensors, metadata


# ----------------------------------------------------------------------------- the field's layout
def field_state(
    model: torch.nn.Module, volumes: Mapping[str, torch.Tensor], with_refined: bool
) -> dict[str, torch.Tensor]:
    """The tensors of a field file: the model's weights as ``model.*``, the field's ``volumes``
    as ``field.*`` (not the change mask ``dirty`` nor the decoded-TSDF cache ``tsdf_cache``;
    ``refined`` only ``with_refined``)."""
    t = {f"model.{k}": v for k, v in model.state_dict().items()}
    for k, v in volumes.items():
        if k == "refined" and not with_refined:
            continue
        if k in ("dirty", "tsdf_cache"):
            continue
        t[f"field.{k}"] = v
    return t


def field_metadata(field: Any, has_refined: bool) -> dict[str, Any]:
    """The metadata of a field file for a :class:`~uniffield.field.FeatureField` (which must
    have a ``config``)."""
    return {
        "format": FIELD_FORMAT,
        "config": field.config,
        "config_hash": config_hash(field.config),
        "feature_dim": int(field.model.feature_dim),
        "grid": field.grid.to_dict(),
        "mode": field.mode,
        "chunk": list(field.chunk),
        "dtype": str(field.dtype).replace("torch.", ""),
        "refined_dtype": str(field.refined_dtype).replace("torch.", ""),
        "block_size": field.block_size,
        "average_batch": field.average_batch,
        "frames_integrated": field.frames_integrated,
        "has_refined": has_refined,
        "statistics_layout": STATISTICS_LAYOUT,
    }


def read_field(path: str | Path) -> tuple[dict[str, torch.Tensor], dict]:
    """:func:`load_field_file` of a field file (its metadata's ``format`` checked).

    Raises:
        InputError: a damaged file, or one that is not a field.
    """
    tensors, meta = load_field_file(path)
    if meta.get("format") != FIELD_FORMAT:
        raise InputError(f"{path}: not a UniFField field file (format {meta.get('format')!r})")
    return tensors, meta


def field_arguments(
    path: str | Path, tensors: Mapping[str, torch.Tensor], meta: Mapping[str, Any]
) -> tuple[Any, VoxelGrid, dict[str, Any]]:
    """The model (with the file's weights), the grid and the :class:`FeatureField` keyword
    arguments (``device`` apart) a field file describes.

    Raises:
        InputError: metadata that do not describe a model and grid, or weights that do not fit
            the stored config.
    """
    from uniffield.model import build_model

    try:
        model = build_model(meta["config"], int(meta["feature_dim"]))
        state = {k[len("model.") :]: v for k, v in tensors.items() if k.startswith("model.")}
        missing, unexpected = model.load_state_dict(state, strict=False)
        grid = VoxelGrid.from_dict(meta["grid"])
        dtype = getattr(torch, meta["dtype"])
        rdtype = getattr(torch, meta.get("refined_dtype", meta["dtype"]))
    except (KeyError, TypeError, AttributeError, RuntimeError) as e:
        raise InputError(
            f"{path}: the field file is inconsistent ({type(e).__name__}: {e})"
        ) from None
    if missing or unexpected:
        raise InputError(
            f"{path}: weights do not fit the stored config (missing {sorted(missing)[:5]}, "
            f"unexpected {sorted(unexpected)[:5]})"
        )
    args = dict(
        mode=meta["mode"],
        chunk=tuple(meta["chunk"]),
        dtype=dtype,
        refined_dtype=rdtype,
        config=meta["config"],
        block_size=int(meta.get("block_size", 8)),
        average_batch=int(meta.get("average_batch", 1)),
    )
    return model, grid, args


#: How a field file lays out ``field.mean`` and ``field.m2``: voxel-major ``(X, Y, Z, C)`` since
#: format version 2 (:class:`~uniffield.field.statistics.InputStatistics` stores them so).
STATISTICS_LAYOUT = "voxel_major"


def upgrade_statistics(
    tensors: dict[str, torch.Tensor], meta: Mapping[str, Any]
) -> dict[str, torch.Tensor]:
    """The ``field.mean`` and ``field.m2`` of a file in the voxel-major layout: files without
    ``statistics_layout`` (format version 1) store them channel-major ``(C, X, Y, Z)`` and get
    them transposed (``tensors`` is updated in place and returned)."""
    layout = meta.get("statistics_layout", "channel_major")
    if layout == STATISTICS_LAYOUT:
        return tensors
    for name in ("field.mean", "field.m2"):
        v = tensors.get(name)
        if v is not None and v.ndim == 4:
            tensors[name] = v.permute(1, 2, 3, 0).contiguous()
    return tensors


def field_volumes(
    path: str | Path, tensors: Mapping[str, torch.Tensor], own: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """The ``field.*`` volumes of a file, checked against a new field's own volumes ``own``
    (:meth:`FeatureField._tensors`): the same names (``refined`` optional, ``dirty`` never
    stored) and shapes.

    Raises:
        InputError: an unexpected, missing or misshapen volume.
    """
    vols = {k[len("field.") :]: v for k, v in tensors.items() if k.startswith("field.")}
    for name, v in vols.items():
        if name not in own and name != "refined":
            raise InputError(f"{path}: unexpected volume {name!r}")
        ref = own.get(name)
        if ref is not None and tuple(v.shape) != tuple(ref.shape):
            raise InputError(
                f"{path}: volume {name!r} is {tuple(v.shape)}, expected {tuple(ref.shape)}"
            )
    for name in own:
        if name not in vols and name not in ("dirty", "refined"):
            raise InputError(f"{path}: missing volume {name!r}")
    return vols


def upgrade_refined(
    path: str | Path, refined: torch.Tensor, model: Any, own: Mapping[str, torch.Tensor]
) -> torch.Tensor:
    """A stored ``V_psi`` ``(C, X, Y, Z)`` in the model's current layout. Older files lack the
    channels that ride along for the gate, which are exact functions of what they hold: files
    written before the fusion weight rode along get it from the field's ``weight`` volume, and
    files written before the observed prior rode along get it from the stored prior and weight.

    Raises:
        InputError: a ``V_psi`` of any other channel count.
    """
    want = int(getattr(model, "field_channels", refined.shape[0]))
    n_weight = int(getattr(model, "weight_channels", 0))
    n_observed = int(getattr(model, "observed_channels", 0))
    have = int(refined.shape[0])
    if have == want:
        return refined
    head = int(getattr(model, "head_channels", 0))
    if n_weight and have == head and "weight" in own:
        w = own["weight"].to(refined.device, refined.dtype)[None]
        refined = torch.cat([refined, w], dim=0)
        have = int(refined.shape[0])
    if n_observed and have == head + n_weight:
        from uniffield.model import observed_volumes

        prior = refined[head - int(model.prior_channels) : head]
        weight = refined[head : head + n_weight]
        return torch.cat([refined, observed_volumes(prior, weight, dim=0)], dim=0)
    raise InputError(f"{path}: the stored V_psi has {have} channels, the model needs {want}")
