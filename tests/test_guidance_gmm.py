"""The Gaussian-mixture guidance model (castex.guidance.gmm): exact ε̂ at every t, CFG for real.

Known answers:
- ε̂(x_t) is E[ε | x_t]; estimated independently by Monte-Carlo (self-normalised
  importance sampling of x0 from the prior, weighted by the forward-process
  likelihood N(x_t; √ᾱ·x0, (1−ᾱ)I) — no Gaussian algebra), it must agree within
  1 % relative error at t ∈ {50, 300, 700, 950}, conditional and unconditional.
- SDS with prompt k on an explicit 64² image recovers component k and stays far
  from the others; CFG (s = 7.5 vs 1) at high t pushes the result away from the
  other components, by a measured amount.

Thresholds: measured values (deterministic, seeded) on the 2-core AMD EPYC CPU
dev machine, torch 2.13.0; asserted within ~3 dB below (above for "stays far").
"""

from __future__ import annotations

import math

import pytest
import torch

from castex import plugins
from castex.config import GuidanceConfig
from castex.errors import ConfigError
from castex.guidance.base import PromptEmbeddings
from castex.guidance.gmm import GMMGuidance, gmm_eps
from castex.guidance.reference import if_alphas_cumprod

PROMPTS = ["first", "second", "third"]


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one thread is faster, and far faster on a loaded shared machine."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    return 10 * math.log10(1.0 / float((a - b).pow(2).mean()))


def toy_targets(res: int = 64) -> torch.Tensor:
    """``[3, 3, res, res]`` three distinct smooth-plus-detail RGB images in [0.05, 0.95]."""
    yy, xx = torch.meshgrid(torch.linspace(0, 1, res), torch.linspace(0, 1, res), indexing="ij")
    a = torch.stack([xx, yy, 0.5 * (xx + yy)])
    b = torch.stack([1 - yy, 0.5 + 0.4 * torch.sin(6 * xx), xx * yy])
    c = torch.stack([0.5 + 0.4 * torch.cos(9 * yy), 1 - xx, 0.5 * torch.ones_like(xx)])
    t = torch.stack([a, b, c])
    return 0.05 + 0.9 * (0.7 * t + 0.3 * torch.rand(t.shape, generator=torch.Generator().manual_seed(0)))


def _embeddings(prompt: str) -> PromptEmbeddings:
    return PromptEmbeddings(prompt, "gmm", {"": torch.zeros(1, 1)}, torch.zeros(1, 1))


# --- ε̂ against Monte-Carlo ---------------------------------------------------------------------
def _mc_eps(x_t: torch.Tensor, means: torch.Tensor, sigma: float, ab: float, component: int | None,
            n: int, gen: torch.Generator) -> torch.Tensor:
    """E[ε | x_t] by self-normalised importance sampling from the prior (float64, chunked)."""
    k, b = means.shape[:2]
    d = means[0, 0].numel()
    num = torch.zeros((b, d), dtype=torch.float64)
    logz = torch.full((b,), -math.inf, dtype=torch.float64)
    chunk = 250_000
    for _ in range(n // chunk):
        comp = torch.full((chunk,), component) if component is not None else torch.randint(0, k, (chunk,), generator=gen)
        x0 = means.reshape(k, b, d)[comp].permute(1, 0, 2) + sigma * torch.randn((b, chunk, d), generator=gen,
                                                                                dtype=torch.float64)
        logw = -(x_t.reshape(b, 1, d) - math.sqrt(ab) * x0).pow(2).sum(-1) / (2 * (1 - ab))  # [B, N]
        new_logz = torch.logaddexp(logz, torch.logsumexp(logw, 1))
        num = num * torch.exp(logz - new_logz)[:, None] + (torch.exp(logw - new_logz[:, None])[..., None] * x0).sum(1)
        logz = new_logz
    x0_mean = num.reshape(x_t.shape)
    return (x_t - math.sqrt(ab) * x0_mean) / math.sqrt(1 - ab)


@pytest.mark.parametrize("t", [50, 300, 700, 950])
@pytest.mark.parametrize("component", [1, None], ids=["conditional", "unconditional"])
def test_eps_matches_monte_carlo_tweedie(t, component):
    """Low-dimensional mixture (3 components, 4 points of dimension 2, σ = 0.1) so importance
    sampling is accurate; x_t drawn from the model's own marginal. Measured relative error
    (10⁶ samples): 0.25 % / 0.28 % (cond / uncond) at t = 50, ≤ 0.09 % elsewhere; asserted
    < 1 % (the issue's bar). Conditional and unconditional ε̂ differ by ≥ 4 % at t ≥ 300, so the
    check tells them apart."""
    gen = torch.Generator().manual_seed(11 + t)
    sigma, ab = 0.1, float(if_alphas_cumprod()[t])
    means = torch.tensor([[-0.6, 0.4], [0.5, 0.5], [0.0, -0.7]], dtype=torch.float64)  # [K, D]
    means = means[:, None, :, None, None].expand(3, 4, 2, 1, 1).contiguous()  # [K, B=4, C=2, 1, 1]
    comp = torch.full((4,), component) if component is not None else torch.randint(0, 3, (4,), generator=gen)
    x0 = means[comp, torch.arange(4)] + sigma * torch.randn((4, 2, 1, 1), generator=gen, dtype=torch.float64)
    x_t = math.sqrt(ab) * x0 + math.sqrt(1 - ab) * torch.randn(x0.shape, generator=gen, dtype=torch.float64)
    exact = gmm_eps(x_t, means, sigma, ab, component=component)
    mc = _mc_eps(x_t, means, sigma, ab, component, 1_000_000, gen)
    rel = float((exact - mc).norm() / mc.norm())
    assert rel < 0.01, f"t={t}: relative error {rel:.4f}"


def test_conditional_is_the_single_gaussian_and_mixture_of_one_is_conditional():
    """With σ → 0 the conditional x̂0 is the target itself (the `reference` model's limit);
    a one-component mixture equals its conditional."""
    x_t = torch.randn(2, 3, 4, 4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    means = torch.rand(1, 2, 3, 4, 4, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    ab = 0.4
    assert torch.allclose(gmm_eps(x_t, means, 0.3, ab), gmm_eps(x_t, means, 0.3, ab, component=0))
    eps = gmm_eps(x_t, means, 1e-8, ab, component=0)
    assert torch.allclose((x_t - math.sqrt(1 - ab) * eps) / math.sqrt(ab), means[0], atol=1e-9)


# --- SDS on an explicit image -----------------------------------------------------------------
def _fit(k: int, cfg_scale: float, t_window: tuple[float, float] | None = None, steps: int = 200) -> torch.Tensor:
    """SDS from a gray 64² image with the gmm model of :func:`toy_targets`, prompt ``k``;
    Adam lr 0.01 with StepLR(100, 0.9) as stage I, progress 0 → 1; t window the default
    (t_max 0.98→0.5, t_min 0.3→0.2) or fixed at ``t_window`` (fractions of T)."""
    targets = toy_targets()
    extra = {} if t_window is None else {"t_max": (t_window[1],) * 2, "t_min": (t_window[0],) * 2}
    gcfg = GuidanceConfig(name="gmm", cfg_scale=cfg_scale, gmm_sigma=0.05, **extra)
    guidance = plugins.get("guidance", "gmm")(gcfg, 1, "cpu", components_fn=lambda views, res: targets[:, None],
                                              prompts=PROMPTS)
    emb = _embeddings(PROMPTS[k])
    gen = torch.Generator().manual_seed(7)
    param = torch.full((1, 3, 64, 64), 0.5, requires_grad=True)
    opt = torch.optim.Adam([param], lr=0.01)
    sched = torch.optim.lr_scheduler.StepLR(opt, step_size=100, gamma=0.9)
    for i in range(steps):
        out = guidance(param, emb, torch.zeros(1), torch.zeros(1), i / (steps - 1), generator=gen)
        opt.zero_grad()
        out.loss.backward()
        opt.step()
        sched.step()
        with torch.no_grad():
            param.clamp_(0, 1)
    return param.detach()[0]


@pytest.mark.parametrize("k", [0, 1, 2])
def test_sds_recovers_the_prompted_component_and_not_the_others(k):
    """CFG 7.5, default t window, 200 steps. Measured PSNR vs the prompted component (k = 0, 1, 2):
    64.4 / 65.2 / 57.4 dB, vs the others ≤ 12.8 dB; asserted 3 dB below each (the issue's bar
    is 35 dB) and ≤ 15 dB against every other component."""
    targets = toy_targets()
    result = _fit(k, 7.5)
    scores = [_psnr(result, targets[j]) for j in range(3)]
    assert scores[k] >= (61.4, 62.2, 54.4)[k], scores
    assert all(s <= 15.0 for j, s in enumerate(scores) if j != k), scores


def test_cfg_scale_changes_the_outcome_away_from_the_other_components():
    """At high noise (t fixed in 0.90…0.95·T) the mixture posterior is spread over the components,
    so CFG s = 7.5 extrapolates away from them; s = 1 is the conditional model alone, whose SDS
    fixed point is the target exactly. Measured: s = 1 → 77.2 dB vs the target, s = 7.5 → 41.8 dB,
    and the RMS distance to each other component grows (0.2576 → 0.2622, 0.2495 → 0.2574)."""
    targets = toy_targets()
    plain, guided = _fit(0, 1.0, (0.90, 0.95)), _fit(0, 7.5, (0.90, 0.95))
    assert _psnr(plain, targets[0]) >= 74.0
    assert 38.7 <= _psnr(guided, targets[0]) <= 44.8
    for j in (1, 2):
        d_plain = float((plain - targets[j]).pow(2).mean().sqrt())
        d_guided = float((guided - targets[j]).pow(2).mean().sqrt())
        assert d_guided > d_plain + 0.004, (j, d_plain, d_guided)


def test_unknown_prompt_and_missing_components_are_clear_errors():
    with pytest.raises(ConfigError, match="components"):
        GMMGuidance(GuidanceConfig(name="gmm"), 1)
    g = GMMGuidance(GuidanceConfig(name="gmm"), 1, components_fn=lambda v, r: toy_targets()[:, None], prompts=PROMPTS)
    with pytest.raises(ConfigError, match="names no component"):
        g(torch.rand(1, 3, 64, 64), _embeddings("fourth"), torch.zeros(1), torch.zeros(1), 0.5)


# --- SDS through the renderer: K known textures of one mesh --------------------------------------
def mesh_recovery_scores(uv_sphere, tmp_path, optimizer=None) -> list[float]:
    """The gmm mesh known-answer fit (see the test below); → view PSNR (dB) vs each of the 3 textures.
    ``optimizer``: an OptimizerConfig (None: castex's default); bench/optimizer_quality.py compares them."""
    from castex.config import OptimConfig, OptimizerConfig, RenderConfig
    from castex.optimize import _render_for_guidance, optimize_textures
    from castex.recovery import score_recovery_grid
    from castex.render import Renderer
    from castex.render.light import EnvLight
    from castex.textures import PBRMaps

    from conftest import make_test_maps

    rcfg = RenderConfig(device="cpu", supersample=1, stage_1_mode="direct", lod_bias=0.0)
    light = EnvLight.default()
    renderer = Renderer(uv_sphere, light, rcfg, "cpu")
    textures = [make_test_maps(32) for _ in range(3)]
    textures[1].kd.copy_(textures[0].kd.roll(1, dims=-1))
    textures[2].kd.copy_(1.0 - textures[0].kd)
    for t in textures:  # albedo differs; the rest is the known, fixed material of the asset
        t.roughness.fill_(0.5), t.metallic.fill_(0.0), t.normal.copy_(PBRMaps.constant(32).normal)

    @torch.no_grad()
    def components(views, resolution):
        return torch.stack([_render_for_guidance(renderer, t, views, resolution, stage_1=True) for t in textures])

    cfg = OptimConfig(steps=120, views_per_step=4, resolution=48, lr=0.02, checkpoint_every=1000,
                      preview_every=1000, preview_views=1, train_maps=["kd"], optimizer=optimizer or OptimizerConfig(),
                      guidance=GuidanceConfig(name="gmm", cfg_scale=7.5, gmm_sigma=0.05, view_prompts="none"))
    guidance = plugins.get("guidance", "gmm")(cfg.guidance, 1, "cpu", components_fn=components, prompts=PROMPTS,
                                              resolution=48)
    init = PBRMaps.constant(32, roughness=0.5, metallic=0.0)
    result = optimize_textures(renderer=renderer, guidance=guidance, embeddings=_embeddings(PROMPTS[1]),
                               init_maps=init, cfg=cfg, render_cfg=rcfg, stage_dir=tmp_path, seed=5, run_key="k",
                               progress=False)
    # one render of the result and one visible-texel pass for the three references (each score as score_recovery's)
    return [s.view_psnr for s in score_recovery_grid(uv_sphere, [light], rcfg, [(result.maps, t) for t in textures],
                                                     128)[0]]


@pytest.mark.slow
def test_sds_on_a_mesh_recovers_the_prompted_texture_on_protocol_views(uv_sphere, tmp_path):
    """A UV sphere, 3 known albedo maps (make_test_maps' kd, its channels rotated, its inverse),
    renders 48² under the built-in studio light; gmm guidance (σ 0.05, CFG 7.5) with prompt 1;
    stage-I schedule (lr 0.02), 120 steps × 4 views, kd trained, castex's default optimizer
    (per-texel TextureAdam). Scored on the 20 protocol views. Measured: see MEASURED_MESH; asserted
    1 dB below (the 2×2-block second moment of castex ≤ 0.5.x scored 46.9, 6.3 dB below, and fails)
    and ≤ 16.2 dB vs the others (issue bar 20 dB)."""
    scores = mesh_recovery_scores(uv_sphere, tmp_path)
    print("gmm mesh recovery, protocol views (dB):", [round(s, 2) for s in scores])
    assert scores[1] >= max(35.0, MEASURED_MESH - 1.0), scores
    assert scores[0] <= 16.2 and scores[2] <= 16.2, scores


MEASURED_MESH = 53.2  # dB, prompted texture, per-texel TextureAdam (53.20; torch Adam 53.20, 2×2-block 46.89; 2-core CPU)
