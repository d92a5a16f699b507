"""Tests of :mod:`uniffield.field_io`: round trips, refusal of damaged files, atomic saves."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch
from omegaconf import OmegaConf
from safetensors import safe_open

from uniffield import field_io
from uniffield.errors import ConfigError, InputError
from uniffield.field_io import (
    FIELD_SUFFIX,
    FORMAT_NAME,
    FORMAT_VERSION,
    config_hash,
    load_field_file,
    save_field_file,
)

META = {"grid": {"origin": [0.0, -1.5, 0.25], "voxel": 0.02, "dims": [4, 5, 6]}, "note": "é"}


def _tensors() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "features": torch.randn(4, 5, 3, generator=g),
        "half": torch.randn(7, generator=g).half(),
        "bf16": torch.randn(2, 3, generator=g).to(torch.bfloat16),
        "f64": torch.randn(3, generator=g).double(),
        "index": torch.arange(-3, 6, dtype=torch.int64),
        "i32": torch.tensor([1, -2, 2**31 - 1], dtype=torch.int32),
        "mask": torch.tensor([True, False, True]),
        "bytes": torch.tensor([0, 7, 255], dtype=torch.uint8),
        "scalar": torch.tensor(3.5),
        "empty": torch.empty(0, 3),
    }


def _small(path: Path) -> Path:
    """A small field file (every byte of it is flipped by a test)."""
    t = {
        "a": torch.arange(6, dtype=torch.float32).reshape(2, 3),
        "b": torch.tensor([5, -1, 0, 9], dtype=torch.int64),
        "m": torch.tensor([True, False, True]),
    }
    return save_field_file(path, t, {"voxel": 0.02, "dims": [2, 3]})


def _assert_same(got: dict[str, torch.Tensor], want: dict[str, torch.Tensor]) -> None:
    assert sorted(got) == sorted(want)
    for k, w in want.items():
        g = got[k]
        assert g.dtype == w.dtype, k
        assert g.shape == w.shape, k
        assert g.is_contiguous(), k
        assert torch.equal(g, w), k  # bit-exact: tolerance 0


def _rewrite_header(path: Path, edit) -> None:
    """Rewrite a file's JSON header with ``edit(header_dict)``, keeping the data bytes."""
    raw = path.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    header = json.loads(raw[8 : 8 + n])
    edit(header)
    new = json.dumps(header, separators=(",", ":")).encode()
    new += b" " * (-len(new) % 8)
    path.write_bytes(struct.pack("<Q", len(new)) + new + raw[8 + n :])


def test_round_trip_dtypes_shapes_metadata(tmp_path: Path) -> None:
    want = _tensors()
    p = save_field_file(tmp_path / "sub" / f"field{FIELD_SUFFIX}", want, META)
    assert p == tmp_path / "sub" / "field.uff"
    got, meta = load_field_file(p, device=torch.device("cpu"))
    _assert_same(got, want)
    assert meta == META
    assert [f.name for f in p.parent.iterdir()] == ["field.uff"]  # no temporary files left


def test_round_trip_empty_and_noncontiguous(tmp_path: Path) -> None:
    got, meta = load_field_file(save_field_file(tmp_path / "e.uff", {}, {}))
    assert got == {} and meta == {}

    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    views = {"t": base.t(), "step": base[:, ::2], "offset": base[1:3]}
    assert not views["t"].is_contiguous() and not views["step"].is_contiguous()
    got, _ = load_field_file(save_field_file(tmp_path / "n.uff", views, {"k": None}))
    _assert_same(got, {k: v.contiguous() for k, v in views.items()})
    assert torch.equal(base, torch.arange(24, dtype=torch.float32).reshape(4, 6))  # untouched


def test_chunked_reads_and_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(field_io, "_CHUNK", 7)  # odd chunk size: many partial chunks per tensor
    want = _tensors()
    got, meta = load_field_file(save_field_file(tmp_path / "c.uff", want, META))
    _assert_same(got, want)
    assert meta == META


def test_safetensors_interop(tmp_path: Path) -> None:
    """Field files are plain safetensors files, and our reader accepts the library's layout."""
    want = _tensors()
    p = save_field_file(tmp_path / "f.uff", want, META)
    _assert_same(safetensors.torch.load_file(p), want)
    with safe_open(p, "pt") as f:
        header = f.metadata()
    assert header["format"] == FORMAT_NAME and header["format_version"] == str(FORMAT_VERSION)
    assert header["checksum"].startswith("sha256:") and len(header["checksum"]) == 7 + 64
    # The library orders and pads tensors its own way; the checksum does not depend on layout.
    q = tmp_path / "lib.uff"
    safetensors.torch.save_file(want, q, metadata=header)
    got, meta = load_field_file(q)
    _assert_same(got, want)
    assert meta == META


def test_every_flipped_byte_is_refused(tmp_path: Path) -> None:
    p = _small(tmp_path / "small.uff")
    raw = p.read_bytes()
    (n,) = struct.unpack("<Q", raw[:8])
    assert len(raw) == 8 + n + 24 + 32 + 3
    wrong = []  # (byte, mask, what happened) for every flip not refused as it should be
    with open(p, "r+b") as f:  # flip in place: reopening for each write is slow on some disks
        for mask in (0x01, 0x80, 0xFF):
            for i in range(len(raw)):
                f.seek(i)
                f.write(bytes([raw[i] ^ mask]))
                f.flush()
                try:  # plain try (pytest.raises is much slower): ~1800 loads
                    load_field_file(p)
                    wrong.append((i, mask, "loaded"))
                except InputError as e:
                    msg = str(e)
                    named = str(p) in msg and "not loaded" in msg
                    if not named or (i >= 8 + n and "checksum mismatch" not in msg):
                        wrong.append((i, mask, msg))  # a data byte: only the checksum can tell
                f.seek(i)
                f.write(raw[i : i + 1])
        f.flush()
    assert wrong == []
    assert p.read_bytes() == raw
    p.write_bytes(raw)
    load_field_file(p)  # the original still loads


@pytest.mark.parametrize(
    "edit",
    [
        lambda h: h["__metadata__"].update(metadata='{"dims":[2,3],"voxel":0.03}'),
        lambda h: h["a"].update(shape=[3, 2]),  # same byte count, other shape
        lambda h: h["b"].update(dtype="F64"),  # same byte count, other dtype
        lambda h: h.update(c=h.pop("a")),  # renamed tensor
    ],
    ids=["metadata", "shape", "dtype", "name"],
)
def test_consistent_header_edit_fails_checksum(tmp_path: Path, edit) -> None:
    p = _small(tmp_path / "s.uff")
    _rewrite_header(p, edit)
    with pytest.raises(InputError, match="checksum mismatch") as e:
        load_field_file(p)
    assert str(p) in str(e.value)


def test_truncated_or_extended_file_refused(tmp_path: Path) -> None:
    p = _small(tmp_path / "t.uff")
    raw = p.read_bytes()
    wrong = []  # (size, what happened) for every truncation not refused as it should be
    with open(p, "r+b") as f:  # truncate in place, shorter and shorter (reopening is slow)
        for size in reversed(range(len(raw))):
            f.truncate(size)
            try:
                load_field_file(p)
                wrong.append((size, "loaded"))
            except InputError as e:
                msg = str(e)  # cut in the header: invalid JSON; later: the size check
                if str(p) not in msg or not ("truncated" in msg or "JSON" in msg):
                    wrong.append((size, msg))
    assert wrong == []
    p.write_bytes(raw + b"\0")
    with pytest.raises(InputError, match="unexpected bytes after"):
        load_field_file(p)


def test_newer_format_version_refused(tmp_path: Path) -> None:
    p = _small(tmp_path / "v.uff")
    _rewrite_header(p, lambda h: h["__metadata__"].update(format_version=str(FORMAT_VERSION + 1)))
    with pytest.raises(InputError) as e:
        load_field_file(p)
    msg = str(e.value)
    assert str(p) in msg and f"format_version {FORMAT_VERSION + 1}" in msg and "newer" in msg


@pytest.mark.parametrize(
    ("make", "expect"),
    [
        (lambda p: _rewrite_header(p, lambda h: h["__metadata__"].update(format="x")), "not a"),
        (lambda p: _rewrite_header(p, lambda h: h["__metadata__"].pop("checksum")), "entries"),
        (lambda p: _rewrite_header(p, lambda h: h.pop("__metadata__")), "not a"),
        (lambda p: p.write_text("print('hello')\n" * 4), "header length"),
        (lambda p: p.write_bytes(b""), "too short"),
        (lambda p: safetensors.torch.save_file({"w": torch.ones(2)}, p), "not a"),
    ],
    ids=["format", "no-checksum", "no-metadata", "text", "empty", "plain-safetensors"],
)
def test_not_a_field_file_refused(tmp_path: Path, make, expect: str) -> None:
    p = _small(tmp_path / "x.uff")
    make(p)
    with pytest.raises(InputError, match=expect) as e:
        load_field_file(p)
    assert str(p) in str(e.value)


def test_missing_file_and_folder_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file") as e:
        load_field_file(tmp_path / "missing.uff")
    assert str(tmp_path / "missing.uff") in str(e.value)
    with pytest.raises(InputError, match="not a regular file") as e:
        load_field_file(tmp_path)
    assert str(tmp_path) in str(e.value)
    with pytest.raises(InputError, match="is a folder"):
        save_field_file(tmp_path, {}, {})


@pytest.mark.parametrize(
    ("tensors", "metadata", "expect"),
    [
        ({"z": torch.ones(2, dtype=torch.complex64)}, {}, "dtype"),
        ({"__metadata__": torch.ones(1)}, {}, "names"),
        ({"": torch.ones(1)}, {}, "names"),
        ({"x": [1.0, 2.0]}, {}, "not a torch.Tensor"),
        ({}, {"loss": float("nan")}, "JSON"),
        ({}, {"obj": object()}, "JSON"),
        ({}, [1, 2], "must be a dict"),
    ],
    ids=["complex", "reserved-name", "empty-name", "list", "nan", "object", "list-metadata"],
)
def test_bad_save_input_refused(tmp_path: Path, tensors, metadata, expect: str) -> None:
    p = tmp_path / "bad.uff"
    with pytest.raises(InputError, match=expect) as e:
        save_field_file(p, tensors, metadata)
    assert str(p) in str(e.value)
    assert not p.exists() and list(tmp_path.iterdir()) == []


def test_save_interrupted_half_way_keeps_old_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    p = tmp_path / "field.uff"
    old = {"w": torch.zeros(1000)}
    save_field_file(p, old, {"v": "old"})
    calls = []

    def dying_write(f, chunk: memoryview) -> None:
        calls.append(len(chunk))
        if len(calls) == 3:
            f.write(chunk[: len(chunk) // 2])
            f.flush()
            raise KeyboardInterrupt("killed mid-write")
        f.write(chunk)

    monkeypatch.setattr(field_io, "_CHUNK", 1024)
    monkeypatch.setattr(field_io, "_write_chunk", dying_write)
    with pytest.raises(KeyboardInterrupt):
        save_field_file(p, {"w": torch.ones(1000), "extra": torch.ones(10)}, {"v": "new"})
    assert len(calls) == 3  # it did die in the middle of the data
    got, meta = load_field_file(p)
    _assert_same(got, old)
    assert meta == {"v": "old"}
    assert [f.name for f in tmp_path.iterdir()] == ["field.uff"]  # the temporary file is gone


_KILL_CHILD = """
import os, signal, sys
import torch
torch.set_num_threads(1)
from uniffield import field_io
field_io._CHUNK = 1024
n = 0
def write(f, chunk):
    global n
    n += 1
    f.write(chunk)
    if n == 2:
        f.flush()
        os.kill(os.getpid(), signal.SIGKILL)
field_io._write_chunk = write
field_io.save_field_file(sys.argv[1], {"w": torch.ones(1000)}, {"v": "new"})
"""


def test_save_sigkilled_half_way_keeps_old_file(tmp_path: Path) -> None:
    p = tmp_path / "field.uff"
    save_field_file(p, {"w": torch.zeros(1000)}, {"v": "old"})
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", _KILL_CHILD, str(p)], env=env, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    got, meta = load_field_file(p)
    _assert_same(got, {"w": torch.zeros(1000)})
    assert meta == {"v": "old"}
    leftovers = [f for f in tmp_path.iterdir() if f.name != "field.uff"]
    assert len(leftovers) == 1  # the killed writer's half-written temporary file ...
    with pytest.raises(InputError, match="truncated"):  # ... is itself refused
        load_field_file(leftovers[0])


def test_config_hash() -> None:
    a = {"model": {"dim": 32, "layers": [1, 2]}, "lr": 0.001, "name": "unet"}
    b = {"name": "unet", "lr": 0.001, "model": {"layers": [1, 2], "dim": 32}}
    h = config_hash(a)
    assert len(h) == 16 and int(h, 16) >= 0
    assert config_hash(b) == h  # key order, at every level, does not matter
    canonical = b'{"lr":0.001,"model":{"dim":32,"layers":[1,2]},"name":"unet"}'
    assert h == hashlib.sha256(canonical).hexdigest()[:16]  # the documented definition
    assert config_hash(OmegaConf.create(b)) == h
    others = [
        {**a, "lr": 0.002},
        {**a, "model": {"dim": 32, "layers": [2, 1]}},
        {**a, "model": {"dim": 32.0, "layers": [1, 2]}},
        {**a, "extra": None},
    ]
    assert len({h, *(config_hash(o) for o in others)}) == 1 + len(others)
    with pytest.raises(ConfigError, match="JSON"):
        config_hash({"x": float("inf")})
    with pytest.raises(ConfigError, match="dict"):
        config_hash([1, 2])  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- older versions
DATA = Path(__file__).parent / "data"


def test_version_1_file_loads_and_answers_as_written(tmp_path: Path) -> None:
    """``tests/data/field_v1.uff`` was written by format version 1 (commit 44c0312, channel-major
    statistics; ``tests/data/make_field_v1.py``) with the answers of that code in
    ``field_v1.json``; the current reader gives the same statistics and answers, and saves it
    again as the current version."""
    from uniffield.field import FeatureField

    want = json.loads((DATA / "field_v1.json").read_text())
    raw = (DATA / "field_v1.uff").read_bytes()
    header = json.loads(raw[8 : 8 + struct.unpack("<Q", raw[:8])[0]])
    assert header["__metadata__"]["format_version"] == "1"
    field = FeatureField.load(DATA / "field_v1.uff")
    st = field.statistics
    assert st.mean.shape == (8, 16, 16, 8) and st.mean_vm.shape == (16, 16, 8, 8)
    assert st.m2.shape == (2, 16, 16, 8)
    assert field.frames_integrated == want["frames_integrated"]
    assert float(st.count.sum()) == pytest.approx(want["count_sum"], rel=1e-6)
    assert float(st.mean.double().sum()) == pytest.approx(want["mean_sum"], rel=1e-5)
    m2 = st.m2.double().sum(dim=(1, 2, 3)).tolist()
    assert m2 == pytest.approx(want["m2_sum"], rel=1e-5)
    got = field.query(np.asarray(want["points"]))
    for k, v in want["query"].items():
        np.testing.assert_allclose(got[k], np.asarray(v), rtol=1e-4, atol=1e-5, err_msg=k)
    out = field.save(tmp_path / "again.uff")
    again = FeatureField.load(out)
    assert torch.equal(again.statistics.mean_vm, st.mean_vm)
    assert torch.equal(again.statistics.m2_vm, st.m2_vm)
    np.testing.assert_array_equal(again.query(np.asarray(want["points"]))["tsdf"], got["tsdf"])
