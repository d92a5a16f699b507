"""Lightning training of the UniFField model: render target rays, distil the teacher, fit the TSDF.

Per step and scene: the reference frames build ``V_psi``; ``n_rays`` random pixels of each target
frame are volume-rendered; the colour, feature and TSDF losses (the last at the ray samples,
against the ground-truth TSDF) go through the uncertainty method with their log-variances.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor

from uniffield.errors import ConfigError
from uniffield.model import UniFFieldModel, build_model
from uniffield.training.data import grid_of
from uniffield.training.losses import feature_loss, rgb_loss, tsdf_loss
from uniffield.types import Camera, VoxelGrid


def _unbatch(batch: dict[str, Tensor]) -> dict[str, Tensor]:
    """Samples come one scene per batch; drop the loader's batch dimension."""
    return {k: v[0] if v.ndim > 0 and v.shape[0] == 1 else v for k, v in batch.items()}


def sample_image(image: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples ``(N, C)`` of a ``(C, h, w)`` map covering an image, at normalised
    coordinates ``(N, 2)`` (:func:`normalized_pixels`)."""
    g = uv.to(image.dtype)[None, None]
    return F.grid_sample(
        image[None], g, mode="bilinear", padding_mode="border", align_corners=False
    )[0, :, 0].T


def normalized_pixels(pixels: Tensor, size: tuple[int, int]) -> Tensor:
    """Pixel coordinates ``(N, 2)`` of a ``(W, H)`` image as ``grid_sample`` coordinates."""
    w, h = size
    return torch.stack([2 * (pixels[:, 0] + 0.5) / w - 1, 2 * (pixels[:, 1] + 0.5) / h - 1], -1)


def feature_target(s: dict[str, Tensor], t: int) -> bool:
    """Whether target ``t`` of sample ``s`` has teacher features to distil.

    Real scans without labels have none (``tgt_feature_valid`` false, zero channels): their
    feature term is left out altogether, not computed against a made-up target, so it adds
    exactly 0 to the loss and the feature head and its log-variance (the heteroscedastic
    ``0.5 u`` term included) get no gradient from them.
    """
    if s["tgt_feature"].shape[1] == 0:
        return False
    valid = s.get("tgt_feature_valid")
    return valid is None or bool(valid.reshape(-1)[t])


def gt_tsdf_at(
    points: Tensor, gt: Tensor, observed: Tensor, grid: VoxelGrid
) -> tuple[Tensor, Tensor]:
    """Ground-truth TSDF at world points ``(..., 3)`` (trilinear) and where it is known."""
    from uniffield.networks.sampling import sample_volume

    lower = torch.as_tensor(grid.lower, dtype=points.dtype, device=points.device)
    idx = ((points.reshape(-1, 3) - lower) / grid.voxel_size - 0.5)[None]
    s = sample_volume(gt[None, None].to(points.dtype), idx)
    obs = sample_volume(observed[None, None].to(points.dtype), idx, padding_mode="border")
    known = s.valid[0] & (obs.values[0, :, 0] > 0.999)
    shape = points.shape[:-1]
    return s.values[0, :, 0].reshape(shape), known.reshape(shape)


def voxel_samples(
    gt: Tensor, observed: Tensor, grid: VoxelGrid, n: int, generator: torch.Generator | None
) -> Tensor | None:
    """``n`` random world points in observed voxels (jittered within the voxel), half of them in
    voxels within the truncation band (``|tsdf| < 1``), for the voxel TSDF loss; ``None`` when
    nothing is observed."""
    flat_obs = observed.reshape(-1)
    if not bool(flat_obs.any()):
        return None
    band = flat_obs & (gt.reshape(-1).abs() < 0.999)
    pools = [p for p in (band.nonzero()[:, 0], flat_obs.nonzero()[:, 0]) if len(p)]
    picks = []
    for i, pool in enumerate(pools):
        k = n // len(pools) if i < len(pools) - 1 else n - (n // len(pools)) * (len(pools) - 1)
        j = torch.randint(len(pool), (k,), generator=generator)
        picks.append(pool[j.to(pool.device)])
    flat = torch.cat(picks)
    dims = grid.dims
    ijk = torch.stack(
        [flat // (dims[1] * dims[2]), (flat // dims[2]) % dims[1], flat % dims[2]], dim=-1
    ).float()
    jitter = torch.rand(ijk.shape, generator=generator).to(ijk.device) - 0.5
    lower = torch.as_tensor(grid.lower, dtype=torch.float32, device=ijk.device)
    return lower + (ijk + 0.5 + jitter) * grid.voxel_size


def _related(name: str, prefix: str) -> bool:
    """Whether module ``name`` is ``prefix``, inside it, or holds it."""
    return name == prefix or name.startswith(prefix + ".") or prefix.startswith(name + ".")


def freeze_except(model: torch.nn.Module, trainable: Any) -> list[str] | None:
    """Freeze every parameter of ``model`` outside the module prefixes ``trainable``
    (``optim.trainable``: e.g. ``[heads.feature]`` fine-tunes the feature head alone and leaves
    the colour and TSDF outputs exactly as they were); ``None``: all train. Returns the
    prefixes.

    Raises:
        ConfigError: a prefix that names no parameter.
    """
    if trainable is None:
        return None
    prefixes = [str(t) for t in ([trainable] if isinstance(trainable, str) else trainable)]
    names = [n for n, _ in model.named_parameters()]
    for t in prefixes:
        if not any(n == t or n.startswith(t + ".") for n in names):
            tops = sorted({n.rsplit(".", 2)[0] for n in names})
            raise ConfigError(f"optim.trainable: {t!r} names no parameter; modules: {tops}")
    for n, p in model.named_parameters():
        p.requires_grad_(any(n == t or n.startswith(t + ".") for t in prefixes))
    return prefixes


class UniFFieldModule(L.LightningModule):
    """The model, its losses and optimiser, built from a plain training config.

    Args:
        config: the composed training config as a plain dict (``encoder``, ``refiner``,
            ``head``, ``renderer``, ``uncertainty`` groups; ``model``, ``loss``, ``optim``,
            ``data`` keys); saved in every checkpoint.
        feature_dim: the teacher's feature channels (0: no semantic branch).
    """

    def __init__(self, config: dict[str, Any], feature_dim: int = 0) -> None:
        super().__init__()
        self.save_hyperparameters()
        from uniffield import plugins
        from uniffield.uncertainty.heteroscedastic import PlainLoss

        self.config = config
        self.model: UniFFieldModel = build_model(config, feature_dim)
        unc = plugins.registries().build("uncertainty", config["uncertainty"])
        self.uncertainty = unc if unc is not None else PlainLoss()
        self.weights = {k: float(v) for k, v in config["loss"].items()}
        self.n_rays = int(config["data"]["n_rays"])
        self.n_voxel_samples = int(self.weights.pop("tsdf_voxel_samples", 0))
        self.real_samples = 0  # real-scan training samples seen (this rank), logged
        self.trainable = freeze_except(self.model, config.get("optim", {}).get("trainable"))
        self.train()  # the frozen parts in eval mode from the start

    def on_train_start(self) -> None:
        """Lightning (2.2 on) keeps the modes the modules have when fitting starts instead of
        calling ``train()``: put the frozen parts back in eval mode here, or their batch-norm
        statistics would follow the fine-tuning data (and change what they compute)."""
        self.train()

    def configure_optimizers(self) -> Any:
        o = self.config["optim"]
        params = [p for p in self.parameters() if p.requires_grad]
        return torch.optim.Adam(
            params, lr=float(o["lr"]), weight_decay=float(o.get("weight_decay", 0.0))
        )

    def train(self, mode: bool = True) -> UniFFieldModule:
        """As ``nn.Module.train``, but the frozen parts (``optim.trainable``) stay in eval mode,
        so their dropout and batch-norm statistics do not change what they compute."""
        super().train(mode)
        if mode and self.trainable is not None:
            for name, mod in self.model.named_modules():
                if name and not any(_related(name, t) for t in self.trainable):
                    mod.eval()
        return self

    # ---------------------------------------------------------------- one scene
    def scene_losses(
        self, s: dict[str, Tensor], generator: torch.Generator | None
    ) -> dict[str, Tensor]:
        """Losses and metrics of one sample (see :data:`uniffield.training.data.SAMPLE_KEYS`)."""
        from uniffield.rendering.rays import camera_rays_torch, sample_pixels
        from uniffield.rendering.volsdf import composite_log_variance

        grid = grid_of(s)
        v_psi = self.model(s["ref_rgb"], s["ref_depth"], s["ref_K"], s["ref_pose"], grid)
        field = self.model.field(v_psi, grid)
        trunc_m = self.model.truncation * grid.voxel_size
        acc: dict[str, list[Tensor]] = {}
        _, _, h, w = s["tgt_rgb"].shape
        for t in range(s["tgt_rgb"].shape[0]):
            cam = Camera(
                s["tgt_K"][t].double().cpu().numpy(), w, h, s["tgt_pose"][t].double().cpu().numpy()
            )
            px = sample_pixels(h, w, self.n_rays, generator, device=self.device)
            rays = camera_rays_torch(cam, pixels=px, device=self.device)
            z = s["tgt_depth"][t][px[:, 1], px[:, 0]]
            hit_t = torch.where(z > 0, z / rays.z_scale, torch.zeros_like(z))
            surf = rays.origins + rays.directions * hit_t[:, None]
            _, inside = gt_tsdf_at(surf, s["gt_tsdf"], s["gt_observed"], grid)
            keep = inside & (z > 0)  # supervise rays whose surface lies in this (cropped) grid
            if not keep.any():
                continue
            out = self.model.renderer.render_rays(
                field,
                rays.origins[keep],
                rays.directions[keep],
                surface_t=hit_t[keep],
                truncation=trunc_m,
                generator=generator,
            )
            target = s["tgt_rgb"][t][:, px[keep, 1], px[keep, 0]].T
            l_rgb = rgb_loss(out["rgb"], target)
            acc.setdefault("rgb", []).append(self.uncertainty.loss(l_rgb, out.get("u_rgb")))
            acc.setdefault("mse", []).append(((out["rgb"] - target) ** 2).mean())
            if self.model.feature_dim and feature_target(s, t):
                ft = sample_image(s["tgt_feature"][t], normalized_pixels(px[keep], (w, h)))
                l_f = feature_loss(out["feature"], ft)
                acc.setdefault("feature", []).append(
                    self.uncertainty.loss(l_f, out.get("u_feature"))
                )
                acc.setdefault("cos_dist", []).append(l_f.mean())
            gt, known = gt_tsdf_at(out["points"], s["gt_tsdf"], s["gt_observed"], grid)
            if known.any():
                l_t = tsdf_loss(out["sample_tsdf"][known][:, None], gt[known][:, None])
                lv = out.get("sample_tsdf_logvar")
                acc.setdefault("tsdf", []).append(
                    self.uncertainty.loss(l_t, None if lv is None else lv[known][:, None])
                )
                acc.setdefault("tsdf_l1", []).append(l_t.mean())
            if self.weights.get("depth", 0.0) > 0 and "sample_tsdf_logvar" in out:
                # the rendered u_tsdf against the ray's depth error, in truncations: trains
                # what the TSDF's variance says about a pixel's depth; the depth and the
                # compositing weights are detached, so this term moves the log-variances alone
                d = out["depth"].detach() / out["opacity"].detach().clamp(min=1e-3)
                l_d = ((d - hit_t[keep]).abs() / trunc_m).reshape(-1, 1)
                u_d = composite_log_variance(
                    out["weights"].detach(),
                    out["sample_tsdf_logvar"][..., None],
                    getattr(self.model.renderer, "logvar_mode", "logvar"),
                )
                acc.setdefault("depth", []).append(self.uncertainty.loss(l_d, u_d))
                acc.setdefault("depth_l1", []).append(l_d.mean())
        if self.n_voxel_samples and self.weights.get("tsdf_voxels", 0.0) > 0:
            pts = voxel_samples(
                s["gt_tsdf"], s["gt_observed"], grid, self.n_voxel_samples, generator
            )
            if pts is not None:
                gt, known = gt_tsdf_at(pts, s["gt_tsdf"], s["gt_observed"], grid)
                out = field(pts[known])
                l_v = tsdf_loss(out["tsdf"], gt[known][:, None])
                acc["tsdf_voxels"] = [self.uncertainty.loss(l_v, out.get("tsdf_logvar"))]
                acc["tsdf_voxels_l1"] = [l_v.mean()]
        stats = {k: torch.stack(v).mean() for k, v in acc.items()}
        losses = ("rgb", "feature", "tsdf", "tsdf_voxels", "depth")
        total = sum(
            (self.weights.get(k, 0.0) * stats[k] for k in losses if k in stats),
            torch.zeros((), device=self.device),
        )
        stats["loss"] = total
        if "mse" in stats:
            stats["psnr"] = -10.0 * torch.log10(stats["mse"].clamp(min=1e-10))
        return stats

    def training_step(self, batch: dict[str, Tensor], batch_idx: int) -> Tensor | None:
        g = torch.Generator(device="cpu").manual_seed(int(self.global_step) * 7919 + batch_idx)
        stats = self.scene_losses(_unbatch(batch), g)
        if not stats["loss"].requires_grad:  # no target ray hit this sample's crop
            return None
        real = bool(batch["real"].any()) if "real" in batch else False
        self.real_samples += int(real)
        logged = {f"train/{k}": v.detach() for k, v in stats.items()}
        logged["train/real"] = torch.tensor(float(real))
        logged["train/real_samples"] = torch.tensor(float(self.real_samples))
        self.log_dict(logged, prog_bar=False, batch_size=1)
        self.log("loss", stats["loss"].detach(), prog_bar=True, batch_size=1, logger=False)
        return stats["loss"]

    def validation_step(self, batch: dict[str, Tensor], batch_idx: int) -> None:
        g = torch.Generator(device="cpu").manual_seed(1000 + batch_idx)
        stats = self.scene_losses(_unbatch(batch), g)
        names = {
            "psnr": "val/psnr",
            "tsdf_l1": "val/tsdf_l1",
            "tsdf_voxels_l1": "val/tsdf_voxels_l1",
            "depth": "val/depth_nll",
            "cos_dist": "val/feature_cos_dist",
            "loss": "val/loss",
        }
        logged = {names[k]: v for k, v in stats.items() if k in names}
        self.log_dict(logged, batch_size=1, sync_dist=True)
        if "real" in batch and bool(batch["real"].any()):  # the real scans' share, on its own
            # not synchronised: under DDP only some ranks may hold real samples (rank 0's mean)
            real = {f"val/real_{n[4:]}": v for n, v in logged.items()}
            self.log_dict(real, batch_size=1, sync_dist=False)

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["real_samples"] = self.real_samples

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.real_samples = int(checkpoint.get("real_samples", 0))


def checkpoint_config_diff(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """The settings (``group.key``) in which two configs differ (for clear checkpoint errors)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k, "<missing>"), b.get(k, "<missing>")
        if isinstance(va, dict) and isinstance(vb, dict):
            out += checkpoint_config_diff(va, vb, f"{prefix}{k}.")
        elif va != vb and not (
            isinstance(va, float) and isinstance(vb, float) and math.isclose(va, vb)
        ):
            out.append(f"{prefix}{k}: {va!r} != {vb!r}")
    return out
