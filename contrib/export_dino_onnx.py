#!/usr/bin/env python
"""Export DINOv2's patch tokens as a dense feature map to ONNX (``teacher=dino_onnx``).

Runs once on a machine with internet access, in the export environment (``pip install -r
contrib/requirements.txt``); copy the files to where UniFField runs::

    python contrib/export_dino_onnx.py --arch vit_small_patch14_dinov2 --pretrained \\
        --image-size 224 224 --out models/dino
    uniffield fuse ... teacher=dino_onnx teacher.path=models/dino/dino.onnx

Written to ``--out``:

- ``dino.onnx``: ``image (1, 3, H, W)`` float32, ImageNet-normalised, to ``features (1, D, H/14,
  W/14)``: timm's ``forward_features`` (every block and the final norm), the prefix tokens
  (class and registers) dropped, the patch tokens laid out on their grid. The positional
  embedding is resampled to ``--image-size`` by timm when the model is built.
- ``dino.json``: metadata UniFField reads (embedding space, sizes, normalisation). DINO has no
  text tower: its space is visual-only, queried by example (a 3D point's feature).
- ``dino_check.npz``: a probe image with the PyTorch output.

The ONNX file is checked against the PyTorch path on the probe (max absolute difference <=
1e-4). Without ``--pretrained`` the architecture has random weights (what the tests here do);
``--tiny`` builds a two-block model of the same kind.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from onnx_export_common import check, export, export_parser, onnx_run, save_check, write_json  # noqa: E402

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]


class PatchFeatures(nn.Module):
    """A timm ViT's normalised patch tokens as ``(B, D, gh, gw)``."""

    def __init__(self, vit: nn.Module) -> None:
        super().__init__()
        self.vit = vit
        self.prefix = int(getattr(vit, "num_prefix_tokens", 1))
        self.grid = tuple(int(g) for g in vit.patch_embed.grid_size)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        tokens = self.vit.forward_features(image)[:, self.prefix :]  # (B, N, D)
        return tokens.transpose(1, 2).reshape(image.shape[0], -1, *self.grid)


def main(argv: list[str] | None = None) -> int:
    ap = export_parser(__doc__ or "", "dino")
    ap.add_argument("--arch", default="vit_small_patch14_dinov2", help="timm model name")
    ap.add_argument("--pretrained", action="store_true", help="load timm's pretrained weights")
    ap.add_argument("--tiny", action="store_true", help="two blocks, width 64 (tests)")
    args = ap.parse_args(argv)

    import timm

    torch.manual_seed(args.seed)
    size = (int(args.image_size[0]), int(args.image_size[1]))
    extra = {"depth": 2, "embed_dim": 64, "num_heads": 2} if args.tiny else {}
    vit = timm.create_model(
        args.arch, pretrained=args.pretrained, img_size=size, num_classes=0, **extra
    ).eval()
    patch = vit.patch_embed.patch_size
    if size[0] % patch[0] or size[1] % patch[1]:
        raise SystemExit(f"--image-size {size} must be a multiple of the patch {tuple(patch)}")
    if args.space:
        space = args.space
    elif args.pretrained and args.arch == "vit_small_patch14_dinov2":
        space = "dino-vits14"
    else:
        tag = "pretrained" if args.pretrained else f"random{args.seed}"
        space = f"dino-{'tiny-' if args.tiny else ''}{args.arch}-{tag}"
    dense = PatchFeatures(vit).eval()
    rng = np.random.default_rng(args.seed)
    probe = rng.normal(size=(1, 3, *size)).astype(np.float32)
    with torch.no_grad():
        ref = dense(torch.from_numpy(probe)).numpy()
    out: Path = args.out
    path = out / f"{args.name}.onnx"
    export(dense, torch.from_numpy(probe), path, "image", "features", opset=args.opset)
    check(path.name, ref, onnx_run(path, probe))
    write_json(
        out / f"{args.name}.json",
        {"uniffield_onnx": 1, "kind": "image", "space": space, "visual_only": True,
         "dim": int(ref.shape[1]), "architecture": args.arch + (" (tiny)" if args.tiny else ""),
         "pretrained": bool(args.pretrained), "seed": args.seed, "input_size": list(size),
         "patch": int(patch[0]), "mean": IMAGENET_MEAN, "std": IMAGENET_STD},
    )  # fmt: skip
    save_check(out / f"{args.name}_check.npz", image=probe, features=ref[0])
    print(f"wrote {path} and its metadata to {out} (space {space})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
