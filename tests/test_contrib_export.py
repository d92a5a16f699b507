"""The export scripts of ``contrib/`` (issue 14), end to end on randomly initialised models,
and the ONNX teacher and CLIP text encoder on what they write.

The scripts need open-clip-torch and timm, which need a torchvision built for their torch:
they run in the export environment ``.venv-contrib`` that ``./setup.sh`` makes (or the Python
named by ``UNIFFIELD_CONTRIB_PYTHON``). Without it these tests skip, except in CI, where they
fail.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from uniffield.errors import InputError
from uniffield.teachers.onnx_teacher import OnnxTeacher, read_sidecar

from .conftest import REPO

CONTRIB = REPO / "contrib"
TOL = 1e-4  # the acceptance bound: ONNX teacher vs the PyTorch dense path


def contrib_python() -> str:
    exe = os.environ.get("UNIFFIELD_CONTRIB_PYTHON") or str(REPO / ".venv-contrib/bin/python")
    if not Path(exe).is_file():
        msg = f"no export environment at {exe} (./setup.sh makes .venv-contrib)"
        if os.environ.get("CI", "").lower() in ("1", "true", "yes"):
            pytest.fail(msg)
        pytest.skip(msg)
    return exe


def export(script: str, out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    r = subprocess.run(
        [contrib_python(), str(CONTRIB / script), "--out", str(out), *args],
        capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def frame(h: int, w: int, seed: int = 0):
    from uniffield.types import Camera, RGBDFrame

    rng = np.random.default_rng(seed)
    k = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1.0]])
    return RGBDFrame(
        rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        np.ones((h, w), np.float32),
        Camera(k, w, h, np.eye(4)),
    )


def check_image_model(out: Path, stem: str, preset: str) -> OnnxTeacher:
    """The ONNX file through the teacher matches the PyTorch dense path on the probe."""
    from uniffield import plugins

    meta = read_sidecar(out / f"{stem}.onnx")
    teacher = plugins.registries().build(
        "teacher", {"name": preset, "path": str(out / f"{stem}.onnx"), "dim": None}
    )
    assert teacher.space == meta["space"] and teacher.dim == meta["dim"]
    z = np.load(out / f"{stem}_check.npz")
    got = teacher.run_model(z["image"])
    assert got.shape == z["features"].shape
    assert np.abs(got - z["features"]).max() <= TOL
    return teacher


def test_export_maskclip_tiny(tmp_path: Path) -> None:
    from uniffield.search.space import space_of, text_encoder_for
    from uniffield.text.onnx_clip import OnnxClipTextEncoder

    out = tmp_path / "maskclip"
    r = export("export_maskclip_onnx.py", out, "--tiny", "--image-size", "64", "96")
    assert "matches open_clip's tokenizer" in r.stdout
    meta = json.loads((out / "maskclip.json").read_text())
    assert meta["space"] == "clip-tiny-random0" and meta["patch"] == 16
    assert meta["input_size"] == [64, 96] and meta["text_model"] == "maskclip_text.onnx"
    teacher = check_image_model(out, "maskclip", "maskclip_onnx")
    f = teacher.features(frame(120, 160))
    assert f.shape == (32, 4, 6)  # the model's fixed 64x96 input: a 4x6 patch grid
    np.testing.assert_allclose(np.linalg.norm(f, axis=0), 1.0, atol=1e-5)

    # the text tower: open_clip's tokens and embeddings, here without open_clip
    z = np.load(out / "maskclip_check.npz")
    enc = OnnxClipTextEncoder(out / "maskclip_text.onnx", prompt="{}")
    texts = [str(t) for t in z["texts"]]
    assert (enc.tokenize(texts) == z["tokens"]).all()
    ref = z["embedding"] / np.linalg.norm(z["embedding"], axis=1, keepdims=True)
    assert np.abs(enc.encode(texts) - ref).max() <= TOL
    assert enc.space == teacher.space and enc.dim == 32

    # a field distilled from this teacher is queried with its exported text tower
    class Field:
        model = type("M", (), {"feature_dim": 32})()
        config = {"teacher": {"name": "maskclip_onnx", "path": str(out / "maskclip.onnx"),
                              "dim": None}}  # fmt: skip

    auto = text_encoder_for(Field(), "auto")
    assert isinstance(auto, OnnxClipTextEncoder) and space_of(auto) == "clip-tiny-random0"
    with pytest.raises(Exception, match="space 'minilm-l6'"):
        text_encoder_for(Field(), "minilm")


def test_export_dino_tiny_and_tiling(tmp_path: Path) -> None:
    from uniffield.search.space import is_visual_only, text_encoder_for

    out = tmp_path / "dino"
    export("export_dino_onnx.py", out, "--tiny", "--image-size", "56", "84")
    meta = json.loads((out / "dino.json").read_text())
    assert meta["visual_only"] is True and meta["patch"] == 14 and meta["dim"] == 64
    teacher = check_image_model(out, "dino", "dino_onnx")
    assert is_visual_only(teacher)
    assert teacher.features(frame(120, 160)).shape == (64, 4, 6)

    class Field:
        model = type("M", (), {"feature_dim": 64})()
        config = {"teacher": {"name": "dino_onnx", "path": str(out / "dino.onnx"), "dim": None}}

    with pytest.raises(InputError, match="visual-only"):
        text_encoder_for(Field(), "auto")

    # tiling: an image exactly two tiles wide, no overlap, is the two tiles side by side
    tiled = OnnxTeacher(out / "dino.onnx", mean=meta["mean"], std=meta["std"], multiple=14,
                        tile=True, tile_overlap=0.0)  # fmt: skip
    fr = frame(56, 168, seed=3)
    got = tiled.features(fr)
    assert got.shape == (64, 4, 12)
    from uniffield.teachers.onnx_teacher import preprocess

    x = preprocess(fr.rgb, (56, 168), meta["mean"], meta["std"])
    left = tiled.run_model(x[:, :, :, :84])
    right = tiled.run_model(x[:, :, :, 84:])
    want = np.concatenate([left, right], axis=2)
    want /= np.linalg.norm(want, axis=0, keepdims=True)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # with overlap the tiles are averaged where they meet; a larger image keeps its detail
    big = OnnxTeacher(out / "dino.onnx", mean=meta["mean"], std=meta["std"], tile=True)
    assert big.features(frame(120, 160)).shape == (64, 9, 11)
    assert big.cache_key() != OnnxTeacher(out / "dino.onnx").cache_key()


@pytest.mark.slow
def test_export_real_architectures(tmp_path: Path) -> None:
    """ViT-B/16 CLIP (MaskCLIP's path) and ViT-S/14 DINOv2, randomly initialised."""
    mc, dino = tmp_path / "mc", tmp_path / "dino"
    export("export_maskclip_onnx.py", mc, "--pretrained", "none")
    export("export_dino_onnx.py", dino)
    t = check_image_model(mc, "maskclip", "maskclip_onnx")
    assert t.dim == 512 and t.space == "clip-vit-b16-random0"
    assert t.features(frame(120, 160)).shape == (512, 14, 14)
    d = check_image_model(dino, "dino", "dino_onnx")
    assert d.dim == 384 and d.features(frame(120, 160)).shape == (384, 16, 16)


def test_onnx_teacher_checks_the_signature(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx", reason="torch.onnx.export needs the onnx package")

    class TwoInputs(torch.nn.Module):
        def forward(self, a, b):
            return a + b

    class Flat(torch.nn.Module):
        def forward(self, x):
            return x.mean(dim=(2, 3))

    two, flat = tmp_path / "two.onnx", tmp_path / "flat.onnx"
    x = torch.zeros(1, 3, 32, 32)
    torch.onnx.export(TwoInputs(), (x, x), str(two), dynamo=False, input_names=["a", "b"])
    torch.onnx.export(Flat(), (x,), str(flat), dynamo=False, input_names=["image"],
                      output_names=["pooled"])  # fmt: skip
    with pytest.raises(
        InputError, match=r"must take one float image .* it takes a tensor\(float\)"
    ):
        OnnxTeacher(two).features(frame(32, 32))
    with pytest.raises(InputError, match=r"returns pooled tensor\(float\) \[1, 3\]"):
        OnnxTeacher(flat).features(frame(32, 32))
