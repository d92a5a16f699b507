"""What the two export scripts share: ONNX export, the parity check and the sidecar metadata.

Runs in the export environment (torch, onnx, onnxruntime; contrib/requirements.txt), not in
UniFField's: nothing here imports uniffield.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

#: the largest absolute difference allowed between the ONNX model and the PyTorch path it came
#: from, on the probe input (the acceptance bound of issue 14)
TOLERANCE = 1e-4


def export_parser(doc: str, name: str) -> argparse.ArgumentParser:
    """The options both scripts take: ``--image-size``, ``--out``, ``--name`` (default
    ``name``), ``--space``, ``--seed``, ``--opset``; each script adds its model's."""
    ap = argparse.ArgumentParser(
        description=doc, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--image-size", type=int, nargs=2, default=[224, 224], metavar=("H", "W"))
    ap.add_argument("--out", type=Path, required=True, help="output folder")
    ap.add_argument("--name", default=name, help=f"file stem (default {name})")
    ap.add_argument("--space", default=None, help="embedding space name (default from the model)")
    ap.add_argument("--seed", type=int, default=0, help="seed of random weights and probes")
    ap.add_argument("--opset", type=int, default=17)
    return ap


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, data: dict[str, Any]) -> None:
    atomic_write_bytes(path, (json.dumps(data, indent=2, sort_keys=True) + "\n").encode())


def export(
    module: torch.nn.Module,
    example: torch.Tensor,
    path: Path,
    input_name: str,
    output_name: str,
    dynamic: dict[str, dict[int, str]] | None = None,
    opset: int = 17,
) -> None:
    """``module`` (eval mode) to an ONNX file at ``path`` (written atomically), with the
    TorchScript-based exporter (deterministic, no onnxscript needed)."""
    module.eval()
    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
        tmp_path = Path(tmp) / path.name
        with torch.no_grad():
            torch.onnx.export(
                module,
                (example,),
                str(tmp_path),
                dynamo=False,
                input_names=[input_name],
                output_names=[output_name],
                dynamic_axes=dynamic,
                opset_version=opset,
            )
        import onnx

        onnx.checker.check_model(str(tmp_path))
        os.replace(tmp_path, path)


def onnx_run(path: Path, array: np.ndarray) -> np.ndarray:
    """The ONNX model's first output for its one input (onnxruntime, CPU)."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    return np.asarray(sess.run(None, {sess.get_inputs()[0].name: array})[0])


def check(name: str, reference: np.ndarray, onnx_out: np.ndarray) -> float:
    """The largest absolute difference; raises when it exceeds :data:`TOLERANCE`."""
    if reference.shape != onnx_out.shape:
        raise SystemExit(f"{name}: ONNX output {onnx_out.shape} != PyTorch {reference.shape}")
    diff = float(np.max(np.abs(reference.astype(np.float64) - onnx_out)))
    scale = float(np.max(np.abs(reference)))
    print(f"{name}: ONNX vs PyTorch max |diff| {diff:.2e} (values up to {scale:.3g})")
    if not diff <= TOLERANCE:
        raise SystemExit(f"{name}: ONNX output differs from PyTorch by {diff:.2e} > {TOLERANCE}")
    return diff


def save_check(path: Path, **arrays: np.ndarray) -> None:
    """The probe inputs and the PyTorch outputs, for checking the file elsewhere."""
    import io

    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
