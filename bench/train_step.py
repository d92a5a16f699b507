"""Training step time of an experiment (default ``synthetic_small``) and data loading's share.

Builds the same module and data module ``uniffield train`` builds, then times, per step, drawing
one sample (scene generation is cached, so this is frame reading, the crop, the ground-truth
TSDF and the teacher's target features) and the optimisation step (forward: encoder,
back-projection, depth fusion, refiner, rendering the target rays; backward; Adam). Prints one
JSON line per step and a summary with the medians and ``data_share = data / (data + step)``.

Usage::

    python bench/train_step.py [--experiment synthetic_small] [--steps 20] [--warmup 3] \
        [--threads N] [overrides ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch


def compose(experiment: str, overrides: list[str]):
    from hydra import compose as hydra_compose
    from hydra import initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="uniffield.conf", version_base="1.3"):
        return hydra_compose(
            "train", overrides=[f"experiment={experiment}", "out=runs/bench-train-step", *overrides]
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", default="synthetic_small")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("overrides", nargs="*", help="Hydra overrides, e.g. data.n_rays=512")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    from omegaconf import OmegaConf

    from uniffield import plugins
    from uniffield.training.datamodule import SceneDataModule
    from uniffield.training.module import UniFFieldModule, _unbatch

    cfg = compose(args.experiment, args.overrides)
    config = OmegaConf.to_container(cfg, resolve=True)
    config.pop("hydra", None)
    torch.manual_seed(int(cfg.seed))
    teacher = plugins.registries().build("teacher", cfg.teacher)
    module = UniFFieldModule(config, int(teacher.dim) if teacher is not None else 0)
    data = SceneDataModule(
        config["dataset"],
        config["data"],
        teacher,
        float(cfg.model.truncation),
        int(getattr(module.model.refiner, "multiple_of", 1)),
        int(cfg.seed),
    )
    loader = data.train_dataloader()
    opt = module.configure_optimizers()
    module.train()
    rows = []
    it = iter(loader)
    for step in range(args.warmup + args.steps):
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        t1 = time.perf_counter()
        g = torch.Generator().manual_seed(step)
        stats = module.scene_losses(_unbatch(batch), g)
        if stats["loss"].requires_grad:
            opt.zero_grad(set_to_none=True)
            stats["loss"].backward()
            opt.step()
        t2 = time.perf_counter()
        row = {"step": step, "data_s": t1 - t0, "step_s": t2 - t1, "warmup": step < args.warmup}
        print(json.dumps({k: round(v, 4) if isinstance(v, float) else v for k, v in row.items()}))
        if step >= args.warmup:
            rows.append(row)
    data_s = statistics.median(r["data_s"] for r in rows)
    step_s = statistics.median(r["step_s"] for r in rows)
    total = statistics.median(r["data_s"] + r["step_s"] for r in rows)
    print(
        json.dumps(
            {
                "summary": "median",
                "experiment": args.experiment,
                "steps": len(rows),
                "threads": torch.get_num_threads(),
                "total_s": round(total, 4),
                "data_s": round(data_s, 4),
                "step_s": round(step_s, 4),
                "data_share": round(data_s / (data_s + step_s), 4),
            }
        )
    )


if __name__ == "__main__":
    main()
