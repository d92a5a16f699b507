"""Solid (3D procedural) textures: colour as a function of the world-space hit point.

A :class:`Material` has a pattern kind, a base albedo, a second colour, a spatial frequency and a
seed. :func:`shade_albedo` evaluates many pixels at once, each with its own material, grouped by
kind so that every evaluation is one vectorised numpy pass.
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


class AlbedoShader:
    """Evaluates the albedo of many points, each with its own material from a fixed table.

    Args:
        materials: the material table.
    """

    def __init__(self, materials: list[Material]) -> None:
        self.c1 = np.array([m.color for m in materials], dtype=np.float32).reshape(-1, 3)
        self.c2 = np.array([m.color2 for m in materials], dtype=np.float32).reshape(-1, 3)
        self.scale = np.array([m.scale for m in materials], dtype=np.float32)
        self.seed = np.array([m.seed for m in materials], dtype=np.int64)
        self.kind = np.array([PATTERNS.index(m.pattern) for m in materials], dtype=np.int64)

    def __call__(self, p: np.ndarray, mat_index: np.ndarray) -> np.ndarray:
        """Albedo ``(N, 3)`` float32 in ``[0, 1]`` of points ``(N, 3)`` (metres) with materials
        ``mat_index`` ``(N,)``."""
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
        return np.clip(out, 0.0, 1.0, out=out)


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
