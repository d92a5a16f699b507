"""Colour from the frames themselves: image-based colour at a rendered surface.

A voxel field's colour is as sharp as its voxels: at 4 cm a voxel covers 6 to 12 pixels of a
Kinect frame at 2 m, so every render of it is a blurred image, and no decoder fed
back-projected, averaged features can put the detail back. The frames that were integrated
still hold it. :class:`ViewColour` keeps them (resized to a working width, within a memory
bound) and, given the surface a render found (its z-depth per pixel), colours each surface point
from the stored frames that see it: the point is projected into the ``views`` frames whose
cameras are nearest the target's, kept where the frame's own depth measurement agrees with the
point's depth (it is visible there, not behind something), and the frames' colours are blended
with weights that fall with the angle between the target's ray and the frame's ray to the point
(unstructured-lumigraph style, Buehler et al. 2001). Pixels no stored frame sees keep the
field's colour.

This is the colour half of what generalisable image-based renderers (IBRNet, ENeRF) do; the
geometry that places the points is the field's. ``docs/field.md`` ("Colour from the views")
gives the measured gain on the real scans and the same colour on the classical mesh's depth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from uniffield.errors import ConfigError, InputError
from uniffield.types import Camera, RGBDFrame
from uniffield.uncertainty.propagation import surface_points

#: Default settings (``uniffield fuse``'s ``model.view_colour``).
DEFAULTS: dict[str, Any] = {
    "views": 8,
    "width": 320,
    "depth_tolerance": 0.1,
    "max_frames": 1000,
    "tsdf_views": 64,
}


#: The blending weight of a frame is ``1 / (angle + ANGLE_EPS)`` (radians): 5 degrees, so that
#: frames within a few degrees of the target's ray count about alike (1 and 20 degrees measured
#: within 0.07 dB of it on the real scans).
ANGLE_EPS = math.radians(5.0)


@dataclass
class _Stored:
    colour_camera: Camera
    depth_camera: Camera
    rgb: Tensor  # (3, h, w) float32 in [0, 1]
    depth: Tensor  # (h_d, w_d) float32 metres, 0: none
    centre: np.ndarray  # (3,)
    forward: np.ndarray  # (3,)


def _resized(camera: Camera, width: int) -> Camera:
    if camera.width <= width:
        return camera
    height = max(1, round(camera.height * width / camera.width))
    return camera.scaled(width, height)


def _area(img: Tensor, size: tuple[int, int]) -> Tensor:
    """``(C, H, W)`` area-resampled to ``size = (h, w)`` (unchanged at its own size)."""
    if tuple(img.shape[1:]) == tuple(size):
        return img
    return torch.nn.functional.interpolate(img[None], size=size, mode="area")[0]


def check_settings(settings: Any) -> dict[str, Any]:
    """The checked ``model.view_colour`` settings (defaults filled in): ``views`` an integer
    ``>= 0`` (0: off), ``width`` an integer ``>= 8``, ``depth_tolerance`` a number in
    ``(0, 1)``, ``max_frames`` an integer ``>= 2``, ``tsdf_views`` an integer ``>= 2``."""
    raw = dict(settings or {})
    unknown = sorted(set(raw) - set(DEFAULTS))
    if unknown:
        raise ConfigError(
            f"model.view_colour: unknown key(s) {unknown}; the keys are {sorted(DEFAULTS)}"
        )
    s = {**DEFAULTS, **{k: v for k, v in raw.items() if v is not None}}
    for key, low in (("views", 0), ("width", 8), ("max_frames", 2), ("tsdf_views", 2)):
        v = s[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            raise ConfigError(f"model.view_colour.{key} must be an integer >= {low}, got {v!r}")
    tol = s["depth_tolerance"]
    if isinstance(tol, bool) or not isinstance(tol, int | float) or not 0.0 < float(tol) < 1.0:
        raise ConfigError(
            "model.view_colour.depth_tolerance must be a number in (0, 1) (the relative depth "
            f"difference at which a frame no longer sees a point), got {tol!r}"
        )
    s["depth_tolerance"] = float(tol)
    return s


class ViewColour:
    """Integrated frames kept to colour rendered surfaces (see the module docstring).

    Args:
        views: frames blended per render (the nearest by camera position and direction).
        width: frames are stored area-resized to at most this width (colour and depth each at
            their own aspect); about ``width * height * 7`` bytes a frame (320 x 240: 0.5 MB).
        depth_tolerance: a frame sees a point where its depth measurement at the point's
            projection is within this fraction of the point's depth in that frame.
        max_frames: at most this many frames are kept; when full, every second one is dropped
            and from then on only every second (fourth, ...) frame is kept, so the frames stay
            spread over the whole stream.
        tsdf_views: frames whose TSDF observations :meth:`tsdf_spread` compares (the nearest
            to the target camera; a render's cost grows with them: about 9 ms a frame for a
            320x240 view on one CPU thread).
        device: where the frames are kept and the blending runs.
    """

    def __init__(
        self,
        views: int = DEFAULTS["views"],
        width: int = DEFAULTS["width"],
        depth_tolerance: float = DEFAULTS["depth_tolerance"],
        max_frames: int = DEFAULTS["max_frames"],
        tsdf_views: int = DEFAULTS["tsdf_views"],
        device: str | torch.device = "cpu",
    ) -> None:
        s = check_settings(
            {
                "views": views,
                "width": width,
                "depth_tolerance": depth_tolerance,
                "max_frames": max_frames,
                "tsdf_views": tsdf_views,
            }
        )
        if s["views"] < 1:
            raise ConfigError("ViewColour: views must be >= 1 (0 turns view colour off)")
        self.views = s["views"]
        self.width = s["width"]
        self.depth_tolerance = s["depth_tolerance"]
        self.max_frames = s["max_frames"]
        self.tsdf_views = s["tsdf_views"]
        self.device = torch.device(device)
        self._frames: list[_Stored] = []
        #: frames offered so far, and the period at which they are kept
        self.seen = 0
        self.keep_every = 1

    def __len__(self) -> int:
        return len(self._frames)

    def __repr__(self) -> str:
        return (
            f"ViewColour(views={self.views}, width={self.width}, frames={len(self)}, "
            f"keep_every={self.keep_every}, {self.memory_bytes / 1e6:.1f} MB)"
        )

    @property
    def memory_bytes(self) -> int:
        return sum(
            f.rgb.numel() * f.rgb.element_size() + f.depth.numel() * f.depth.element_size()
            for f in self._frames
        )

    # ------------------------------------------------------------------ frames in
    def add(self, frame: RGBDFrame) -> None:
        """Keep ``frame`` (a validated frame: :func:`uniffield.fusion.tsdf.check_frame`),
        resized, if the period :attr:`keep_every` takes it."""
        index = self.seen
        self.seen += 1
        if index % self.keep_every:
            return
        ccam, dcam = _resized(frame.color_camera, self.width), _resized(frame.camera, self.width)
        rgb = torch.from_numpy(np.array(frame.rgb, np.uint8)).to(self.device)
        rgb = _area(rgb.permute(2, 0, 1).float() / 255.0, (ccam.height, ccam.width))
        d = np.asarray(frame.depth, np.float32)
        ok = np.isfinite(d) & (d > 0)
        depth = torch.from_numpy(np.where(ok, d, 0.0).astype(np.float32)).to(self.device)
        valid = torch.from_numpy(ok.astype(np.float32)).to(self.device)
        size = (dcam.height, dcam.width)
        frac = _area(valid[None], size)[0]
        mean = _area(depth[None], size)[0] / frac.clamp_min(1e-12)
        depth = torch.where(frac >= 0.5, mean, torch.zeros_like(mean))
        pose = frame.camera.pose
        self._frames.append(
            _Stored(ccam, dcam, rgb.contiguous(), depth, pose[:3, 3].copy(), pose[:3, 2].copy())
        )
        if len(self._frames) > self.max_frames:
            self._frames = self._frames[::2]
            self.keep_every *= 2

    # ------------------------------------------------------------------ colour out
    def nearest(self, camera: Camera, k: int | None = None) -> list[int]:
        """The stored frames nearest ``camera``: by the distance of the camera centres (metres)
        plus half the angle between the optical axes (radians), nearest first."""
        if not self._frames:
            return []
        c, f = camera.pose[:3, 3], camera.pose[:3, 2]
        centres = np.stack([s.centre for s in self._frames])
        forwards = np.stack([s.forward for s in self._frames])
        angle = np.arccos(np.clip(forwards @ f, -1.0, 1.0))
        score = np.linalg.norm(centres - c, axis=1) + 0.5 * angle
        return [int(i) for i in np.argsort(score, kind="stable")[: k or self.views]]

    def paint(
        self, camera: Camera, rgb: np.ndarray, depth: np.ndarray, hit: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A render ``rgb`` ``(H, W, 3)`` with the stored frames' colour at its surface
        (z-``depth`` ``(H, W)`` where ``hit``) wherever a frame sees it.

        Returns:
            the new ``(H, W, 3)`` float32 colour (the render's own where no frame sees the
            surface), ``seen`` ``(H, W)`` bool and the frames' ``spread`` ``(H, W)`` (0 where
            not seen; :meth:`colour`).
        """
        shape = tuple(np.shape(depth))
        out = np.array(rgb, np.float32, copy=True).reshape(-1, 3)
        seen = np.zeros(out.shape[0], bool)
        spread = np.zeros(out.shape[0], np.float32)
        if hit.any() and self._frames:
            colour, weight, var = self.colour(camera, surface_points(depth, hit, camera)[0])
            sel = np.flatnonzero(np.asarray(hit).reshape(-1))  # row-major: surface_points' order
            got = (weight > 0).cpu().numpy()
            out[sel[got]] = colour.cpu().numpy()[got]
            seen[sel[got]] = True
            spread[sel[got]] = var.cpu().numpy()[got]
        return out.reshape(*shape, 3), seen.reshape(shape), spread.reshape(shape)

    @torch.no_grad()
    def colour(self, camera: Camera, points: np.ndarray | Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The blended colour of world ``points`` ``(N, 3)`` seen from ``camera``.

        Returns:
            ``rgb`` ``(N, 3)`` float32 in ``[0, 1]`` (0 where no frame sees the point),
            ``weight`` ``(N,)`` (the sum of the blending weights; 0: no stored frame sees it)
            and ``spread`` ``(N,)``, the weighted variance of the frames' colours about the
            blend (mean over the channels; 0 where one frame or none sees the point).
        """
        pts = self._points(points, "colour")
        n = pts.shape[0]
        acc = torch.zeros(n, 3, dtype=torch.float32, device=self.device)
        wsum = torch.zeros(n, dtype=torch.float32, device=self.device)
        acc2 = torch.zeros(n, 3, dtype=torch.float32, device=self.device)
        if n == 0:
            return acc, wsum, wsum.clone()
        target = torch.as_tensor(camera.pose[:3, 3], dtype=torch.float64, device=self.device)
        ray_t = pts - target
        ray_t = ray_t / ray_t.norm(dim=1, keepdim=True).clamp_min(1e-9)
        for i in self.nearest(camera):
            s = self._frames[i]
            z, measured, seen = self._measured(s, pts)
            seen &= (measured - z).abs() <= self.depth_tolerance * z
            if not bool(seen.any()):
                continue
            _, (uc, vc) = self._project(s.colour_camera, pts)
            seen &= _inside(uc, vc, s.colour_camera)
            rgb = _sample(s.rgb, uc, vc, s.colour_camera, "bilinear").T
            ray_s = pts - torch.as_tensor(s.centre, dtype=torch.float64, device=self.device)
            ray_s = ray_s / ray_s.norm(dim=1, keepdim=True).clamp_min(1e-9)
            angle = torch.arccos((ray_s * ray_t).sum(1).clamp(-1.0, 1.0)).float()
            w = seen.float() / (angle + ANGLE_EPS)
            acc += w[:, None] * rgb
            acc2 += w[:, None] * rgb * rgb
            wsum += w
        norm = wsum.clamp_min(1e-12)[:, None]
        rgb = torch.where(wsum[:, None] > 0, acc / norm, acc)
        spread = (acc2 / norm - rgb * rgb).clamp_min(0.0).mean(1)
        return rgb.clamp(0.0, 1.0), wsum, torch.where(wsum > 0, spread, torch.zeros_like(spread))

    @torch.no_grad()
    def tsdf_spread(
        self, points: np.ndarray | Tensor, truncation: float, camera: Camera | None = None
    ) -> tuple[Tensor, Tensor]:
        """How much the stored frames disagree about the TSDF at world ``points`` ``(N, 3)``.

        Each stored frame whose depth measurement reaches a point (its projection inside the
        frame, a measured depth, the point at most ``truncation`` behind the measured surface)
        observes the point's TSDF as the depth fusion does, ``min((measured - z) / truncation,
        1)``: a frame that sees through the point observes free space (1). The spread is the
        variance of these observations over the stored frames (the :attr:`tsdf_views` nearest
        ``camera``, or every one without it): where frames from different
        directions put the surface differently (depth edges, grazing views, thin objects) it is
        large, and so are held-out depth errors there (``docs/uncertainty.md``).

        Args:
            points: world points, metres.
            truncation: the TSDF truncation distance, metres.
            camera: the view the points are rendered in (picks the frames compared).

        Returns:
            ``spread`` ``(N,)`` float32, the variance of the observations (TSDF units squared;
            0 where fewer than two frames observe the point), and ``count`` ``(N,)`` float32,
            the frames that observe it.
        """
        if not truncation > 0:
            raise InputError(f"ViewColour.tsdf_spread: truncation must be > 0, got {truncation}")
        pts = self._points(points, "tsdf_spread")
        n = pts.shape[0]
        acc = torch.zeros(n, dtype=torch.float64, device=self.device)
        acc2 = torch.zeros_like(acc)
        count = torch.zeros_like(acc)
        chosen = (
            range(len(self._frames)) if camera is None else self.nearest(camera, self.tsdf_views)
        )
        for i in chosen:
            z, measured, seen = self._measured(self._frames[i], pts)
            sdf = measured - z
            seen &= sdf >= -truncation
            obs = torch.where(seen, (sdf / truncation).clamp(max=1.0), 0.0).double()
            acc += obs
            acc2 += obs * obs
            count += seen.double()
        mean = acc / count.clamp_min(1.0)
        spread = (acc2 / count.clamp_min(1.0) - mean * mean).clamp_min(0.0)
        spread = torch.where(count >= 2, spread, torch.zeros_like(spread))
        return spread.float(), count.float()

    def _points(self, points: np.ndarray | Tensor, who: str) -> Tensor:
        """``points`` as ``(N, 3)`` float64 on :attr:`device`; an error naming ``who``."""
        pts = torch.as_tensor(np.asarray(points), dtype=torch.float64, device=self.device)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"ViewColour.{who}: points must be (N, 3), got {tuple(pts.shape)}")
        return pts

    def _measured(self, s: _Stored, pts: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """A stored frame at world ``pts``: their z-depth in it, its depth measurement at their
        projection (nearest pixel) and where there is one (in front of the camera, inside the
        image, a measured depth)."""
        z, (u, v) = self._project(s.depth_camera, pts)
        measured = _sample(s.depth[None], u, v, s.depth_camera, "nearest")[0]
        return z, measured, (z > 1e-3) & (measured > 0) & _inside(u, v, s.depth_camera)

    def _project(self, cam: Camera, pts: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        w2c = torch.as_tensor(cam.world_to_camera, dtype=torch.float64, device=self.device)
        p = pts @ w2c[:3, :3].T + w2c[:3, 3]
        z = p[:, 2]
        zs = z.clamp_min(1e-6)
        u = cam.fx * p[:, 0] / zs + cam.cx
        v = cam.fy * p[:, 1] / zs + cam.cy
        return z.float(), (u.float(), v.float())


def _inside(u: Tensor, v: Tensor, cam: Camera) -> Tensor:
    """Pixel coordinates whose bilinear samples stay within the image."""
    return (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)


def _sample(img: Tensor, u: Tensor, v: Tensor, cam: Camera, mode: str) -> Tensor:
    """``(C, N)`` samples of ``img`` ``(C, h, w)`` at pixel coordinates ``(u, v)`` (pixel
    centres at integers); 0 outside the image."""
    gx = (u + 0.5) / cam.width * 2.0 - 1.0
    gy = (v + 0.5) / cam.height * 2.0 - 1.0
    grid = torch.stack([gx, gy], dim=-1)[None, None]  # (1, 1, N, 2)
    out = torch.nn.functional.grid_sample(
        img[None], grid, mode=mode, padding_mode="zeros", align_corners=False
    )
    return out[0, :, 0]
