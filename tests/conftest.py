"""Shared fixtures: Hydra composition with CPU overrides, the shared real data, temp caches."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from hypothesis import settings

# Wall-clock deadlines make property tests flaky on busy machines; we test behaviour, not speed.
settings.register_profile("uniffield", deadline=None)
settings.load_profile("uniffield")

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """``$UNIFFIELD_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("UNIFFIELD_SHARED_DATA")
    return Path(env) if env else REPO.parent / "shared" / "data"


SEVENSCENES = shared_data_dir() / "7scenes-redkitchen"
needs_7scenes = pytest.mark.skipif(
    not (SEVENSCENES / "frame-000000.pose.txt").exists(),
    reason=f"real 7-Scenes data not found at {SEVENSCENES} (set UNIFFIELD_SHARED_DATA)",
)


@pytest.fixture(autouse=True)
def _isolated_cache(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Generated scenes go to one cache per test session, never to the user's cache."""
    monkeypatch.setenv("UNIFFIELD_CACHE", str(tmp_path_factory.getbasetemp() / "cache"))


@pytest.fixture
def compose(tmp_path: Path) -> Iterator:
    """``compose(config_name, overrides)`` -> DictConfig, with ``out`` in ``tmp_path``."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    from uniffield import plugins

    searchpath = plugins.report().searchpath
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="uniffield.conf", version_base="1.3"):

        def _compose(name: str = "fuse", overrides: list[str] | None = None):
            extra = [f"out={tmp_path / 'run'}", "progress=false"]
            if searchpath:
                extra.append("hydra.searchpath=[" + ",".join(searchpath) + "]")
            return hydra_compose(name, overrides=[*(overrides or []), *extra])

        yield _compose
    GlobalHydra.instance().clear()


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """One torch thread for a module (``pytestmark = pytest.mark.usefixtures("one_thread")``):
    small 3D convolutions and many small tensor ops gain little from threads and lose a lot on
    a busy machine."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def scene(tmp_path_factory: pytest.TempPathFactory):
    """A small synthetic test scene (8 frames of 160x120) with exact poses and geometry, rendered
    once per test session; readers' round-trip tests export it to their layouts."""
    from uniffield.data.synthetic import SyntheticScene

    root = tmp_path_factory.mktemp("synthetic")
    return SyntheticScene("test", 0, num_frames=8, width=160, height=120, root=root)


#: A tiny model: guidance prior, two indicator groups, a depth-1 U-Net (radius 9, multiple 2),
#: a 4-d feature head, and a 2.5 m depth range so that one frame sees part of the grid.
TINY = {
    "encoder": {"name": "cnn_small", "out_channels": 8, "stride": 4, "width": 8, "weights": None},
    "refiner": {
        "name": "unet3d",
        "out_channels": 8,
        "base_channels": 4,
        "depth": 1,
        "dropout": 0.1,
        "norm": "batch",
        "upsample": "trilinear",
        "weights": None,
    },
    "head": {"name": "mlp", "hidden": 16, "layers": 2, "feature_output": "none"},
    "renderer": {"name": "volsdf", "n_stratified": 16, "n_surface": 8, "far": 6.0},
    "model": {
        "depth_guidance": True,
        "guidance_prior": True,
        "truncation": 3.0,
        "depth_min": 0.1,
        "depth_max": 2.5,
        "indicator_groups": 2,
        "unobserved_tsdf": 0.5,  # both "no depth reached" values, so both paths are exercised
        "occluded_tsdf": -1.0,
    },
    "data": {"voxel_size": 0.12},
}


@pytest.fixture(scope="module")
def scene40():
    """A 40-frame synthetic test scene (160x120, depth noise)."""
    from uniffield.data.synthetic import SyntheticScene

    return SyntheticScene("test", 0, num_frames=40, width=160, height=120, noise=True)


@pytest.fixture(scope="module")
def tiny_model():
    """:data:`TINY` with seeded weights and non-trivial batch-norm statistics."""
    from uniffield.model import build_model

    torch.manual_seed(0)
    model = build_model(TINY, 4).eval()
    with torch.no_grad():  # non-trivial batch-norm statistics (eval mode uses them)
        for m in model.refiner.modules():
            if isinstance(m, torch.nn.BatchNorm3d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
    return model
