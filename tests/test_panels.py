"""The novel-view panels (``uniffield.commands.panels``): titled tiles, colour bars with their
ranges, "no ground truth" tiles, and feature-PCA tiles that share colours (issue: the demo's
panels had no labels or colour bars, and the teacher and rendered PCA tiles did not compare)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from PIL import Image

from uniffield.commands.panels import (
    MIN_TILE_HEIGHT,
    compose_panel,
    feature_pca,
    render_panels,
    tile_scale,
)
from uniffield.eval.images import (
    colorbar,
    colormap,
    depth_colors,
    label_size,
    text_tile,
    title_strip,
)
from uniffield.types import Camera

D = 16


def _q(c: np.ndarray) -> np.ndarray:
    """Colours as a PNG stores them (uint8)."""
    return (np.clip(c, 0, 1) * 255 + 0.5).astype(np.uint8)


# ---------------------------------------------------------------------------- feature PCA
def _teacher_map(h: int = 30, w: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    emb = rng.standard_normal((5, D)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    labels = (np.arange(w)[None, :] // 8 + np.arange(h)[:, None] // 10) % 5
    return emb[labels] + 0.05 * rng.standard_normal((h, w, D)).astype(np.float32)


def test_the_same_feature_map_twice_gets_identical_tiles() -> None:
    f = _teacher_map()
    a, b = feature_pca(f, f.copy())
    assert a.shape == (30, 40, 3) and a.dtype == np.float32
    assert np.array_equal(a, b)
    assert np.ptp(a) > 0.5  # the tiles are not blank


@pytest.mark.parametrize("reference", [None, 0])
def test_a_positive_multiple_of_the_teacher_map_gets_identical_tiles(reference: Any) -> None:
    t = _teacher_map()
    t /= np.linalg.norm(t, axis=-1, keepdims=True)  # unit teacher features, as the teachers give
    a, b = feature_pca(t, 2.0 * t, reference=reference)  # a power of two: exact in float
    assert np.array_equal(a, b)
    a, b = feature_pca(t, 11.9 * t, reference=reference)  # a rendered feature's typical norm
    np.testing.assert_allclose(a, b, atol=1e-5)
    # without the L2 normalisation the magnitudes differ, and so do the colours
    a, b = feature_pca(t, 11.9 * t, reference=reference, normalize=False)
    assert np.abs(a - b).max() > 0.2


def test_feature_pca_masks_and_zero_features_are_black() -> None:
    f = _teacher_map()
    f[:5] = 0.0  # no feature (no surface there)
    valid = np.ones(f.shape[:2], bool)
    valid[:, :3] = False
    (a,) = feature_pca(f, valid=[valid])
    assert (a[:5] == 0).all() and (a[:, :3] == 0).all()
    assert (a[5:, 3:].max(-1) > 0).mean() > 0.9


# ---------------------------------------------------------------------------- labels, bars
def test_colour_bar_ends_are_the_colour_map_ends_and_its_labels_are_drawn() -> None:
    bar = colorbar(160, 0.0, 0.2, unit="m")
    assert bar.shape[1] == 160 and bar.shape[0] > 10
    assert np.array_equal(_q(bar[0, 0]), _q(colormap(np.array([0.0]), 0, 1)[0]))
    assert np.array_equal(_q(bar[0, -1]), _q(colormap(np.array([1.0]), 0, 1)[0]))
    text = bar[max(4, 11 // 2) + 1 :]
    assert (text.min(-1) < 0.3).any() and (text.max(-1) > 0.9).mean() > 0.5  # dark on white
    left, right = text[:, :40], text[:, -40:]
    assert (left.min(-1) < 0.3).any() and (right.min(-1) < 0.3).any()  # "0 m" and "0.2 m"
    dbar = colorbar(100, 0.0, 3.4, unit="m", colors=depth_colors)
    assert np.array_equal(_q(dbar[0, 0]), _q(depth_colors(np.array([0.0]))[0]))
    assert np.array_equal(_q(dbar[0, -1]), _q(depth_colors(np.array([1.0]))[0]))


def test_title_strip_and_text_tile_hold_visible_text() -> None:
    s = title_strip("u_feature (log-var)", 160, 12)
    assert s.shape[1] == 160 and 12 <= s.shape[0] <= 20
    assert (s.min(-1) < 0.3).sum() > 30  # black letters on white
    assert title_strip("", 160).min() == 1.0  # an empty title draws nothing
    t = text_tile("no ground truth", 120, 160)
    assert t.shape == (120, 160, 3)
    assert (t.max(-1) > 0.6).sum() > 30 and np.median(t) < 0.3  # light letters on dark grey
    assert label_size(120) == 12 and label_size(480) == 24


# ---------------------------------------------------------------------------- render_panels
class _Teacher:
    def __init__(self, emb: np.ndarray) -> None:
        self.emb = emb

    def features_from_labels(self, labels: np.ndarray) -> np.ndarray:
        return np.moveaxis(self.emb[labels], -1, 0)

    def upsample(self, feats: np.ndarray, size: tuple[int, int]) -> np.ndarray:
        assert feats.shape[1:] == size
        return feats


class _Scene:
    def __init__(self, gt: dict[str, np.ndarray]) -> None:
        self.gt = gt

    def render_view(self, cam: Camera) -> dict[str, np.ndarray]:
        return self.gt


class _Field:
    """A stand-in for a FeatureField: fixed maps, the feature ``scale`` times the teacher's."""

    def __init__(self, maps: dict[str, np.ndarray]) -> None:
        self.maps = maps
        self.model = SimpleNamespace(feature_dim=maps["feature"].shape[-1])

    def render(self, cam: Camera, layers: list[str], fast: bool = True) -> dict[str, np.ndarray]:
        return {k: self.maps[k] for k in layers}


def _setup(h: int, w: int, scale: float = 4.0) -> tuple[_Field, _Scene, _Teacher, Camera]:
    rng = np.random.default_rng(1)
    emb = rng.standard_normal((4, D)).astype(np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    labels = (np.arange(w)[None, :] * 4 // w + np.zeros((h, 1), int)) % 4
    yy = np.linspace(0, 1, h)[:, None] * np.ones((1, w))
    gt_depth = (1.0 + 2.0 * yy).astype(np.float32)
    gt_rgb = np.stack([yy, 1 - yy, 0.5 * np.ones_like(yy)], -1).astype(np.float32)
    depth = gt_depth + 0.05 * rng.standard_normal((h, w)).astype(np.float32)
    maps = {
        "rgb": np.clip(gt_rgb + 0.05 * rng.standard_normal((h, w, 3)), 0, 1).astype(np.float32),
        "depth": depth[..., None],
        "u_rgb": rng.standard_normal((h, w, 1)).astype(np.float32) - 3,
        "u_tsdf": rng.standard_normal((h, w, 1)).astype(np.float32) - 2,
        "u_feature": rng.standard_normal((h, w, 1)).astype(np.float32) - 2,
        "opacity": np.ones((h, w, 1), np.float32),
        "feature": scale * emb[labels],
        # the propagated ones: ranked exactly with the depth error, backwards with nothing
        "u_depth": np.log((depth - gt_depth) ** 2 + 1e-9)[..., None],
        "u_rgb_total": rng.standard_normal((h, w, 1)).astype(np.float32) - 4,
    }
    k = np.array([[w, 0, w / 2], [0, w, h / 2], [0, 0, 1]], float)
    return (
        _Field(maps),
        _Scene({"rgb": gt_rgb, "depth": gt_depth, "labels": labels}),
        _Teacher(emb),
        Camera(k, w, h),
    )


def _cell_geometry(h: int, w: int) -> tuple[int, int, int, int]:
    """(scale, title strip height, tile height, bar strip height) of a panel of h x w tiles."""
    f = tile_scale(h)
    size = label_size(h * f)
    return f, title_strip("x", w * f, size).shape[0], h * f, colorbar(w * f, 0, 1).shape[0]


@pytest.mark.parametrize(("h", "w"), [(120, 160), (48, 64)])
def test_panel_tiles_are_titled_and_colour_mapped_ones_have_bars(
    h: int, w: int, tmp_path: Path
) -> None:
    field, scene, teacher, cam = _setup(h, w)
    m = render_panels(field, scene, [cam], tmp_path, teacher)
    assert set(m) >= {"render/psnr", "render/depth_l1", "render/feature_cos_dist"}
    assert m["render/feature_cos_dist"] == pytest.approx(0.0, abs=1e-6)
    img = np.asarray(Image.open(tmp_path / "view_00.png"), np.float32) / 255.0
    f, th, tile_h, bh = _cell_geometry(h, w)
    assert f == (1 if h >= MIN_TILE_HEIGHT else 2)
    cell_h, cell_w, gap = th + tile_h + bh, w * f, 2
    assert img.shape == (3 * cell_h + 2 * gap, 5 * cell_w + 4 * gap, 3)
    assert img.shape[0] > 3 * h and img.shape[1] >= 5 * w  # more than the bare tile grid
    assert m["uncertainty/spearman_u_depth"] == pytest.approx(1.0)
    assert abs(m["uncertainty/spearman_u_rgb_total"]) < 0.2

    def cell(i: int, j: int) -> np.ndarray:
        y, x = i * (cell_h + gap), j * (cell_w + gap)
        return img[y : y + cell_h, x : x + cell_w]

    for i in range(3):
        for j in range(4):
            c = cell(i, j)
            assert (c[:th].min(-1) < 0.3).sum() > 10, f"tile ({i}, {j}) has no title"
    # the colour-mapped tiles (errors, depth, uncertainties, cosine distance) have bars whose
    # ends are the colour map's ends; the rgb and PCA tiles have none
    for i, j in [(0, 2), (0, 3), (0, 4), (1, 2), (1, 3), (1, 4), (2, 2), (2, 3)]:
        bar = cell(i, j)[th + tile_h :]
        assert np.abs(bar[0, 0] - colormap(np.array([0.0]), 0, 1)[0]).max() < 1.5 / 255
        assert np.abs(bar[0, -1] - colormap(np.array([1.0]), 0, 1)[0]).max() < 1.5 / 255
    for j in (0, 1):
        bar = cell(1, j)[th + tile_h :]
        assert np.abs(bar[0, 0] - depth_colors(np.array([0.0]))[0]).max() < 1.5 / 255
        assert (bar[:, -cell_w // 3 :].min(-1) < 0.3).any()  # "<vmax> m"
    for j in (0, 1):
        assert cell(0, j)[th + tile_h :].min() == 1.0
    # the teacher's and the rendered (4x the teacher's) feature PCA tiles: the same colours
    t_tile, r_tile = cell(2, 0)[th : th + tile_h], cell(2, 1)[th : th + tile_h]
    assert np.array_equal(t_tile, r_tile) and np.ptp(t_tile) > 0.3


def test_views_without_ground_truth_say_so(tmp_path: Path) -> None:
    field, _, teacher, cam = _setup(120, 160)
    m = render_panels(field, None, [cam], tmp_path, teacher)
    assert "render/psnr" not in m and m["render/views"] == 1
    img = np.asarray(Image.open(tmp_path / "view_00.png"), np.float32) / 255.0
    f, th, tile_h, bh = _cell_geometry(120, 160)
    cell_h, gap = th + tile_h + bh, 2
    for i, j in [(0, 0), (0, 2), (1, 0), (1, 2), (2, 0), (2, 2)]:
        y, x = i * (cell_h + gap) + th, j * (160 + gap)
        tile = img[y : y + tile_h, x : x + 160]
        assert np.median(tile) < 0.3 and (tile.max(-1) > 0.6).sum() > 30, (i, j)
        assert np.abs(tile - text_tile("no ground truth", tile_h, 160)).max() < 1.5 / 255


def test_compose_panel_scales_small_tiles_by_an_integer_factor() -> None:
    from uniffield.commands.panels import Tile

    img = np.random.default_rng(0).random((24, 32, 3)).astype(np.float32)
    panel = compose_panel([[Tile(img, "a"), Tile(None, "b")]])
    f = tile_scale(24)
    assert f == 4
    th = title_strip("a", 32 * f, label_size(24 * f)).shape[0]
    got = panel[th : th + 24 * f, : 32 * f]
    assert np.abs(got - np.kron(img, np.ones((f, f, 1)))).max() < 1.5 / 255
