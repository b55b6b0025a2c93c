"""SDS in x0 form (castex.guidance.sds): schedule, weightings, CFG, loss gradient — closed forms."""

from __future__ import annotations

import math

import pytest
import torch

from castex.guidance.base import to_model_space
from castex.guidance.reference import if_alphas_cumprod
from castex.guidance.sds import (SDSGuidance, add_noise, cfg_combine, predict_x0, sample_timestep, sds_loss,
                                 t_window, weight)


def test_window_hits_its_endpoints():
    # DESIGN §4: t_max 980 -> 500, t_min 300 -> 200 (of 1000) from progress 0 to 1.
    assert t_window(0.0) == (300, 980)
    assert t_window(1.0) == (200, 500)
    # shrinks with sqrt(progress): at 0.25, sqrt = 0.5 -> halfway.
    assert t_window(0.25) == (250, 740)
    assert t_window(0.0, t_max=(0.9, 0.6), t_min=(0.4, 0.1)) == (400, 900)
    assert t_window(1.0, t_max=(0.9, 0.6), t_min=(0.4, 0.1)) == (100, 600)


def test_sampled_t_covers_exactly_the_window():
    g = torch.Generator().manual_seed(0)
    for progress, (lo, hi) in ((0.0, (300, 980)), (1.0, (200, 500))):
        ts = [sample_timestep(progress, (0.98, 0.5), (0.3, 0.2), 1000, g) for _ in range(20000)]
        assert min(ts) == lo and max(ts) == hi


@pytest.mark.parametrize("kind,expected", [("castex", math.sqrt(0.64 * 0.36)), ("sds", 0.64), ("uniform", 1.0)])
def test_weightings(kind, expected):
    assert weight(0.36, kind) == pytest.approx(expected, rel=1e-12)


def test_unknown_weighting_is_rejected():
    with pytest.raises(ValueError, match="unknown weighting"):
        weight(0.5, "nope")


def test_x0_inverts_the_forward_process():
    g = torch.Generator().manual_seed(1)
    x = torch.rand(2, 3, 8, 8, generator=g) * 2 - 1
    eps = torch.randn(2, 3, 8, 8, generator=g)
    for ab in (0.99, 0.5, 0.02):
        x_t = add_noise(x, eps, ab)
        assert torch.allclose(predict_x0(x_t, eps, ab, clamp=False), x, atol=1e-5)
    # clamped to [-1, 1]
    assert predict_x0(torch.full((1, 3, 2, 2), 5.0), torch.zeros(1, 3, 2, 2), 0.5).max() == 1.0


def test_cfg_combine_closed_form():
    g = torch.Generator().manual_seed(2)
    u, c = torch.randn(2, 3, 4, 4, generator=g), torch.randn(2, 3, 4, 4, generator=g)
    # u + 1·(c − u) is c up to one float rounding
    assert torch.allclose(cfg_combine(u, c, 1.0), c, atol=1e-6, rtol=0)
    assert torch.equal(cfg_combine(u, c, 0.0), u)
    assert torch.allclose(cfg_combine(u, c, 15.0), 15 * c - 14 * u, atol=1e-5)


def test_sds_loss_gradient_is_w_times_residual_over_batch():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(4, 3, 8, 8, generator=g, requires_grad=True)
    x0 = torch.randn(4, 3, 8, 8, generator=g)
    w = 0.37
    sds_loss(x, x0, w).backward()
    assert torch.allclose(x.grad, w * (x.detach() - x0) / 4, atol=1e-7)


class _RandomEps(SDSGuidance):
    """A stand-in model whose ε̂ is arbitrary noise: the gradient identity must hold for any ε̂."""

    def __init__(self, weighting="castex"):
        self.resolution, self.device = 16, torch.device("cpu")
        self.alphas_cumprod = if_alphas_cumprod()
        self.cfg_scale, self.weighting, self.t_max, self.t_min = 1.0, weighting, (0.98, 0.5), (0.3, 0.2)

    def predict_eps(self, x_t, t, embeddings, az, el, *, condition, views, generator):
        return torch.randn(x_t.shape, generator=generator), {}


@pytest.mark.parametrize("weighting", ["castex", "sds", "uniform"])
def test_guidance_gradient_wrt_images_equals_w_residual(weighting):
    guidance = _RandomEps(weighting)
    images = torch.rand(3, 3, 16, 16, generator=torch.Generator().manual_seed(4), requires_grad=True)
    out = guidance(images, None, torch.zeros(3), torch.zeros(3), 0.3, generator=torch.Generator().manual_seed(5))
    out.loss.backward()
    w = out.diagnostics["w"]
    assert w == pytest.approx(weight(out.diagnostics["alpha_bar"], weighting))
    assert out.diagnostics["alpha_bar"] == pytest.approx(float(if_alphas_cumprod()[int(out.diagnostics["t"])]))
    x = images.detach() * 2 - 1
    # model space x = 2·image − 1, so d loss / d image = 2 · w (x − x̂0) / B
    assert torch.allclose(images.grad, 2 * w * (x - out.x0) / 3, atol=1e-6)


def test_model_space_mapping_and_antialiased_resize():
    img = torch.rand(2, 3, 64, 64)
    assert torch.allclose(to_model_space(img, 64), img * 2 - 1)
    # a 1-pixel checkerboard shrunk 3x must average to grey, not alias into a pattern
    yy, xx = torch.meshgrid(torch.arange(192), torch.arange(192), indexing="ij")
    checker = ((yy + xx) % 2).float().expand(1, 3, 192, 192)
    small = to_model_space(checker, 64)
    assert small.shape == (1, 3, 64, 64)
    assert small.abs().max() < 0.2
    with pytest.raises(ValueError, match=r"\[B, 3, H, W\]"):
        to_model_space(torch.rand(1, 4, 8, 8), 8)
