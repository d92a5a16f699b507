"""A Kinect-like (structured-light RGB-D) sensor model for the synthetic frames (issue #12).

Off by default (``dataset.sensor=null``: frames, caches and checkpoints as before). With
``dataset.sensor=kinect`` the clean rendered frames go through :class:`KinectSensor`; any of its
fields can be overridden with a mapping, ``dataset.sensor={model: kinect, max_range: 4.5}``.
The defaults were chosen with ``bench/realism.py`` against the real Kinect sequences in
``../shared/data`` (the 7-Scenes kitchen, three TUM RGB-D sequences).

Depth, in order (:meth:`KinectSensor.apply_depth`), on the clean z-depth:

1. *projector shadow*: the pattern projector sits ``baseline`` to the right of the depth camera
   (+x), so background just left of a foreground object sees no pattern and has no depth (a
   z-buffer of the camera's pixels in the projector's columns, row by row);
2. *edge band*: within ``edge_band`` px of a depth discontinuity depth is dropped with
   probability ``edge_drop``; of the rest, a fraction ``flying`` gets a depth mixed between the
   two surfaces (flying pixels);
3. *weak return*: depth is dropped with a probability rising for dark albedo (below
   ``dark_albedo``, up to ``dark_drop`` at black), for grazing incidence (``|n . v|`` from
   ``grazing_hi`` down to ``grazing_lo``) and per class for glossy or transparent surfaces
   (``glossy``), and ``hole_drop`` anywhere, drawn from a spatially correlated field (holes in
   blobs of about ``hole_blob`` px), plus independent ``dropout``;
4. axial Gaussian noise ``sigma0 + sigma2 (z - 0.4)^2`` metres (Nguyen et al. 2012) and
   *disparity quantisation* to ``disparity_step`` px at ``baseline`` and ``focal`` (the camera's
   focal length at the native 640 px width): the depth step grows with ``z^2`` (26 mm at 3 m);
5. *range*: depth outside ``[min_range, max_range]`` is dropped, and the ``invalid_right``
   rightmost columns (at 640 px) never have depth, as in the raw Kinect images.

Colour (:meth:`KinectSensor.apply_color`), in linear intensity: auto exposure (a gain that pulls
the frame's mean brightness ``exposure_strength`` of the way towards ``exposure_target``, times a
smooth per-scene drift of log-std ``exposure_jitter`` along the frames), vignetting (gain ``1 -
vignetting r^2``, r = 1 at the corners), saturation, a Gaussian blur of ``blur`` px and sensor
noise of ``color_noise`` 8-bit levels at mid grey (signal dependent), then 8-bit quantisation.

Pixel sizes (``edge_band``, ``hole_blob``, ``invalid_right``, ``blur``) are at the native width of
640 px and scale with the rendered width. Everything is deterministic given the generators.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage, special

from uniffield.data.synthetic.noise import EDGE_REL_JUMP
from uniffield.data.synthetic.noise import depth_edges as noise_depth_edges
from uniffield.errors import ConfigError

#: The sensor models ``dataset.sensor`` may name (``none`` / null: off).
SENSOR_MODELS: tuple[str, ...] = ("none", "kinect")
#: Native width of the sensor's images, pixels: pixel sizes of the model are given at it.
NATIVE_WIDTH = 640
_SRGB_GAMMA = 2.2


def _default_glossy() -> dict[str, float]:
    return {"window": 0.85, "monitor": 0.5, "bottle": 0.3, "vase": 0.2}


@dataclass(frozen=True)
class KinectSensor:
    """Parameters of the Kinect-like sensor model (see the module docstring for the steps).

    Depth: ``min_range`` / ``max_range`` (metres), ``sigma0`` / ``sigma2`` (metres, axial noise
    ``sigma0 + sigma2 (z - 0.4)^2``), ``baseline`` (metres), ``focal`` (pixels at 640 px width;
    ``None``: the camera's), ``disparity_step`` (pixels; 0: no quantisation), ``shadow``
    (projector shadows), ``edge_band`` (pixels), ``edge_drop``, ``flying``, ``dark_albedo``,
    ``dark_drop``, ``grazing_lo`` / ``grazing_hi`` (``|cos|`` of the incidence angle),
    ``glossy`` (class name: drop probability), ``hole_blob`` (pixels; 0: independent pixels),
    ``hole_drop``, ``dropout``, ``invalid_right`` (pixels).

    Colour: ``exposure_target`` (mean grey level in [0, 1]; ``None``: no auto exposure),
    ``exposure_strength`` (0..1), ``exposure_jitter`` (log-std of the drift), ``vignetting``,
    ``saturation`` (1: unchanged), ``blur`` (Gaussian sigma, pixels), ``color_noise`` (8-bit
    levels at mid grey).
    """

    min_range: float = 0.5
    max_range: float = 4.0
    sigma0: float = 0.0012
    sigma2: float = 0.0019
    baseline: float = 0.075
    focal: float | None = None
    disparity_step: float = 0.125
    shadow: bool = True
    edge_band: float = 1.0
    edge_drop: float = 0.1
    flying: float = 0.0
    dark_albedo: float = 0.15
    dark_drop: float = 0.4
    grazing_lo: float = 0.1
    grazing_hi: float = 0.3
    glossy: dict[str, float] = field(default_factory=_default_glossy)
    hole_blob: float = 8.0
    hole_drop: float = 0.05
    dropout: float = 0.002
    invalid_right: int = 8
    exposure_target: float | None = 0.5
    exposure_strength: float = 0.8
    exposure_jitter: float = 0.08
    vignetting: float = 0.15
    saturation: float = 1.0
    blur: float = 0.5
    color_noise: float = 0.8

    # -- construction ----------------------------------------------------------------------

    @classmethod
    def from_config(cls, value: Any) -> KinectSensor | None:
        """The sensor model ``dataset.sensor`` asks for, or ``None`` when it is off.

        ``None``, ``False``, ``"none"``: off. ``"kinect"``: the defaults. A mapping: the defaults
        with its keys overridden (``glossy`` is merged into the default table); its optional
        ``model`` key must be ``kinect``.

        Raises:
            ConfigError: naming the key, for an unknown model or key or a bad value.
        """
        if value is None or value is False or (isinstance(value, str) and value == "none"):
            return None
        if isinstance(value, str):
            if value != "kinect":
                raise ConfigError(
                    f"dataset.sensor: unknown sensor model {value!r}; choose from "
                    f"{list(SENSOR_MODELS)} (or null)"
                )
            return cls()
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"dataset.sensor: expected null, a model name {list(SENSOR_MODELS)} or a mapping "
                f"of sensor parameters, got {value!r}"
            )
        opts = dict(value)
        model = opts.pop("model", "kinect")
        if model in (None, "none"):
            if opts:
                raise ConfigError(f"dataset.sensor: model is none but parameters given: {opts}")
            return None
        if model != "kinect":
            raise ConfigError(
                f"dataset.sensor.model: unknown sensor model {model!r}; choose from "
                f"{list(SENSOR_MODELS)}"
            )
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(opts) - set(names))
        if unknown:
            raise ConfigError(
                f"dataset.sensor.{unknown[0]}: unknown sensor parameter; choose from "
                f"{['model', *names]}"
            )
        checked = {k: _check_field(k, v, names[k].default) for k, v in opts.items()}
        if "glossy" in checked:  # merged into the default table; 0 switches a class off
            checked["glossy"] = {**_default_glossy(), **checked["glossy"]}
        return cls(**checked)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            default = f.default if f.default is not dataclasses.MISSING else None
            object.__setattr__(self, f.name, _check_field(f.name, v, default))
        if not self.min_range < self.max_range:
            raise ConfigError(
                f"dataset.sensor.min_range: must be below max_range ({self.max_range}), "
                f"got {self.min_range}"
            )
        if not self.grazing_lo <= self.grazing_hi:
            raise ConfigError(
                f"dataset.sensor.grazing_lo: must not exceed grazing_hi ({self.grazing_hi}), "
                f"got {self.grazing_lo}"
            )

    def as_dict(self) -> dict[str, Any]:
        """Every parameter (JSON-able), with ``model``; part of the frame cache key."""
        d = dataclasses.asdict(self)
        d["glossy"] = dict(sorted(d["glossy"].items()))
        return {"model": "kinect", **d}

    # -- depth -----------------------------------------------------------------------------

    def apply_depth(
        self,
        depth: np.ndarray,
        cos_view: np.ndarray,
        albedo: np.ndarray,
        glossy_prob: np.ndarray,
        fx: float,
        rng: np.random.Generator,
    ) -> np.ndarray:
        """The sensor's depth image of a clean one.

        Args:
            depth: ``(H, W)`` float32 clean z-depth, metres, 0 = no hit.
            cos_view: ``(H, W)`` ``|n . view direction|``.
            albedo: ``(H, W)`` albedo luminance in ``[0, 1]`` (a stand-in for the infrared
                reflectance).
            glossy_prob: ``(H, W)`` drop probability of the surface's class (see
                :meth:`glossy_table`).
            fx: the rendered camera's focal length, pixels.
            rng: the generator (seed it per scene and frame).

        Returns:
            ``(H, W)`` float32 depth, 0 where missing.
        """
        h, w = depth.shape
        px = w / NATIVE_WIDTH  # rendered pixels per native pixel
        z = depth.astype(np.float64)
        valid = depth > 0
        missing = ~valid
        if self.shadow:
            missing |= projector_shadow(z, fx * self.baseline)
        edges = depth_edges(depth)
        band = edges
        r = int(round(self.edge_band * px))
        if r > 0:
            band = ndimage.binary_dilation(edges, iterations=r)
        band &= valid
        missing |= band & (rng.random(z.shape) < self.edge_drop)
        if self.flying > 0:
            z = _flying(z, band & ~missing & (rng.random(z.shape) < self.flying), rng)
        # weak return: dark, grazing, glossy, as blobs; plus independent dropouts
        p_dark = self.dark_drop * np.clip(1.0 - albedo / self.dark_albedo, 0.0, 1.0)
        span = max(self.grazing_hi - self.grazing_lo, 1e-9)
        p_graze = np.clip((self.grazing_hi - cos_view) / span, 0.0, 1.0)
        p_weak = 1.0 - (1.0 - p_dark) * (1.0 - p_graze) * (1.0 - glossy_prob) * (
            1.0 - self.hole_drop
        )
        u = correlated_uniform(z.shape, self.hole_blob * px, rng)
        missing |= u < p_weak
        missing |= rng.random(z.shape) < self.dropout
        # axial noise and disparity quantisation
        sigma = self.sigma0 + self.sigma2 * (z - 0.4) ** 2
        zn = z + rng.standard_normal(z.shape) * sigma
        if self.disparity_step > 0:
            focal = self.focal if self.focal is not None else fx / px
            fb = focal * self.baseline
            disp = np.round(fb / np.maximum(zn, 1e-3) / self.disparity_step) * self.disparity_step
            zn = fb / np.maximum(disp, self.disparity_step)
        missing |= (zn < self.min_range) | (zn > self.max_range)
        cols = int(round(self.invalid_right * px))
        if cols > 0:
            missing[:, w - cols :] = True
        return np.where(missing, 0.0, zn).astype(np.float32)

    def glossy_table(self, class_names: list[str]) -> np.ndarray:
        """``(C + 1,)`` float32 drop probability per class id, the last entry for "nothing".

        Raises:
            ConfigError: for a class name in ``glossy`` that is not a class.
        """
        table = np.zeros(len(class_names) + 1, dtype=np.float32)
        for name, p in self.glossy.items():
            if name not in class_names:
                raise ConfigError(
                    f"dataset.sensor.glossy: unknown class {name!r}; choose from {class_names}"
                )
            table[class_names.index(name)] = p
        return table

    # -- colour ----------------------------------------------------------------------------

    def apply_color(
        self, rgb: np.ndarray, index: int, drift: np.ndarray, rng: np.random.Generator
    ) -> np.ndarray:
        """The sensor's colour image of a clean one.

        Args:
            rgb: ``(H, W, 3)`` uint8 clean colour (sRGB-like, gamma 2.2).
            index: the frame's index along the scan (for the exposure drift).
            drift: ``(3, 3)`` exposure drift of the scene (:func:`exposure_drift`).
            rng: the generator (seed it per scene and frame).

        Returns:
            ``(H, W, 3)`` uint8.
        """
        h, w, _ = rgb.shape
        px = w / NATIVE_WIDTH
        lin = _LINEAR_LUT[rgb]  # (H, W, 3) float32
        gain = 1.0
        if self.exposure_target is not None and self.exposure_strength > 0:
            grey = float(rgb.mean()) / 255.0
            ratio = self.exposure_target / max(grey, 1e-3)
            gain = ratio ** (_SRGB_GAMMA * self.exposure_strength)
        if self.exposure_jitter > 0:
            amp, freq, phase = drift
            log_g = float((amp * np.sin(freq * index + phase)).sum())
            gain *= math.exp(self.exposure_jitter * log_g)
        if self.vignetting > 0:
            yy = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
            xx = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / (w / 2)
            r2 = (xx[None, :] ** 2 + yy[:, None] ** 2) / 2.0
            lin *= (gain * (1.0 - self.vignetting * r2))[..., None]
        else:
            lin *= gain
        if self.saturation != 1.0:
            lum = lin @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
            lin = lum[..., None] + (lin - lum[..., None]) * np.float32(self.saturation)
        if self.blur > 0:
            lin = ndimage.gaussian_filter(lin, sigma=(self.blur * px, self.blur * px, 0.0))
        code = (np.clip(lin, 0.0, 1.0) * np.float32(_GAMMA_CODES - 1)).astype(np.int32)
        out = _GAMMA_LUT[code]
        if self.color_noise > 0:
            sigma = np.float32(self.color_noise / 255.0) * np.sqrt(0.25 + 1.5 * out)
            out += sigma * rng.standard_normal(out.shape, dtype=np.float32)
        return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


#: Fields that are probabilities or fractions in [0, 1].
_PROBABILITIES = frozenset(
    ("edge_drop", "flying", "dark_drop", "dropout", "hole_drop", "exposure_strength",
     "exposure_target", "vignetting", "grazing_lo", "grazing_hi")
)  # fmt: skip
_LINEAR_LUT = (np.arange(256, dtype=np.float32) / 255.0) ** np.float32(_SRGB_GAMMA)
#: Linear intensity codes to gamma-encoded values in [0, 1] (as the renderer's look-up table).
_GAMMA_CODES = 4096
_GAMMA_LUT = np.linspace(0.0, 1.0, _GAMMA_CODES, dtype=np.float32) ** np.float32(1.0 / _SRGB_GAMMA)


def _check_field(name: str, value: Any, default: Any) -> Any:
    """``value`` checked against the type of the field's default; ConfigError naming the key."""
    key = f"dataset.sensor.{name}"
    if name == "glossy":
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of class name to probability")
        out = {}
        for k, p in value.items():
            out[str(k)] = _check_prob(f"{key}.{k}", p)
        return out
    if name == "shadow":
        if not isinstance(value, bool | np.bool_):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return bool(value)
    if value is None and name in ("focal", "exposure_target"):
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{key}: expected a number, got {value!r}")
    v = float(value)
    if not math.isfinite(v) or v < 0:
        raise ConfigError(f"{key}: must be a finite number >= 0, got {value!r}")
    if name in _PROBABILITIES:
        return _check_prob(key, v)
    if name in ("max_range", "baseline", "focal", "dark_albedo") and v <= 0:
        raise ConfigError(f"{key}: must be positive, got {value!r}")
    if name == "invalid_right":
        if v != int(v):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return int(v)
    return v


def _check_prob(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{key}: expected a number in [0, 1], got {value!r}")
    v = float(value)
    if not 0.0 <= v <= 1.0:
        raise ConfigError(f"{key}: must be in [0, 1], got {value!r}")
    return v


# -- the steps -------------------------------------------------------------------------------


def depth_edges(depth: np.ndarray, rel_jump: float = EDGE_REL_JUMP) -> np.ndarray:
    """``(H, W)`` bool: pixels with depth that have a 4-neighbour whose depth differs by more
    than ``rel_jump * z`` (or that border a pixel without depth): the noise model's
    :func:`~uniffield.data.synthetic.noise.depth_edges` in float64, on measured pixels."""
    z = depth.astype(np.float64)
    return noise_depth_edges(z, rel_jump, dtype=np.float64) & (z > 0)


def projector_shadow(depth: np.ndarray, fb: float, tol: float = 0.75) -> np.ndarray:
    """``(H, W)`` bool: pixels the projector cannot see.

    The projector is ``b`` to the right of the camera (+x) with the camera's focal length, so the
    point of pixel column ``u`` with disparity ``d = fb / z`` lies in projector column ``u - d``.
    Per row, the nearest point (largest disparity) in each projector column is found; a pixel
    whose disparity is more than ``tol`` px below it is in that point's shadow.

    Args:
        depth: ``(H, W)`` z-depth, metres, 0 = no hit.
        fb: focal length (pixels, of this image) times the baseline (metres).
        tol: disparity tolerance, pixels.
    """
    h, w = depth.shape
    valid = depth > 0
    d = np.where(valid, fb / np.maximum(depth, 1e-6), 0.0)
    col = np.arange(w, dtype=np.float64)[None, :] - d  # projector column
    lo = math.floor(float(col[valid].min())) if valid.any() else 0
    bins = np.floor(col - lo).astype(np.int64)
    nb = int(bins[valid].max()) + 1 if valid.any() else 1
    flat = (np.arange(h, dtype=np.int64)[:, None] * nb + np.clip(bins, 0, nb - 1)).ravel()
    nearest = np.zeros(h * nb, dtype=np.float64)
    np.maximum.at(nearest, flat[valid.ravel()], d.ravel()[valid.ravel()])
    # a point is also hidden by its neighbour columns' nearest point (sub-pixel overlap)
    near2 = nearest.reshape(h, nb)
    near2 = np.maximum(near2, np.pad(near2, ((0, 0), (1, 0)))[:, :-1])
    return valid & (d < near2.ravel()[flat].reshape(h, w) - tol)


def _flying(z: np.ndarray, sel: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """``z`` with the pixels ``sel`` moved part of the way to the other surface of their edge."""
    if not sel.any():
        return z
    zz = np.where(z > 0, z, np.nan)
    zmin = ndimage.minimum_filter(np.where(z > 0, z, np.inf), size=3)
    zmax = ndimage.maximum_filter(np.nan_to_num(zz, nan=0.0), size=3)
    other = np.where(z - zmin < zmax - z, zmax, zmin)
    t = rng.uniform(0.2, 0.8, size=z.shape)
    out = z.copy()
    out[sel] = z[sel] + t[sel] * (other[sel] - z[sel])
    return out


def correlated_uniform(shape: tuple[int, int], cell: float, rng: np.random.Generator) -> np.ndarray:
    """``shape`` float64 values uniform in ``[0, 1)`` per pixel, correlated over about ``cell``
    pixels (independent for ``cell < 1``): Gaussian noise on a coarse grid, bilinearly upsampled,
    renormalised and mapped through the normal CDF."""
    h, w = shape
    if cell < 1.0:
        return rng.random(shape)
    gh, gw = int(math.ceil(h / cell)) + 2, int(math.ceil(w / cell)) + 2
    g = rng.standard_normal((gh, gw))
    yy = np.arange(h) / cell + 0.5
    xx = np.arange(w) / cell + 0.5
    y0, x0 = np.floor(yy).astype(int), np.floor(xx).astype(int)
    fy, fx = (yy - y0)[:, None], (xx - x0)[None, :]
    a = g[y0][:, x0] * (1 - fx) + g[y0][:, x0 + 1] * fx
    b = g[y0 + 1][:, x0] * (1 - fx) + g[y0 + 1][:, x0 + 1] * fx
    v = a * (1 - fy) + b * fy
    # the variance of a bilinear mix of 4 unit normals, per pixel
    wy, wx = (1 - fy) ** 2 + fy**2, (1 - fx) ** 2 + fx**2
    return special.ndtr(v / np.sqrt(wy * wx))


def exposure_drift(seed: int) -> np.ndarray:
    """``(3, 3)``: amplitudes, angular frequencies (per frame) and phases of the scene's smooth
    exposure drift, a sum of three sinusoids of unit total variance (periods 15 to 120 frames)."""
    rng = np.random.default_rng([seed, 0xAE])
    amp = rng.uniform(0.5, 1.0, 3)
    amp *= math.sqrt(2.0) / np.linalg.norm(amp)
    freq = 2.0 * np.pi / rng.uniform(15.0, 120.0, 3)
    phase = rng.uniform(0.0, 2.0 * np.pi, 3)
    return np.stack([amp, freq, phase])
