"""Colour from the views (``uniffield.rendering.views``): the integrated frames colour a rendered
surface where their own depth says they see it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from uniffield.errors import ConfigError, InputError
from uniffield.rendering.views import ViewColour, check_settings
from uniffield.types import Camera, RGBDFrame
from uniffield.uncertainty.propagation import surface_points

pytestmark = pytest.mark.usefixtures("one_thread")


def _points(frame: RGBDFrame) -> tuple[np.ndarray, np.ndarray]:
    hit = frame.depth > 0
    return surface_points(frame.depth, hit, frame.camera)[0], hit


def _plane(depth: float, rgb: np.ndarray, pose: np.ndarray | None = None) -> RGBDFrame:
    h, w = rgb.shape[:2]
    cam = Camera(Camera.from_fov(w, h, 50.0), w, h, np.eye(4) if pose is None else pose)
    return RGBDFrame(rgb, np.full((h, w), depth, np.float32), cam, frame_id=f"plane{depth}")


def test_a_stored_frame_seen_from_its_own_camera_gives_back_its_colour(scene) -> None:
    frames = [scene.get_frame(i) for i in range(4)]
    views = ViewColour(views=1, width=frames[0].camera.width)  # kept at their own size
    for f in frames:
        views.add(f)
    assert len(views) == 4
    for i in (1, 2):
        f = frames[i]
        pts, hit = _points(f)
        assert views.nearest(f.camera, 1) == [i]
        rgb, weight, spread = views.colour(f.camera, pts)
        seen = (weight > 0).numpy()
        assert seen.mean() > 0.99  # its own depth agrees with the points: all seen
        truth = f.rgb[hit].astype(np.float32) / 255.0
        assert np.abs(rgb.numpy()[seen] - truth[seen]).max() < 1e-5
        assert spread.abs().max() < 1e-6  # one frame: no spread


def test_a_point_behind_what_a_frame_saw_takes_no_colour_from_it() -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # a red wall 2 m in front of the camera
    views = ViewColour(views=2, width=64)
    views.add(_plane(2.0, rgb))
    cam = _plane(2.0, rgb).camera
    on = np.array([[0.0, 0.0, 2.0], [0.1, -0.1, 2.1]])  # on the wall (5 % off: within 0.1)
    behind = np.array([[0.0, 0.0, 3.0], [0.2, 0.1, 2.5]])  # hidden by it
    outside = np.array([[10.0, 0.0, 2.0], [0.0, 0.0, -1.0]])  # off the image, behind the camera
    colour, weight, _ = views.colour(cam, np.concatenate([on, behind, outside]))
    assert (weight[:2] > 0).all() and (weight[2:] == 0).all()
    assert torch.allclose(colour[:2], torch.tensor([200 / 255.0, 0.0, 0.0]).expand(2, 3))
    assert (colour[2:] == 0).all()
    # a frame with no depth measurement there cannot vouch for a point either
    hole = _plane(2.0, rgb)
    hole.depth[:] = 0.0
    empty = ViewColour(views=2, width=64)
    empty.add(hole)
    assert (empty.colour(cam, on)[1] == 0).all()


def test_tsdf_spread_is_the_variance_of_the_frames_fusion_observations() -> None:
    """A point 1.9 m in front of four frames' walls at 2.0, 2.1, 1.8 and 1.5 m, truncation
    0.2 m: the fusion would observe 0.5, 1 (free: clipped), -0.5 and nothing (0.4 m behind the
    last wall, occluded); the spread is those three observations' variance."""
    rgb = np.zeros((48, 64, 3), np.uint8)
    views = ViewColour(views=1, width=64)
    for d in (2.0, 2.1, 1.8, 1.5):
        views.add(_plane(d, rgb))
    pts = np.array([[0.0, 0.0, 1.9], [10.0, 0.0, 1.9], [0.0, 0.0, 1.45]])
    spread, count = views.tsdf_spread(pts, 0.2)
    obs = np.array([0.5, 1.0, -0.5])
    assert count.tolist() == [3, 0, 4]
    assert spread[0].item() == pytest.approx(obs.var(), rel=1e-5)  # population variance
    assert spread[1] == 0  # no frame sees a point off their images
    # in front of every wall: free space everywhere but the nearest, (1.5 - 1.45) / 0.2
    assert spread[2].item() == pytest.approx(np.array([1, 1, 1, 0.25]).var(), rel=1e-5)
    # with a camera, the tsdf_views frames nearest it: the two walls at the target's position
    near = ViewColour(views=1, width=64, tsdf_views=2)
    for d, x in ((2.1, 0.3), (2.0, 0.0), (1.5, 0.3), (1.8, 0.0)):
        pose = np.eye(4)
        pose[0, 3] = x
        near.add(_plane(d, rgb, pose))
    s2, c2 = near.tsdf_spread(pts[:1], 0.2, _plane(2.0, rgb).camera)
    assert c2.item() == 2 and s2.item() == pytest.approx(np.array([0.5, -0.5]).var(), rel=1e-5)
    assert near.tsdf_spread(pts[:1], 0.2)[1].item() == 3  # all four: the wall at 2.1 m too
    one = ViewColour(views=1, width=64)
    one.add(_plane(2.0, rgb))
    s1, c1 = one.tsdf_spread(pts[:1], 0.2)
    assert c1.item() == 1 and s1.item() == 0  # one observation: no spread
    with pytest.raises(InputError, match="truncation"):
        views.tsdf_spread(pts, 0.0)
    with pytest.raises(InputError, match="points"):
        views.tsdf_spread(np.zeros((3, 2)), 0.2)


def test_frames_are_blended_by_the_angle_to_the_target_ray() -> None:
    """Two frames of a wall, one red at the target's own position, one blue 1 m to the side:
    the blend leans to the frame whose ray is nearer the target's (1 / (angle + 5 degrees))."""
    h, w = 48, 64
    red, blue = np.zeros((h, w, 3), np.uint8), np.zeros((h, w, 3), np.uint8)
    red[..., 0], blue[..., 2] = 255, 255
    side = np.eye(4)
    side[0, 3] = 1.0
    views = ViewColour(views=2, width=w)
    views.add(_plane(4.0, red))
    views.add(_plane(4.0, blue, side))
    cam = _plane(4.0, red).camera
    colour, weight, spread = views.colour(cam, np.array([[0.5, 0.0, 4.0]]))
    a_red = 0.0  # the red frame's ray is the target's own
    a_blue = 2 * np.arctan(0.5 / 4.0)  # from x=1 to the point at x=0.5, 4 m away
    eps = np.radians(5.0)
    w_red, w_blue = 1 / (a_red + eps), 1 / (a_blue + eps)
    assert float(weight[0]) == pytest.approx(w_red + w_blue, rel=1e-4)
    assert float(colour[0, 0]) == pytest.approx(w_red / (w_red + w_blue), rel=1e-4)
    assert float(colour[0, 2]) == pytest.approx(w_blue / (w_red + w_blue), rel=1e-4)
    # the spread about the blend: per channel p (1 - p) for weights p, 1 - p of 1 and 0
    p = w_red / (w_red + w_blue)
    assert float(spread[0]) == pytest.approx((2 * p * (1 - p)) / 3, rel=1e-4)


def test_the_store_stays_within_max_frames_and_spread_over_the_stream() -> None:
    rgb = np.full((24, 32, 3), 90, np.uint8)
    views = ViewColour(views=2, width=16, max_frames=4)
    for i in range(10):
        pose = np.eye(4)
        pose[0, 3] = 0.1 * i
        views.add(_plane(1.0 + i, rgb, pose))
    # kept 0..4, thinned to 0, 2, 4 (every 2nd from then on): 6, then 8 -> thinned to 0, 4, 8
    assert len(views) == 3 and views.keep_every == 4 and views.seen == 10
    assert [f.depth.mean().item() for f in views._frames] == pytest.approx([1.0, 5.0, 9.0])
    # resized to the working width, the camera with it
    assert views._frames[0].rgb.shape == (3, 12, 16)
    assert views._frames[0].depth_camera.width == 16
    assert 0 < views.memory_bytes == 3 * 12 * 16 * 4 * 4


def test_bad_settings_are_refused_with_the_key() -> None:
    assert check_settings(None)["views"] == 8
    assert check_settings({"views": 0})["views"] == 0
    for key, bad in (
        ("views", -1),
        ("views", 2.5),
        ("width", 4),
        ("max_frames", True),
        ("tsdf_views", 1),
        ("depth_tolerance", 0.0),
        ("depth_tolerance", 1.5),
        ("depth_tolerance", "x"),
    ):
        with pytest.raises(ConfigError, match=f"view_colour.{key}"):
            check_settings({key: bad})
    with pytest.raises(ConfigError, match="unknown key"):
        check_settings({"view": 4})
    with pytest.raises(ConfigError, match="views must be >= 1"):
        ViewColour(views=0)
    with pytest.raises(InputError, match=r"\(N, 3\)"):
        ViewColour().colour(_plane(1.0, np.zeros((8, 8, 3), np.uint8)).camera, np.zeros((3, 2)))


@pytest.mark.parametrize("storage", ["dense", "sparse"])
def test_the_field_renders_colour_from_its_frames_and_keeps_its_own_in_rgb_field(
    tiny_model, scene, storage: str
) -> None:
    from uniffield.field import FeatureField
    from uniffield.field.sparse import SparseFeatureField
    from uniffield.training.data import scene_grid

    grid = scene_grid(scene, 0.12, 2)
    kind = FeatureField if storage == "dense" else SparseFeatureField
    plain = kind(tiny_model, grid)
    viewed = kind(tiny_model, grid)
    views = viewed.attach_views(ViewColour(views=1, width=160))
    frames = [scene.get_frame(i) for i in range(3)]
    for f in frames:
        plain.integrate(f)
        viewed.integrate(f)
    bad = RGBDFrame(frames[0].rgb, -frames[0].depth, frames[0].camera, frame_id="bad")
    with pytest.raises(InputError, match="negative"):
        viewed.integrate(bad)
    assert len(views) == 3  # the refused frame was not kept
    cam = frames[1].camera
    a = plain.render(cam, ["rgb", "u_rgb", "u_rgb_field", "surface_depth"], fast=True)
    b = viewed.render(cam, ["rgb", "rgb_field", "u_rgb_views", "u_rgb", "u_rgb_field"], fast=True)
    np.testing.assert_array_equal(a["u_rgb_field"], a["u_rgb"])  # no frames: the head's
    np.testing.assert_allclose(b["rgb_field"], a["rgb"], atol=1e-6)  # the head's own colour
    hit = a["surface_depth"][..., 0] > 0
    pts = surface_points(a["surface_depth"][..., 0], hit, cam)[0]
    colour, weight, spread = views.colour(cam, pts)
    seen = (weight > 0).numpy()
    assert seen.mean() > 0.5  # the frame's own camera: most of its surface is seen
    got = b["rgb"][hit]
    np.testing.assert_allclose(got[seen], colour.numpy()[seen], atol=1e-6)
    np.testing.assert_allclose(got[~seen], a["rgb"][hit][~seen], atol=1e-6)
    np.testing.assert_allclose(b["rgb"][~hit], a["rgb"][~hit], atol=1e-6)
    u = b["u_rgb_views"][..., 0]
    np.testing.assert_allclose(u[hit][seen], np.log(spread.numpy()[seen] + 1e-4), rtol=1e-5)
    assert (u[~hit] == np.float32(np.log(0.25))).all() and (u[hit][~seen] == u[~hit][0]).all()
    # u_rgb is the uncertainty of the colour shown: the frames' where they see the surface
    np.testing.assert_allclose(b["u_rgb_field"], a["u_rgb"], atol=1e-6)
    u_shown, u_head = b["u_rgb"][..., 0], a["u_rgb"][..., 0]
    np.testing.assert_array_equal(u_shown[hit][seen], u[hit][seen])
    np.testing.assert_allclose(u_shown[hit][~seen], u_head[hit][~seen], atol=1e-6)
    np.testing.assert_allclose(u_shown[~hit], u_head[~hit], atol=1e-6)
    assert np.abs(u_shown[hit][seen] - u_head[hit][seen]).max() > 0.1
    # the field's render at a frame's camera is near that frame, the head's is blurred
    truth = frames[1].rgb[hit].astype(np.float32) / 255.0
    err_views = np.abs(got[seen] - truth[seen]).mean()
    err_head = np.abs(a["rgb"][hit][seen] - truth[seen]).mean()
    assert err_views < 0.5 * err_head
    # u_tsdf: the frames' TSDF spread where at least two observe the surface, the head's
    # elsewhere; u_tsdf_field the head's
    c = viewed.render(cam, ["u_tsdf", "u_tsdf_views", "u_tsdf_field"], fast=True)
    head = plain.render(cam, ["u_tsdf"], fast=True)["u_tsdf"][..., 0]
    np.testing.assert_allclose(c["u_tsdf_field"][..., 0], head, atol=1e-6)
    t_spread, t_count = views.tsdf_spread(pts, viewed.truncation, cam)
    two = (t_count >= 2).numpy()
    assert two.mean() > 0.5  # three frames of one scene: most of the surface seen twice
    u_t, u_v = c["u_tsdf"][..., 0], c["u_tsdf_views"][..., 0]
    np.testing.assert_allclose(
        u_v[hit][two], np.log(t_spread.numpy()[two] + 1e-4), rtol=1e-5, atol=1e-5
    )
    np.testing.assert_array_equal(u_t[hit][two], u_v[hit][two])
    np.testing.assert_allclose(u_t[hit][~two], head[hit][~two], atol=1e-6)
    np.testing.assert_allclose(u_t[~hit], head[~hit], atol=1e-6)
    assert (u_v[~hit] == 0).all()  # log(1): no frame observes a surface there
    with pytest.raises(InputError, match="ViewColour"):
        viewed.attach_views("frames")  # type: ignore[arg-type]
    assert viewed.attach_views(None) is None and viewed.views is None
