"""Solid (3D procedural) textures: colour as a function of the world-space hit point.

A :class:`Material` has a pattern kind, a base albedo, a second colour, a spatial frequency and a
seed. :func:`shade_albedo` evaluates many pixels at once, each with its own material, grouped by
kind so that every evaluation is one vectorised numpy pass.

``AlbedoShader(..., rich=True)`` (``appearance="rich"``, issue #12) adds what real indoor
photographs have and the plain patterns lack: more saturated colours, a share of near-black
materials (and black monitors), a multi-scale grain (a 1/f noise texture with detail from 0.5 m
down to a few millimetres) and large stains (metres) on every surface, half as strong on the
painted wall and ceiling.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Pattern kinds, in the order of their integer codes.
PATTERNS: tuple[str, ...] = ("plain", "noise", "wood", "stripes", "marble", "tiles")


@dataclass(frozen=True)
class Material:
    """A solid texture.

    Args:
        pattern: one of :data:`PATTERNS`.
        color: base albedo, 3 floats in ``[0, 1]``.
        color2: second colour the pattern blends towards, in ``[0, 1]``.
        scale: spatial frequency, 1/metres.
        seed: integer offset of the noise lattice (decorrelates instances).
    """

    pattern: str
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    scale: float = 4.0
    seed: int = 0


_P1, _P2, _P3, _P4 = (np.uint32(v) for v in (73856093, 19349663, 83492791, 2654435761))
_MIX = np.uint32(1274126177)
_S13, _S16 = np.uint32(13), np.uint32(16)


def _mix(h: np.ndarray) -> np.ndarray:
    """Avalanche a uint32 hash (in place) and map it to float32 in ``[0, 1)``."""
    h ^= h >> _S13
    h *= _MIX
    h ^= h >> _S16
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def value_noise(p: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in ``[0, 1]``.

    Args:
        p: ``(N, 3)`` float32 points in lattice units.
        seed: ``(N,)`` int lattice seeds.

    Returns:
        ``(N,)`` float32.
    """
    fl = np.floor(p)
    f = (p - fl).astype(np.float32)
    i = (fl.astype(np.int64) + 1_000_003).astype(np.uint32)  # lattice indices, kept positive
    w = f * f * (3.0 - 2.0 * f)
    hx = i[:, 0] * _P1
    hy = i[:, 1] * _P2
    hz = i[:, 2] * _P3 ^ (seed.astype(np.uint32) * _P4)
    hx1, hy1, hz1 = (
        hx + _P1,
        hy + _P2,
        (i[:, 2] + np.uint32(1)) * _P3 ^ (seed.astype(np.uint32) * _P4),
    )
    wx, wy, wz = w[:, 0], w[:, 1], w[:, 2]
    out = None
    for zz, hzz in ((0, hz), (1, hz1)):
        c00 = _mix(hx ^ hy ^ hzz)
        c10 = _mix(hx1 ^ hy ^ hzz)
        c01 = _mix(hx ^ hy1 ^ hzz)
        c11 = _mix(hx1 ^ hy1 ^ hzz)
        a = c00 + (c10 - c00) * wx
        b = c01 + (c11 - c01) * wx
        layer = a + (b - a) * wy
        out = layer if zz == 0 else out + (layer - out) * wz
    assert out is not None
    return out


def fbm(p: np.ndarray, seed: np.ndarray, octaves: int = 2) -> np.ndarray:
    """Fractal sum of :func:`value_noise` octaves, normalised to ``[0, 1]``; ``(N,)``."""
    total = np.zeros(len(p), dtype=np.float32)
    amp, norm = 1.0, 0.0
    q = p
    for k in range(octaves):
        total += amp * value_noise(q, seed + 101 * k)
        norm += amp
        amp *= 0.5
        q = q * 2.03
    return total / norm


def pattern_weight(kind: str, p: np.ndarray, scale: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Blend weight in ``[0, 1]`` between ``color`` (0) and ``color2`` (1).

    Args:
        kind: pattern name from :data:`PATTERNS`.
        p: ``(N, 3)`` float32 world points, metres.
        scale: ``(N,)`` spatial frequency, 1/metres.
        seed: ``(N,)`` int seeds.

    Returns:
        ``(N,)`` float32 weights.
    """
    q = p * scale[:, None]
    if kind == "plain":
        return np.zeros(len(p), dtype=np.float32)
    if kind == "noise":
        return fbm(q, seed)
    if kind == "wood":
        # concentric rings around a vertical-ish axis, perturbed by noise
        r = np.hypot(q[:, 0] + 0.37 * q[:, 2], q[:, 1]) * 3.0 + 2.0 * value_noise(q, seed)
        return (0.5 + 0.5 * np.sin(r * 2.0 * np.pi)).astype(np.float32) ** 3
    if kind == "stripes":
        s = np.sin((q[:, 0] + q[:, 1] + 0.5 * q[:, 2]) * 2.0 * np.pi)
        return (s > 0.3).astype(np.float32)
    if kind == "marble":
        t = q[:, 0] + q[:, 2] + 4.0 * fbm(q, seed)
        return (1.0 - np.abs(np.sin(t * np.pi))).astype(np.float32) ** 4
    if kind == "tiles":
        c = np.floor(q[:, 0]) + np.floor(q[:, 1]) + np.floor(q[:, 2])
        grout = (np.abs(q[:, :2] - np.round(q[:, :2])) < 0.03).any(axis=1)
        w = (np.mod(c, 2.0) * 0.6 + 0.1 * value_noise(q * 8.0, seed)).astype(np.float32)
        return np.where(grout, np.float32(1.0), w)
    raise ValueError(f"unknown material pattern {kind!r}; choose from {PATTERNS}")


#: ``rich=True``: chroma gain, the fraction of object materials made near-black and their gain.
RICH_SATURATION = 1.8
RICH_DARK_FRACTION = 0.15
RICH_DARK_GAIN = 0.12
#: The grain: a tileable 1/f noise texture (:func:`grain_texture`) of ``RICH_GRAIN_SPAN`` metres
#: per tile (texels of 2 mm, detail from 0.5 m down to a few mm), relative amplitude (std) of the
#: albedo; the stains: the same texture stretched to ``RICH_STAIN_SPAN`` metres.
RICH_GRAIN_SPAN = 0.5
RICH_GRAIN_AMP = 0.1
RICH_STAIN_SPAN = 5.0
RICH_STAIN_AMP = 0.06
#: Material table rows of the room's wall, floor and ceiling (never made dark).
ROOM_MATERIALS = 3
#: Grain and stain amplitude of the wall and the ceiling (rows 0 and 2), relative: paint is
#: smoother than objects and floors.
RICH_PAINT_DETAIL = 0.5
#: Classes whose materials are always near-black with ``rich=True``.
RICH_DARK_CLASSES = ("monitor",)
_LUMA = np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
_TEXTURE_SIZE = 256
_texture: np.ndarray | None = None


def grain_texture() -> np.ndarray:
    """``(256, 256)`` float32 tileable noise of zero mean and unit std with a ``1/f`` amplitude
    spectrum (fixed seed; built once)."""
    global _texture
    if _texture is None:
        n = _TEXTURE_SIZE
        rng = np.random.default_rng(0x7E57)
        f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n), indexing="ij"))
        spec = np.fft.fft2(rng.standard_normal((n, n))) / np.maximum(f, 1.0 / n)
        spec[0, 0] = 0.0
        t = np.fft.ifft2(spec).real
        _texture = ((t - t.mean()) / t.std()).astype(np.float32)
    return _texture


def planar_coords(p: np.ndarray, normals: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Texture coordinates ``(u, v)`` (metres, float32) of ``(N, 3)`` points: the two world axes
    other than the dominant axis of each normal (x and y without normals)."""
    p = np.asarray(p, dtype=np.float32)
    if normals is None:
        return p[:, 0], p[:, 1]
    a = np.abs(np.asarray(normals, dtype=np.float32))
    along_x = (a[:, 0] >= a[:, 1]) & (a[:, 0] >= a[:, 2])
    along_z = ~along_x & (a[:, 2] >= a[:, 1])
    u = np.where(along_x, p[:, 1], p[:, 0])
    v = np.where(along_z, p[:, 1], p[:, 2])
    return u, v


def planar_lookup(u: np.ndarray, v: np.ndarray, span: float, seed: np.ndarray) -> np.ndarray:
    """:func:`grain_texture` sampled bilinearly at texture coordinates ``(u, v)`` (metres, from
    :func:`planar_coords`), ``span`` metres per tile, offset by each point's material ``seed``;
    ``(N,)`` float32."""
    tex = grain_texture().ravel()
    n = _TEXTURE_SIZE
    mask = np.int32(n - 1)
    scale = np.float32(n / span)
    off = _mix(seed.astype(np.uint32) * _P2) * np.float32(n)
    uu = u * scale + off
    vv = v * scale + off * np.float32(1.618)
    u0, v0 = np.floor(uu), np.floor(vv)
    fu, fv = uu - u0, vv - v0
    i0 = u0.astype(np.int32)
    j0 = v0.astype(np.int32)
    r0, r1 = (i0 & mask) * n, ((i0 + 1) & mask) * n
    c0, c1 = j0 & mask, (j0 + 1) & mask
    t00, t10, t01, t11 = tex[r0 + c0], tex[r1 + c0], tex[r0 + c1], tex[r1 + c1]
    a = t00 + (t10 - t00) * fu
    b = t01 + (t11 - t01) * fu
    return a + (b - a) * fv


class AlbedoShader:
    """Evaluates the albedo of many points, each with its own material from a fixed table.

    Args:
        materials: the material table.
        rich: add saturation, dark materials, grain and stains (see the module docstring).
        always_dark: ``(M,)`` bool, materials to make near-black besides the random share (the
            renderer passes those of :data:`RICH_DARK_CLASSES`; only with ``rich``).
    """

    def __init__(
        self,
        materials: list[Material],
        rich: bool = False,
        always_dark: np.ndarray | None = None,
    ) -> None:
        self.rich = rich
        self.c1 = np.array([m.color for m in materials], dtype=np.float32).reshape(-1, 3)
        self.c2 = np.array([m.color2 for m in materials], dtype=np.float32).reshape(-1, 3)
        self.scale = np.array([m.scale for m in materials], dtype=np.float32)
        self.seed = np.array([m.seed for m in materials], dtype=np.int64)
        self.kind = np.array([PATTERNS.index(m.pattern) for m in materials], dtype=np.int64)
        if rich:
            h = _mix((self.seed.astype(np.uint32) * _P4) ^ np.uint32(0x5EED))
            dark = (np.arange(len(materials)) >= ROOM_MATERIALS) & (h < RICH_DARK_FRACTION)
            if always_dark is not None:
                dark |= np.asarray(always_dark, dtype=bool)
            self.gain = np.where(dark, np.float32(RICH_DARK_GAIN), np.float32(1.0))
            self.detail = np.ones(len(materials), dtype=np.float32)
            self.detail[[i for i in (0, 2) if i < len(materials)]] = RICH_PAINT_DETAIL

    def __call__(
        self, p: np.ndarray, mat_index: np.ndarray, normals: np.ndarray | None = None
    ) -> np.ndarray:
        """Albedo ``(N, 3)`` float32 in ``[0, 1]`` of points ``(N, 3)`` (metres) with materials
        ``mat_index`` ``(N,)``; ``normals`` ``(N, 3)`` orient the grain of ``rich``."""
        p = np.asarray(p, dtype=np.float32)
        kind_per_point = self.kind[mat_index]
        w = np.zeros(len(p), dtype=np.float32)
        for k, name in enumerate(PATTERNS):
            if name == "plain":
                continue
            sel = np.nonzero(kind_per_point == k)[0]
            if len(sel):
                mi = mat_index[sel]
                w[sel] = pattern_weight(name, p[sel], self.scale[mi], self.seed[mi])
        c1 = self.c1[mat_index]
        out = c1 + (self.c2[mat_index] - c1) * w[:, None]
        if self.rich:
            out = self._rich(p, mat_index, out, normals)
        return np.clip(out, 0.0, 1.0, out=out)

    def _rich(
        self, p: np.ndarray, mat_index: np.ndarray, albedo: np.ndarray, normals: np.ndarray | None
    ) -> np.ndarray:
        lum = (albedo @ _LUMA)[:, None]
        out = lum + (albedo - lum) * np.float32(RICH_SATURATION)
        np.clip(out, 0.0, 1.0, out=out)
        seed = self.seed[mat_index]
        u, v = planar_coords(p, normals)
        grain = planar_lookup(u, v, RICH_GRAIN_SPAN, seed)
        stain = planar_lookup(u, v, RICH_STAIN_SPAN, seed + 13)
        detail = np.float32(RICH_GRAIN_AMP) * grain + np.float32(RICH_STAIN_AMP) * stain
        mod = 1.0 + detail * self.detail[mat_index]
        out *= (np.maximum(mod, 0.0) * self.gain[mat_index])[:, None]
        return out


def shade_albedo(p: np.ndarray, mat_index: np.ndarray, materials: list[Material]) -> np.ndarray:
    """Albedo of many points, each with its own material (see :class:`AlbedoShader`).

    Args:
        p: ``(N, 3)`` world points, metres.
        mat_index: ``(N,)`` int index into ``materials`` per point.
        materials: the material table.

    Returns:
        ``(N, 3)`` float32 albedo in ``[0, 1]``.
    """
    return AlbedoShader(materials)(p, mat_index)
