"""Every option of every config group composes and instantiates (lightning-hydra-template style)."""

from __future__ import annotations

import pytest
import torch
from hydra.core.global_hydra import GlobalHydra

from uniffield import plugins
from uniffield.registry import KINDS
from uniffield.types import VoxelGrid

GROUPS = [*KINDS, "experiment", "trainer", "debug"]


#: Arguments some kinds receive at run time rather than from their config.
RUNTIME_ARGS = {
    "backend": {"grid": VoxelGrid((0, 0, 0), 0.1, (8, 8, 8)), "device": "cpu"},
    "refiner": {"in_channels": 8},
    "head": {"in_dim": 16, "feature_dim": 8},
}


def _export(layout: str, tmp_path) -> str:
    """A tiny synthetic scene written in ``layout``, for readers that need a folder."""
    from uniffield.data.export import LAYOUTS, export_scene
    from uniffield.data.synthetic import SyntheticScene

    assert layout in LAYOUTS, f"dataset option {layout!r} has no exporter to test it with"
    scene = SyntheticScene("test", 0, num_frames=2, width=64, height=48, root=tmp_path / "syn")
    return str(export_scene(scene, tmp_path / layout, layout))


def _options(compose, group: str) -> list[str]:
    compose("fuse")  # initialise the search path, plugins included
    return sorted(GlobalHydra.instance().config_loader().get_group_options(group))


def test_every_group_has_options(compose) -> None:
    for group in GROUPS:
        assert _options(compose, group), f"config group {group!r} has no options"


@pytest.mark.parametrize("kind", KINDS)
def test_every_component_option_instantiates(compose, kind: str, tmp_path) -> None:
    regs = plugins.registries()
    for option in _options(compose, kind):
        overrides = [f"{kind}={option}"]
        if kind == "dataset" and option not in ("synthetic", "synthetic_floor"):
            overrides.append(f"dataset.root={_export(option, tmp_path)}")
        if kind == "dataset" and option == "synthetic":
            overrides += ["dataset.num_frames=2", "dataset.width=64", "dataset.height=48"]
        if kind == "dataset" and option == "synthetic_floor":  # generated, nothing to export
            overrides += ["dataset.rooms=2", "dataset.size=[8.0,4.0]", "dataset.num_frames=2"]
            overrides += ["dataset.width=64", "dataset.height=48"]
        cfg = (
            compose("fuse", overrides)
            if kind in ("dataset", "backend", "renderer", "uncertainty")
            else compose("fuse", [f"+{kind}={option}"])
        )
        extra = RUNTIME_ARGS.get(kind, {})
        obj = regs.build(kind, cfg[kind], **extra)
        assert cfg[kind].name in regs[kind]
        if cfg[kind].name != "none":
            assert obj is not None, f"{kind}={option} built None"
        else:
            assert obj is None
        if kind == "dataset":
            assert len(obj) >= 1
            frame = obj.get_frame(0)
            assert frame.depth.dtype.name == "float32"
        if kind == "encoder" and obj is not None:
            out = obj(torch.rand(1, 3, 32, 48))
            assert out.shape == (1, obj.out_channels, 32 // obj.stride, 48 // obj.stride)


#: Experiments of ``uniffield train``; the others are experiments of ``uniffield fuse``.
TRAIN_EXPERIMENTS = {"synthetic_small", "scannet_paper", "real_mixed_4cm"}


def test_experiments_and_debug_compose(compose) -> None:
    for exp in _options(compose, "experiment"):
        primary = "train" if exp in TRAIN_EXPERIMENTS else "fuse"
        cfg = compose(primary, [f"experiment={exp}"])
        assert cfg.dataset.name
    paper = compose("train", ["experiment=scannet_paper"])
    assert paper.data.voxel_size == 0.04 and list(paper.data.crop) == [240, 240, 96]
    assert paper.teacher.name == "maskclip_onnx" and paper.teacher.dim == 512
    assert paper.trainer.strategy == "ddp" and paper.dataset.name == "scannet"
    small = compose("train", ["experiment=synthetic_small"])
    assert small.refiner.dropout > 0 and small.data.scene_overrides.noise is True
    cfg = compose("fuse", ["debug=fast"])
    assert cfg.max_frames == 8 and cfg.grid.voxel_size == 0.08
    noisy = compose("fuse", ["experiment=synthetic_noisy"])
    assert noisy.dataset.noise is True


@pytest.mark.parametrize("option", ["cpu", "gpu", "ddp", "ddp_cpu"])
def test_trainer_options_instantiate(compose, option: str, tmp_path) -> None:
    import lightning

    cfg = compose("fuse", [f"+trainer={option}"])
    kwargs = dict(cfg.trainer)
    if kwargs["accelerator"] == "gpu" and not torch.cuda.is_available():
        pytest.skip("GPU trainer configs need CUDA")
    trainer = lightning.Trainer(
        **kwargs,
        default_root_dir=str(tmp_path),
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
    )
    assert trainer.max_steps == kwargs["max_steps"]


def test_demo_extends_fuse(compose) -> None:
    cfg = compose("demo")
    assert cfg.dataset.name == "synthetic" and cfg.dataset.split == "test"
    # the held-out views are the demo's novel views, beside classical fusion
    assert cfg.eval.panels >= 1 and cfg.eval.baseline
    assert cfg.demo.reference_every >= 2 and cfg.demo.holdout_every >= 2


def test_plugin_option_composes(compose) -> None:
    cfg = compose("fuse", ["backend=example"])
    assert cfg.backend.name == "example"
