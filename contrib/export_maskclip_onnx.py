#!/usr/bin/env python
"""Export MaskCLIP (CLIP's image tower on its dense path, and its text tower) to ONNX.

UniFField's machines cannot download weights, so this runs once on a machine with internet
access, in the export environment (``pip install -r contrib/requirements.txt``), and the files
are copied to where UniFField runs::

    python contrib/export_maskclip_onnx.py --model ViT-B-16 --pretrained openai \\
        --image-size 224 224 --out models/maskclip
    uniffield fuse ... teacher=maskclip_onnx teacher.path=models/maskclip/maskclip.onnx
    uniffield query "a red mug" field=... text_encoder=onnx_clip_text \\
        text_encoder.path=models/maskclip/maskclip_text.onnx

Written to ``--out``:

- ``maskclip.onnx``: ``image (1, 3, H, W)`` float32, CLIP-normalised, to ``features (1, E, H/p,
  W/p)``: MaskCLIP's dense path (Zhou et al., ECCV 2022). The patch tokens go through every block
  but the last as usual; in the last block only the value path is kept, ``out_proj(v(ln_1(x)))``
  (no query-key attention, so each token keeps its own content instead of the image's global
  summary; no residual and no MLP); the class token is dropped; then the final norm ``ln_post``
  and the projection ``proj`` into the joint image-text space, as for CLIP's pooled embedding.
  The positional embedding is resized (bicubic) to the ``--image-size`` patch grid once, here.
- ``maskclip_text.onnx``: ``tokens (N, 77)`` int64 to ``embedding (N, E)``: CLIP's text tower
  (``encode_text``, not normalised).
- ``tokenizer.json``: the text tower's tokenizer (CLIP's byte-level BPE) for Hugging Face
  ``tokenizers``, checked here against open_clip's tokenizer on probe texts.
- ``maskclip.json`` / ``maskclip_text.json``: metadata UniFField reads (embedding space, sizes,
  normalisation, the other files' names).
- ``maskclip_check.npz``: a probe image and text with the PyTorch outputs, to check the ONNX
  files elsewhere (UniFField's tests do).

Every ONNX file is checked against the PyTorch path it came from on a probe input (max absolute
difference <= 1e-4) before the script succeeds. ``--pretrained none`` builds the architecture
with random weights (what the tests here do); ``--tiny`` a small CLIP of the same kind.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from onnx_export_common import (  # noqa: E402
    atomic_write_bytes,
    check,
    export,
    export_parser,
    onnx_run,
    save_check,
    write_json,
)

CLIP_MEAN = [0.48145466, 0.4578275, 0.40821073]
CLIP_STD = [0.26862954, 0.26130258, 0.27577711]
PROBE_TEXTS = [
    "a photo of a chair.",
    "bottle on the shelf",
    "Something to SIT on!",
    "ca\u00eff\u00e9",
]


def resized_positional_embedding(visual: nn.Module, grid: tuple[int, int]) -> torch.Tensor:
    """The tower's positional embedding ``(1 + g*g, D)`` for a ``grid`` of patches: the class
    token's row as it is, the patch rows resized bicubically."""
    pos = visual.positional_embedding.detach()
    cls_pos, patch_pos = pos[:1], pos[1:]
    g = int(round(patch_pos.shape[0] ** 0.5))
    if (g, g) == tuple(grid):
        return pos.clone()
    patch_pos = patch_pos.reshape(1, g, g, -1).permute(0, 3, 1, 2)
    patch_pos = F.interpolate(patch_pos, size=grid, mode="bicubic", align_corners=False)
    return torch.cat([cls_pos, patch_pos.permute(0, 2, 3, 1).reshape(-1, pos.shape[1])])


class MaskClipDense(nn.Module):
    """MaskCLIP's dense path of an open_clip ``VisionTransformer`` at a fixed image size."""

    def __init__(self, visual: nn.Module, image_size: tuple[int, int]) -> None:
        super().__init__()
        patch = visual.conv1.kernel_size
        if image_size[0] % patch[0] or image_size[1] % patch[1]:
            raise SystemExit(f"--image-size {image_size} must be a multiple of the patch {patch}")
        if getattr(visual, "attn_pool", None) is not None or visual.proj is None:
            raise SystemExit("MaskCLIP's dense path needs a ViT with token pooling and a proj")
        self.visual = visual
        self.grid = (image_size[0] // patch[0], image_size[1] // patch[1])
        self.register_buffer("pos", resized_positional_embedding(visual, self.grid))

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        v = self.visual
        x = v.conv1(image)  # (B, D, gh, gw)
        x = x.flatten(2).transpose(1, 2)  # (B, N, D)
        cls = v.class_embedding.to(x.dtype).expand(x.shape[0], 1, -1)
        x = torch.cat([cls, x], dim=1) + self.pos.to(x.dtype)
        x = v.ln_pre(x)
        blocks = v.transformer.resblocks
        for blk in blocks[:-1]:
            x = blk(x)
        last = blocks[-1]
        y = last.ln_1(x)
        attn = last.attn
        width = y.shape[-1]
        if getattr(attn, "in_proj_weight", None) is not None:
            w_v = attn.in_proj_weight[2 * width :]
        else:
            w_v = attn.v_proj_weight
        b_v = attn.in_proj_bias[2 * width :] if attn.in_proj_bias is not None else None
        values = F.linear(y, w_v, b_v)
        values = attn.out_proj(getattr(attn, "ln_inner", nn.Identity())(values))
        tokens = v.ln_post(values[:, 1:])  # the class token dropped
        feats = tokens @ v.proj  # (B, N, E)
        return feats.transpose(1, 2).reshape(x.shape[0], -1, *self.grid)


class TextTower(nn.Module):
    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.model.encode_text(tokens, normalize=False)


def build_model(args: argparse.Namespace) -> tuple[nn.Module, str]:
    """The CLIP model and its embedding space's name."""
    import open_clip

    torch.manual_seed(args.seed)
    if args.tiny:
        from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg

        model = CLIP(
            embed_dim=32,
            vision_cfg=CLIPVisionCfg(
                layers=2, width=64, head_width=32, patch_size=16, image_size=64
            ),
            text_cfg=CLIPTextCfg(context_length=77, vocab_size=49408, width=64, heads=2, layers=2),
        )
        return model.eval(), f"clip-tiny-random{args.seed}"
    pretrained = None if args.pretrained in ("none", "") else args.pretrained
    model = open_clip.create_model(args.model, pretrained=pretrained)
    base = "clip-" + args.model.lower().replace("-", "").replace("vit", "vit-")
    space = args.space or (
        base if pretrained == "openai" else f"{base}-{pretrained or f'random{args.seed}'}"
    )
    return model.eval(), space


def write_tokenizer(out: Path, texts: list[str]) -> Path:
    """CLIP's tokenizer as a ``tokenizers`` file, checked against open_clip's on ``texts``."""
    from open_clip.tokenizer import SimpleTokenizer
    from tokenizers import Tokenizer
    from transformers import CLIPTokenizerFast

    simple = SimpleTokenizer()
    names = {"<start_of_text>": "<|startoftext|>", "<end_of_text>": "<|endoftext|>"}
    vocab = {names.get(k, k): v for k, v in simple.encoder.items()}
    merges = sorted(simple.bpe_ranks, key=simple.bpe_ranks.__getitem__)
    try:  # transformers >= 5 takes the vocabulary and merges themselves
        fast = CLIPTokenizerFast(vocab=vocab, merges=merges)
    except TypeError:  # older: files
        with tempfile.TemporaryDirectory() as tmp:
            vf, mf = Path(tmp) / "vocab.json", Path(tmp) / "merges.txt"
            vf.write_text(json.dumps(vocab))
            mf.write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
            fast = CLIPTokenizerFast(vocab_file=str(vf), merges_file=str(mf))
    path = out / "tokenizer.json"
    with tempfile.TemporaryDirectory(dir=out) as tmp:
        fast.backend_tokenizer.save(str(Path(tmp) / "tokenizer.json"))
        atomic_write_bytes(path, (Path(tmp) / "tokenizer.json").read_bytes())
    tok = Tokenizer.from_file(str(path))
    ref = simple(texts).numpy()
    for text, row in zip(texts, ref, strict=True):
        ids = tok.encode(text).ids
        want = [int(i) for i in row if i != 0]
        if ids != want:
            raise SystemExit(
                f"tokenizer.json differs from open_clip's on {text!r}: {ids} != {want}"
            )
    print(f"tokenizer.json: matches open_clip's tokenizer on {len(texts)} probe texts")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = export_parser(__doc__ or "", "maskclip")
    ap.add_argument("--model", default="ViT-B-16", help="open_clip model name (default ViT-B-16)")
    ap.add_argument("--pretrained", default="openai", help="open_clip weights tag; none: random")
    ap.add_argument("--tiny", action="store_true", help="a small random CLIP of the same kind")
    args = ap.parse_args(argv)

    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    model, space = build_model(args)
    size = (int(args.image_size[0]), int(args.image_size[1]))
    dense = MaskClipDense(model.visual, size).eval()
    rng = np.random.default_rng(args.seed)
    probe = rng.normal(size=(1, 3, *size)).astype(np.float32)
    with torch.no_grad():
        ref = dense(torch.from_numpy(probe)).numpy()
    image_path = out / f"{args.name}.onnx"
    export(dense, torch.from_numpy(probe), image_path, "image", "features", opset=args.opset)
    check(image_path.name, ref, onnx_run(image_path, probe))

    import open_clip

    tokenizer = open_clip.get_tokenizer("ViT-B-16")
    tokens = tokenizer(PROBE_TEXTS)
    text = TextTower(model).eval()
    with torch.no_grad():
        text_ref = text(tokens).numpy()
    text_path = out / f"{args.name}_text.onnx"
    export(
        text, tokens, text_path, "tokens", "embedding",
        dynamic={"tokens": {0: "N"}, "embedding": {0: "N"}}, opset=args.opset,
    )  # fmt: skip
    check(text_path.name, text_ref, onnx_run(text_path, tokens.numpy()))
    write_tokenizer(out, PROBE_TEXTS)

    common = {
        "uniffield_onnx": 1,
        "space": space,
        "dim": int(ref.shape[1]),
        "architecture": "tiny-clip" if args.tiny else args.model,
        "pretrained": "none" if args.tiny else args.pretrained,
        "seed": args.seed,
    }
    write_json(
        out / f"{args.name}.json",
        {**common, "kind": "image", "dense_path": "maskclip", "input_size": list(size),
         "patch": int(model.visual.conv1.kernel_size[0]), "mean": CLIP_MEAN, "std": CLIP_STD,
         "text_model": text_path.name},
    )  # fmt: skip
    write_json(
        out / f"{args.name}_text.json",
        {**common, "kind": "text", "context_length": int(tokens.shape[1]),
         "tokenizer": "tokenizer.json", "image_model": image_path.name},
    )  # fmt: skip
    save_check(
        out / f"{args.name}_check.npz", image=probe, features=ref[0], tokens=tokens.numpy(),
        texts=np.array(PROBE_TEXTS), embedding=text_ref,
    )  # fmt: skip
    print(f"wrote {image_path}, {text_path}, tokenizer.json and metadata to {out} (space {space})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
