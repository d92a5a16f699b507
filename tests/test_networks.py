"""The learned field's networks: the 3D U-Net refiner, decoder heads, volume sampling, ResNetFPN."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch import nn

from uniffield.encoders.fpn import ResNetFPN
from uniffield.errors import ConfigError, InputError
from uniffield.interfaces import Encoder, Head, Refiner
from uniffield.networks.heads import FieldHeads, MLPHead, soft_clamp
from uniffield.networks.sampling import sample_volume
from uniffield.networks.unet3d import (
    UNet3D,
    count_parameters,
    enable_mc_dropout,
    receptive_interval,
)


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


# --------------------------------------------------------------------------------------- UNet3D


@pytest.mark.parametrize(
    ("norm", "upsample", "depth"),
    [
        ("batch", "trilinear", 2),
        ("instance", "trilinear", 2),
        ("group", "transpose", 2),
        ("none", "transpose", 1),
        ("batch", "trilinear", 3),
        ("none", "trilinear", 0),
    ],
)
def test_unet3d_shapes_odd_sizes(norm: str, upsample: str, depth: int) -> None:
    net = UNet3D(7, 5, base_channels=4, depth=depth, norm=norm, upsample=upsample)
    for size in [(13, 10, 7), (8, 8, 8), (9, 3, 5)]:
        out = net(torch.randn(2, 7, *size))
        assert out.shape == (2, 5, *size)
        assert torch.isfinite(out).all()
    assert isinstance(net, Refiner)
    assert (net.in_channels, net.out_channels, net.multiple_of) == (7, 5, 2**depth)
    assert net.local == (norm in ("batch", "none"))


def test_unet3d_tiny_volume_eval() -> None:
    net = UNet3D(3, 2, base_channels=4, depth=2).eval()
    assert net(torch.randn(1, 3, 1, 1, 1)).shape == (1, 2, 1, 1, 1)


def test_unet3d_bad_input_and_config() -> None:
    net = UNet3D(4, 2, base_channels=4, depth=1)
    with pytest.raises(InputError, match=r"\(B, 4, X, Y, Z\)"):
        net(torch.randn(1, 3, 8, 8, 8))
    with pytest.raises(InputError):
        net(torch.randn(4, 8, 8, 8))
    for kw in [{"norm": "layer"}, {"depth": -1}, {"dropout": 1.0}, {"upsample": "nearest"}]:
        with pytest.raises(ConfigError):
            UNet3D(4, 2, **kw)
    with pytest.raises(ConfigError):
        UNet3D(0, 2)


def test_unet3d_gradients_flow() -> None:
    net = UNet3D(5, 3, base_channels=4, depth=2, dropout=0.1, upsample="transpose")
    x = torch.randn(1, 5, 11, 9, 6, requires_grad=True)
    net(x).square().mean().backward()
    assert x.grad is not None and x.grad.abs().sum() > 0
    for name, p in net.named_parameters():
        assert p.grad is not None, f"{name} has no gradient"
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"{name} has a zero gradient"


def test_unet3d_parameter_counts_cpu_configs() -> None:
    counts = {}
    for base, depth in [(8, 2), (16, 2), (8, 3)]:
        n = count_parameters(UNet3D(37, 16, base_channels=base, depth=depth))
        counts[f"unet3d base={base} depth={depth}"] = n
        assert n < 1_000_000, f"UNet3D base={base} depth={depth} has {n} parameters"
    counts["resnet_fpn default"] = count_parameters(ResNetFPN())
    counts["field_heads in=16 feature=16"] = count_parameters(FieldHeads(16, 16))
    for name, n in counts.items():
        print(f"{name}: {n:,} parameters")
    assert counts["resnet_fpn default"] < 1_000_000


def test_dropout_eval_deterministic_mc_stochastic() -> None:
    net = UNet3D(4, 3, base_channels=4, depth=2, dropout=0.3)
    net.train()
    net(torch.randn(2, 4, 8, 8, 8))  # give batch norm non-trivial running statistics
    net.eval()
    x = torch.randn(1, 4, 9, 7, 6)
    with torch.no_grad():
        torch.testing.assert_close(net(x), net(x), rtol=0, atol=0)
        n = enable_mc_dropout(net)
        assert n == len(net.down) + len(net.dec)
        bn = [m for m in net.modules() if isinstance(m, nn.BatchNorm3d)]
        before = [m.running_mean.clone() for m in bn]
        a, b = net(x), net(x)
    assert not torch.allclose(a, b), "MC dropout should draw a new mask per pass"
    for m in net.modules():
        is_dropout = isinstance(m, nn.Dropout3d)
        assert m.training == is_dropout or m is net, type(m).__name__
    assert not any(m.training for m in bn)
    for m, r in zip(bn, before):
        torch.testing.assert_close(m.running_mean, r, rtol=0, atol=0)
    # without dropout the network is deterministic even in MC mode
    plain = UNet3D(4, 3, base_channels=4, depth=2, dropout=0.0).eval()
    enable_mc_dropout(plain)
    with torch.no_grad():
        torch.testing.assert_close(plain(x), plain(x), rtol=0, atol=0)


def _empirical_reach(net: UNet3D, n: int) -> tuple[int, int]:
    """Offsets ``d`` such that output ``o`` changes when input ``o + d`` is perturbed (X axis)."""
    c = net.in_channels
    x = torch.randn(1, c, n, 4, 3, dtype=torch.float64)
    with torch.no_grad():
        y0 = net(x)
        lo = hi = 0
        for p in range(n // 2, n // 2 + net.multiple_of):  # every phase of the stride-2 grids
            x2 = x.clone()
            x2[0, :, p] += torch.randn(c, 4, 3, dtype=torch.float64)
            changed = (net(x2) - y0).abs().amax(dim=(0, 1, 3, 4)) > 0
            offsets = p - changed.nonzero().flatten()
            lo, hi = min(lo, int(offsets.min())), max(hi, int(offsets.max()))
    return lo, hi


@pytest.mark.parametrize(
    ("depth", "upsample", "norm"),
    [(1, "trilinear", "none"), (2, "trilinear", "batch"), (2, "transpose", "none")],
)
def test_receptive_field_empirical(depth: int, upsample: str, norm: str) -> None:
    net = UNet3D(3, 2, base_channels=2, depth=depth, norm=norm, upsample=upsample).double()
    net.eval()
    lo, hi = receptive_interval(depth, upsample)
    r = net.receptive_radius
    assert r == max(-lo, hi) and net.receptive_field == hi - lo + 1
    # changes stay within the interval, and reach its ends: the bound is tight
    assert _empirical_reach(net, 2 * r + 2 * net.multiple_of + 2) == (lo, hi)


def test_receptive_field_default_config() -> None:
    net = UNet3D(37, 16, base_channels=16, depth=2)
    assert (net.receptive_radius, net.receptive_field) == (23, 44)


def test_chunked_refinement_matches_full_volume() -> None:
    """A chunk with ``receptive_radius`` of halo, its origin on ``multiple_of``, is exact inside."""
    net = UNet3D(3, 2, base_channels=2, depth=2).double().eval()
    r, m = net.receptive_radius, net.multiple_of
    x = torch.randn(1, 3, 120, 5, 4, dtype=torch.float64)
    with torch.no_grad():
        full = net(x)
        start = 8  # a multiple of m
        stop = start + 2 * r + 17  # an odd chunk length: padded inside
        chunk = net(x[:, :, start:stop])
    assert start % m == 0
    torch.testing.assert_close(
        chunk[:, :, r : stop - start - r], full[:, :, start + r : stop - r], rtol=0, atol=1e-12
    )


def test_instance_norm_is_not_local() -> None:
    net = UNet3D(2, 2, base_channels=2, depth=1, norm="instance").double().eval()
    x = torch.randn(1, 2, 64, 3, 3, dtype=torch.float64)
    x2 = x.clone()
    x2[0, :, -1] += 5.0
    with torch.no_grad():
        assert (net(x2) - net(x))[0, :, 0].abs().max() > 0
    assert not net.local


def test_unet3d_weights_round_trip(tmp_path) -> None:
    net = UNet3D(4, 3, base_channels=4, depth=2).eval()
    path = tmp_path / "unet.pt"
    torch.save(net.state_dict(), path)
    other = UNet3D(4, 3, base_channels=4, depth=2, weights=str(path)).eval()
    x = torch.randn(1, 4, 9, 8, 7)
    with torch.no_grad():
        torch.testing.assert_close(other(x), net(x), rtol=0, atol=0)
    with pytest.raises(InputError, match="missing keys|size mismatch"):
        UNet3D(4, 3, base_channels=8, depth=2, weights=str(path))
    with pytest.raises(InputError, match="not found"):
        UNet3D(4, 3, weights=str(tmp_path / "nope.pt"))


# ---------------------------------------------------------------------------------------- heads


def _wild(head: MLPHead) -> MLPHead:
    """Large random weights everywhere, so the output activations and clamps are exercised."""
    with torch.no_grad():
        for p in head.parameters():
            p.normal_(0.0, 10.0)
    return head


@pytest.mark.parametrize("output", ["sigmoid", "tanh", "none", "normalize"])
def test_mlp_head_ranges(output: str) -> None:
    head = _wild(MLPHead(16, 4, hidden=32, layers=2, output=output, logvar_range=(-6.0, 4.0)))
    z = 50.0 * torch.randn(500, 16)
    mean, logvar = head(z)
    assert mean.shape == (500, 4) and logvar.shape == (500, 1)
    assert isinstance(head, Head) and head.out_dim == 4
    assert torch.isfinite(mean).all() and torch.isfinite(logvar).all()
    assert logvar.min() >= -6.0 and logvar.max() <= 4.0
    assert logvar.min() < -5.0 and logvar.max() > 3.0  # the clamp is reached, softly
    if output == "sigmoid":
        assert mean.min() >= 0.0 and mean.max() <= 1.0
    if output == "tanh":
        assert mean.min() >= -1.0 and mean.max() <= 1.0
    if output == "normalize":
        torch.testing.assert_close(mean.norm(dim=-1), torch.ones(500))


def test_mlp_head_initial_logvar_zero_and_leading_dims() -> None:
    head = MLPHead(8, 3, layers=0)
    mean, logvar = head(torch.randn(2, 5, 8))
    assert mean.shape == (2, 5, 3) and logvar.shape == (2, 5, 1)
    torch.testing.assert_close(logvar, torch.zeros(2, 5, 1))
    with pytest.raises(InputError, match=r"\(N, 8\)"):
        head(torch.randn(4, 7))
    for kw in [{"output": "relu"}, {"activation": "swish"}, {"logvar_range": (1.0, 0.0)}]:
        with pytest.raises(ConfigError):
            MLPHead(8, 3, **kw)


def test_soft_clamp() -> None:
    x = torch.linspace(-100, 100, 1001)
    y = soft_clamp(x, -10.0, 10.0)
    assert y.min() >= -10.0 and y.max() <= 10.0  # float32 tanh saturates onto the bounds
    assert (y[1:] >= y[:-1]).all()  # monotone
    assert (y[1:] > y[:-1])[400:600].all()  # strictly, away from saturation
    torch.testing.assert_close(
        soft_clamp(torch.tensor([0.0, 0.5]), -10, 10), torch.tensor([0, 0.5]), atol=1e-3, rtol=0
    )


def test_field_heads_outputs_and_gradients() -> None:
    heads = FieldHeads(in_dim=12, feature_dim=6, hidden=16, layers=2)
    for p in heads.parameters():  # the log-variance branches start at zero: wake them up
        nn.init.normal_(p, 0.0, 0.5)
    z = torch.randn(30, 12, requires_grad=True)
    out = heads(z)
    assert set(out) == {"rgb", "rgb_logvar", "feature", "feature_logvar", "tsdf", "tsdf_logvar"}
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes == {
        "rgb": (30, 3),
        "rgb_logvar": (30, 1),
        "feature": (30, 6),
        "feature_logvar": (30, 1),
        "tsdf": (30, 1),
        "tsdf_logvar": (30, 1),
    }
    assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    assert out["tsdf"].min() >= -1 and out["tsdf"].max() <= 1
    assert heads.out_dim == 3 + 6 + 1 and isinstance(heads, Head)
    sum(v.sum() for v in out.values()).backward()
    for name, p in heads.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_field_heads_feature_disabled(tmp_path) -> None:
    heads = FieldHeads(in_dim=8, feature_dim=0)
    assert heads.feature is None and heads.out_dim == 4
    out = heads(torch.randn(5, 8))
    assert out["feature"] is None and out["feature_logvar"] is None
    assert out["rgb"].shape == (5, 3) and out["tsdf"].shape == (5, 1)
    assert not any(k.startswith("feature") for k in heads.state_dict())
    path = tmp_path / "heads.pt"
    torch.save(heads.state_dict(), path)
    again = FieldHeads(in_dim=8, feature_dim=0, weights=str(path))
    z = torch.randn(5, 8)
    torch.testing.assert_close(again(z)["rgb"], heads(z)["rgb"], rtol=0, atol=0)
    with pytest.raises(InputError):
        FieldHeads(in_dim=8, feature_dim=4, weights=str(path))


def test_field_heads_normalized_features() -> None:
    heads = FieldHeads(in_dim=8, feature_dim=5, feature_output="normalize")
    f = heads(torch.randn(7, 8))["feature"]
    torch.testing.assert_close(f.norm(dim=-1), torch.ones(7))


# ------------------------------------------------------------------------------------- sampling


def _trilinear_reference(volume: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Hand-written trilinear interpolation: ``(C, X, Y, Z)`` at ``(N, 3)`` inside points."""
    dims = volume.shape[1:]
    out = torch.zeros(points.shape[0], volume.shape[0], dtype=volume.dtype)
    for n, p in enumerate(points.tolist()):
        base = [min(max(math.floor(p[a]), 0), max(dims[a] - 2, 0)) for a in range(3)]
        frac = [p[a] - base[a] for a in range(3)]
        for corner in itertools.product((0, 1), repeat=3):
            idx = [min(base[a] + corner[a], dims[a] - 1) for a in range(3)]
            w = 1.0
            for a in range(3):
                w *= frac[a] if corner[a] else 1.0 - frac[a]
            out[n] += w * volume[:, idx[0], idx[1], idx[2]]
    return out


def test_sample_volume_matches_hand_written_trilinear() -> None:
    vol = torch.randn(2, 3, 5, 4, 6, dtype=torch.float64)  # X != Y != Z catches axis swaps
    dims = torch.tensor([5, 4, 6], dtype=torch.float64)
    pts = torch.rand(2, 40, 3, dtype=torch.float64) * (dims - 1)
    values, valid = sample_volume(vol, pts)
    assert values.shape == (2, 40, 3) and valid.shape == (2, 40) and valid.all()
    for b in range(2):
        torch.testing.assert_close(
            values[b], _trilinear_reference(vol[b], pts[b]), atol=1e-6, rtol=0
        )


def test_sample_volume_voxel_centres_and_linear_field() -> None:
    vol = torch.randn(1, 2, 4, 3, 5)
    idx = torch.stack(
        torch.meshgrid(torch.arange(4), torch.arange(3), torch.arange(5), indexing="ij"), -1
    ).view(1, -1, 3)
    values, valid = sample_volume(vol, idx.float())
    assert valid.all()
    torch.testing.assert_close(values[0], vol[0].reshape(2, -1).T, atol=1e-6, rtol=0)
    # a linear field a*x + b*y + c*z is reproduced exactly: each axis is where it should be
    g = idx.view(4, 3, 5, 3).float()
    lin = (1.0 * g[..., 0] + 10.0 * g[..., 1] + 100.0 * g[..., 2])[None, None]
    pts = torch.tensor([[[0.5, 0.0, 0.0], [0.0, 1.25, 0.0], [0.0, 0.0, 3.75], [2.2, 1.1, 0.3]]])
    got = sample_volume(lin, pts).values[0, :, 0]
    torch.testing.assert_close(got, pts[0] @ torch.tensor([1.0, 10.0, 100.0]), atol=1e-4, rtol=0)


def test_sample_volume_outside_is_zero_and_invalid() -> None:
    vol = torch.rand(1, 2, 4, 4, 4) + 1.0
    pts = torch.tensor([[[-0.5, 1, 1], [1, 3.2, 1], [1, 1, 9], [-3, -3, -3], [3, 3, 3], [0, 0, 0]]])
    values, valid = sample_volume(vol, pts)
    assert valid.tolist() == [[False, False, False, False, True, True]]
    assert (values[0, :4] == 0).all() and (values[0, 4:] > 0).all()
    border = sample_volume(vol, pts, padding_mode="border").values
    torch.testing.assert_close(border[0, 0], vol[0, :, 0, 1, 1])  # clamped to the edge


def test_sample_volume_matches_numpy_geometry_helper() -> None:
    from uniffield.geometry.mesh import trilinear_sample

    vol = np.random.default_rng(0).normal(size=(3, 6, 5, 4)).astype(np.float32)
    pts = np.random.default_rng(1).uniform(-1.0, 6.0, size=(50, 3)).astype(np.float32)
    ref = trilinear_sample(vol, pts)  # clamps into the volume
    got = sample_volume(torch.from_numpy(vol)[None], torch.from_numpy(pts)[None], "border")
    torch.testing.assert_close(got.values[0], torch.from_numpy(ref), atol=1e-5, rtol=0)


def test_sample_volume_gradients_and_errors() -> None:
    vol = torch.randn(1, 2, 5, 5, 5, requires_grad=True)
    pts = (torch.rand(1, 10, 3) * 4).requires_grad_()
    sample_volume(vol, pts).values.sum().backward()
    assert vol.grad is not None and vol.grad.abs().sum() > 0
    assert pts.grad is not None and torch.isfinite(pts.grad).all()
    with pytest.raises(InputError):
        sample_volume(vol, torch.zeros(2, 10, 3))
    with pytest.raises(InputError):
        sample_volume(vol[0], torch.zeros(1, 10, 3))
    with pytest.raises(InputError):
        sample_volume(vol, torch.zeros(1, 10, 2))


@given(
    dims=st.tuples(*[st.integers(1, 5)] * 3),
    seed=st.integers(0, 2**16),
)
def test_sample_volume_property_inside(dims: tuple[int, int, int], seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    vol = torch.randn(1, 2, *dims, generator=g, dtype=torch.float64)
    pts = torch.rand(1, 8, 3, generator=g, dtype=torch.float64) * (
        torch.tensor(dims, dtype=torch.float64) - 1
    )
    values, valid = sample_volume(vol, pts)
    assert valid.all()
    torch.testing.assert_close(values[0], _trilinear_reference(vol[0], pts[0]), atol=1e-6, rtol=0)


# -------------------------------------------------------------------------------------- encoder


@pytest.mark.parametrize("stride", [2, 4, 8, 16])
def test_resnet_fpn_shapes(stride: int) -> None:
    enc = ResNetFPN(out_channels=8, stride=stride, layers=(1, 1, 1), width=8).eval()
    assert isinstance(enc, Encoder) and (enc.out_channels, enc.stride) == (8, stride)
    with torch.no_grad():
        for h, w in [(120, 160), (160, 120), (97, 61), (5, 3)]:
            out = enc(torch.rand(2, 3, h, w))
            assert out.shape == (2, 8, math.ceil(h / stride), math.ceil(w / stride)), (h, w)


def test_resnet_fpn_default_and_gradients() -> None:
    enc = ResNetFPN()
    assert (enc.out_channels, enc.stride) == (32, 4)
    x = torch.rand(1, 3, 61, 83)
    out = enc(x)
    assert out.shape == (1, 32, 16, 21)
    out.square().mean().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_resnet_fpn_errors() -> None:
    with pytest.raises(ConfigError, match="stride"):
        ResNetFPN(stride=3)
    with pytest.raises(ConfigError, match="stride"):
        ResNetFPN(stride=32, layers=(1, 1, 1))
    with pytest.raises(ConfigError):
        ResNetFPN(layers=())
    with pytest.raises(InputError):
        ResNetFPN()(torch.rand(1, 1, 32, 32))


def test_resnet_fpn_weights_round_trip(tmp_path) -> None:
    enc = ResNetFPN(out_channels=8, layers=(1, 1), width=8)
    enc.train()
    enc(torch.rand(2, 3, 32, 32))  # non-trivial batch-norm buffers
    enc.eval()
    path = tmp_path / "fpn.pt"
    torch.save(enc.state_dict(), path)
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert set(state) == set(enc.state_dict())
    again = ResNetFPN(out_channels=8, layers=(1, 1), width=8, weights=str(path)).eval()
    x = torch.rand(1, 3, 40, 30)
    with torch.no_grad():
        torch.testing.assert_close(again(x), enc(x), rtol=0, atol=0)
    with pytest.raises(InputError):
        ResNetFPN(out_channels=8, layers=(1, 1, 1), width=8, weights=str(path))
    bad = tmp_path / "bad.pt"
    torch.save([1, 2, 3], bad)
    with pytest.raises(InputError, match="state dict"):
        ResNetFPN(out_channels=8, layers=(1, 1), width=8, weights=str(bad))
