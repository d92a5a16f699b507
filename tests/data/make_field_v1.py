"""How ``field_v1.uff`` and ``field_v1.json`` were made: at commit 44c0312 (the last writer of
format version 1, channel-major statistics), from the repository root,
``python tests/data/make_field_v1.py``. Run with today's code it writes the current version."""

import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, "tests")
from conftest import TINY  # noqa: E402

from uniffield.data.synthetic import SyntheticScene  # noqa: E402
from uniffield.field import FeatureField  # noqa: E402
from uniffield.model import build_model  # noqa: E402
from uniffield.types import VoxelGrid  # noqa: E402


def main() -> None:
    cfg = copy.deepcopy(TINY)
    cfg["model"]["indicator_groups"] = 2
    cfg["model"]["guidance_prior"] = True
    torch.manual_seed(0)
    model = build_model(cfg, 4).eval()
    scene = SyntheticScene("test", 0, num_frames=8, width=64, height=48, noise=True)
    lo, _ = scene.bounds()
    grid = VoxelGrid(tuple(float(v) for v in lo), 0.25, (16, 16, 8))
    field = FeatureField(model, grid, config=cfg)
    for i in range(0, 8, 2):
        field.integrate(scene.get_frame(i))
    field.save("tests/data/field_v1.uff")
    pts = grid.voxel_centers().reshape(-1, 3)[::97][:24]
    q = field.query(pts)
    st = field.statistics
    out = {
        "commit": "44c0312",
        "points": pts.tolist(),
        "query": {k: np.asarray(v).tolist() for k, v in q.items()},
        "count_sum": float(st.count.sum()),
        "mean_sum": float(st.mean.double().sum()),
        "m2_sum": [float(x) for x in st.m2.double().sum(dim=(1, 2, 3))],
        "frames_integrated": field.frames_integrated,
    }
    Path("tests/data/field_v1.json").write_text(json.dumps(out))


if __name__ == "__main__":
    main()
