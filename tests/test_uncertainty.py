"""The heteroscedastic loss, Bernoulli blending and the uncertainty-method classes."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from uniffield.errors import ConfigError, InputError
from uniffield.interfaces import UncertaintyMethod
from uniffield.uncertainty.heteroscedastic import (
    Heteroscedastic,
    PlainLoss,
    bernoulli_blend,
    heteroscedastic_loss,
)

CONF = Path(__file__).resolve().parents[1] / "uniffield" / "conf"


@pytest.mark.parametrize("plain_value", [1e-3, 0.07, 1.0, 4.0, 250.0])
def test_minimum_at_log_plain(plain_value: float) -> None:
    """For a fixed plain loss L: d/du = 0 at u = log L, where the loss is 0.5 * (1 + log L)."""
    plain = torch.tensor([plain_value], dtype=torch.float64)
    u = torch.tensor([[math.log(plain_value)]], dtype=torch.float64, requires_grad=True)
    loss = heteroscedastic_loss(plain, u)
    (grad,) = torch.autograd.grad(loss.sum(), u)
    loss = loss.detach()
    assert abs(float(grad)) < 1e-12
    assert float(loss) == pytest.approx(0.5 * (1 + math.log(plain_value)), rel=1e-12, abs=1e-12)
    for du in (-0.3, 0.3):
        assert float(heteroscedastic_loss(plain, u.detach() + du)) > float(loss)


def test_batch_optimum_is_log_mean_error() -> None:
    """One shared u over a batch: the mean loss is minimal at u = log(mean L)."""
    g = torch.Generator().manual_seed(0)
    plain = torch.rand(1000, 1, generator=g, dtype=torch.float64) * 3
    u = torch.log(plain.mean()).reshape(1, 1).requires_grad_(True)
    (grad,) = torch.autograd.grad(Heteroscedastic(p=1.0).loss(plain, u.expand(1000, 1)), u)
    assert abs(float(grad)) < 1e-12


def test_shapes_and_gradient_of_the_mean() -> None:
    plain = torch.rand(8, requires_grad=True)
    u = torch.zeros(8, 1)
    out = heteroscedastic_loss(plain, u)
    assert out.shape == (8,)  # (N, 1) log-variance for an (N,) loss: not broadcast to (N, N)
    assert heteroscedastic_loss(torch.rand(8, 3), u).shape == (8, 3)
    out.sum().backward()
    torch.testing.assert_close(plain.grad, torch.full((8,), 0.5))  # 0.5 * exp(-0)
    with pytest.raises(InputError):
        heteroscedastic_loss(torch.rand(8), torch.zeros(4, 1))


def test_blend_p0_p1_exact() -> None:
    g = torch.Generator().manual_seed(1)
    plain, uncertain = torch.rand(100, 3, generator=g), torch.rand(100, 3, generator=g)
    assert torch.equal(bernoulli_blend(plain, uncertain, 0.0, g), plain)
    assert torch.equal(bernoulli_blend(plain, uncertain, 1.0, g), uncertain)
    with pytest.raises(ConfigError):
        bernoulli_blend(plain, uncertain, 1.5)


def test_blend_half_mixes_per_sample() -> None:
    n = 20_000
    plain, uncertain = torch.zeros(n, 4), torch.ones(n, 4)
    out = bernoulli_blend(plain, uncertain, 0.5, torch.Generator().manual_seed(2))
    # one draw per sample, shared by its channels
    assert torch.equal(out.min(dim=1).values, out.max(dim=1).values)
    frac = float(out[:, 0].mean())
    # binomial: std sqrt(p (1 - p) / n) = 0.0035; allow 5 std
    assert abs(frac - 0.5) < 5 * math.sqrt(0.25 / n)
    # p = 0.2: the same check at another rate
    frac = float(bernoulli_blend(plain, uncertain, 0.2, torch.Generator().manual_seed(3)).mean())
    assert abs(frac - 0.2) < 5 * math.sqrt(0.16 / n)


def test_heteroscedastic_method() -> None:
    h = Heteroscedastic(p=0.5, seed=0)
    assert isinstance(h, UncertaintyMethod)
    g = torch.Generator().manual_seed(4)
    plain, u = torch.rand(64, 1, generator=g), torch.randn(64, 1, generator=g)
    loss = h.loss(plain, u)
    assert loss.ndim == 0
    assert torch.equal(loss, Heteroscedastic(p=0.5, seed=0).loss(plain, u))  # seeded: repeatable
    torch.testing.assert_close(Heteroscedastic(p=0.0).loss(plain, u), plain.mean())
    torch.testing.assert_close(
        Heteroscedastic(p=1.0).loss(plain, u), heteroscedastic_loss(plain, u).mean()
    )
    torch.testing.assert_close(h.loss(plain, None), plain.mean())  # no head: plain loss
    assert Heteroscedastic(p=1.0, reduction="none").loss(plain, u).shape == (64, 1)
    torch.testing.assert_close(
        Heteroscedastic(p=1.0, reduction="sum").loss(plain, u), heteroscedastic_loss(plain, u).sum()
    )
    uu = u.clone().requires_grad_(True)
    Heteroscedastic(p=1.0).loss(plain, uu).backward()
    assert torch.isfinite(uu.grad).all() and uu.grad.abs().sum() > 0
    with pytest.raises(ConfigError):
        Heteroscedastic(p=-0.1)
    with pytest.raises(ConfigError):
        Heteroscedastic(reduction="median")


def test_plain_loss_ignores_log_variance() -> None:
    plain = torch.rand(10, 2)
    m = PlainLoss()
    assert isinstance(m, UncertaintyMethod)
    torch.testing.assert_close(m.loss(plain, torch.randn(10, 1)), plain.mean())
    torch.testing.assert_close(m.loss(plain, None), plain.mean())
    torch.testing.assert_close(PlainLoss("sum").loss(plain), plain.sum())


def test_heteroscedastic_yaml_keys_build_the_method() -> None:
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / "uncertainty" / "heteroscedastic.yaml"))
    assert cfg.pop("name") == "heteroscedastic"
    assert Heteroscedastic(**cfg).p == cfg["p"]
