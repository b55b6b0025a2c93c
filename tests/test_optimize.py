"""The SDS optimization loop (castex.optimize) with the real renderer on a UV sphere.

Known answers: the closed-form `reference` model makes SDS a photometric fit, so
the loss must fall; maps not in ``train_maps`` must stay bit-identical; a run
resumed from a checkpoint must end bit-identical to an uninterrupted one; NaN
steps are skipped and K in a row stop the stage with a clear error.
"""

from __future__ import annotations

import math

import pytest
import torch

import castex.optimize
from castex.config import GuidanceConfig, OptimConfig, OptimizerConfig, RenderConfig
from castex.errors import StageError
from castex.guidance.reference import make_reference_guidance
from castex.optimize import Checkpoint, make_texture_optimizer, optimize_textures
from castex.render import Renderer
from castex.render.encoding import to_guidance
from castex.render.texture_sampling import GRAD_SINK_ATTR
from castex.texture_adam import TextureAdam
from castex.render.light import EnvLight
from castex.textures import PBRMaps

from conftest import make_test_maps

# Direct 32² stage-I renders (what the reference targets are): the loop, its checkpoints and its maps are what
# these tests check, not the public code's 512² render resized to the model's size (test_fidelity checks that
# path), which made each step ≈ 1.3 CPU-s instead of ≈ 0.05.
RENDER = RenderConfig(device="cpu", supersample=1, stage_1_mode="direct", lod_bias=0.0)


@pytest.fixture(scope="module")
def setup(uv_sphere):
    light = EnvLight.default()
    renderer = Renderer(uv_sphere, light, RENDER, "cpu")
    target_maps = make_test_maps(32)

    @torch.no_grad()
    def target_fn(views, resolution):
        out = renderer.render(target_maps, views.cameras, resolution, light_rotation_deg=views.light_rotation_deg,
                              background=views.background)
        return to_guidance(out.rgb)

    return renderer, target_fn


def _cfg(**kw) -> OptimConfig:
    base = dict(steps=12, views_per_step=2, resolution=32, lr=0.02, checkpoint_every=4, preview_every=100,
                preview_views=2, guidance=GuidanceConfig(name="reference"))
    base.update(kw)
    return OptimConfig(**base)


def _run(setup, tmp_path, cfg, guidance=None, **kw):
    renderer, target_fn = setup
    guidance = guidance or make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=cfg.resolution)
    return optimize_textures(renderer=renderer, guidance=guidance, embeddings=None, init_maps=PBRMaps.constant(32),
                             cfg=cfg, render_cfg=RENDER, stage_dir=tmp_path, seed=7, run_key="k", progress=False, **kw)


def test_loss_falls_and_frozen_maps_stay_bit_identical(setup, tmp_path):
    """Measured (2-core AMD EPYC CPU, seed 7, direct 32² renders): mean loss of the last 5 steps / the first
    5 = 0.328 after 20 steps (0.345 with the 512² downsample renders); asserted < 0.4."""
    cfg = _cfg(steps=20, train_maps=["kd"])
    result = _run(setup, tmp_path, cfg)
    losses = [h["loss"] for h in result.history]
    assert sum(losses[-5:]) < 0.4 * sum(losses[:5]), losses
    init = PBRMaps.constant(32)
    for name in ("roughness", "metallic", "normal"):
        assert torch.equal(getattr(result.maps, name), getattr(init, name)), name
    assert not torch.equal(result.maps.kd, init.kd)
    assert (tmp_path / "previews" / "final.png").is_file()


def test_frozen_maps_outside_the_projection_stay_bit_identical(setup, tmp_path):
    # an asset's own normal map may tilt more than the 45° project_ allows (n.xy up to ±0.9 here) and its
    # roughness may sit exactly on the clamp bounds; frozen maps must not be projected (refine from an asset)
    renderer, target_fn = setup
    init = make_test_maps(32, seed=3)
    g = torch.Generator().manual_seed(5)
    n = torch.empty(32, 32, 3).uniform_(-0.9, 0.9, generator=g)
    n[..., 2] = 0.2
    init.normal.copy_(n / n.norm(dim=-1, keepdim=True))
    init.roughness[:8] = 1.0
    init.metallic[:4] = 0.0
    before = init.clone()
    assert not torch.equal(PBRMaps(**before.clone().tensors()).project_().normal, before.normal)  # projection would move it
    cfg = _cfg(steps=6, train_maps=["kd"])
    guidance = make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=cfg.resolution)
    result = optimize_textures(renderer=renderer, guidance=guidance, embeddings=None, init_maps=init, cfg=cfg,
                               render_cfg=RENDER, stage_dir=tmp_path, seed=7, run_key="k", progress=False)
    for name in ("roughness", "metallic", "normal"):
        assert torch.equal(getattr(result.maps, name), getattr(before, name)), name
    assert not torch.equal(result.maps.kd, before.kd)
    assert float(result.maps.kd.min()) >= 0.0 and float(result.maps.kd.max()) <= 1.0  # trained: still projected


class Interrupt(Exception):
    pass


class StopAt:
    """Wraps a guidance: raises on call ``n``, like a crash mid-stage."""

    def __init__(self, inner, n):
        self.inner, self.n, self.calls = inner, n, 0
        self.resolution = inner.resolution

    def __call__(self, *args, **kwargs):
        self.calls += 1
        if self.calls == self.n:
            raise Interrupt
        return self.inner(*args, **kwargs)


def test_resume_from_checkpoint_equals_uninterrupted_run(setup, tmp_path):
    renderer, target_fn = setup
    cfg = _cfg(steps=6)  # 6 steps are enough: a checkpoint (step 4) with steps left after it to resume
    fresh = lambda: make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=32)  # noqa: E731
    straight = _run(setup, tmp_path / "a", cfg, guidance=fresh())
    with pytest.raises(Interrupt):  # crash during step 6, after the checkpoint of step 4
        _run(setup, tmp_path / "b", cfg, guidance=StopAt(fresh(), 6))
    assert Checkpoint.latest(tmp_path / "b" / "checkpoints", "k").step == 4
    resumed = _run(setup, tmp_path / "b", cfg, guidance=fresh())
    assert resumed.resumed_from == 4
    for name, t in straight.maps.tensors().items():
        assert torch.equal(t, getattr(resumed.maps, name)), name
    # a checkpoint written under another run key (other inputs/config) is never resumed from
    other = optimize_textures(renderer=renderer, guidance=fresh(), embeddings=None, init_maps=PBRMaps.constant(32),
                              cfg=cfg, render_cfg=RENDER, stage_dir=tmp_path / "b", seed=7, run_key="other",
                              progress=False)
    assert other.resumed_from is None


def test_previews_of_an_earlier_run_are_removed_but_a_resumed_run_keeps_its_own(setup, tmp_path):
    """The report shows <stage>/previews/step_N.png as this run's maps over time: a fresh start removes the
    previews another run left (other steps / preview_every); a resume keeps those of the steps it resumes."""
    renderer, target_fn = setup
    fresh = lambda cfg: make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=32)  # noqa: E731
    steps = lambda: sorted(int(p.stem.split("_")[1]) for p in (tmp_path / "previews").glob("step_*.png"))  # noqa: E731
    first = _cfg(steps=6, preview_every=2)
    with pytest.raises(Interrupt):  # crash during step 6, after the checkpoint of step 4
        _run(setup, tmp_path, first, guidance=StopAt(fresh(first), 6))
    assert steps() == [2, 4]
    assert _run(setup, tmp_path, first, guidance=fresh(first)).resumed_from == 4
    assert steps() == [2, 4, 6]
    other = _cfg(steps=3, preview_every=3)
    optimize_textures(renderer=renderer, guidance=fresh(other), embeddings=None, init_maps=PBRMaps.constant(32),
                      cfg=other, render_cfg=RENDER, stage_dir=tmp_path, seed=7, run_key="other", progress=False)
    assert steps() == [3]


class NaNEvery:
    """Wraps a guidance: its loss is NaN on the listed calls."""

    def __init__(self, inner, bad_calls):
        self.inner, self.bad, self.calls = inner, set(bad_calls), 0
        self.resolution = inner.resolution

    def __call__(self, images, *args, **kwargs):
        out = self.inner(images, *args, **kwargs)
        self.calls += 1
        if self.calls in self.bad:
            out.loss = out.loss * math.nan
        return out


def test_nan_steps_are_skipped_and_k_in_a_row_stop_the_stage(setup, tmp_path, caplog):
    renderer, target_fn = setup
    cfg = _cfg(steps=7, max_bad_steps=3)  # the third bad step in a row (7) is the last one
    inner = make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=32)
    result = _run(setup, tmp_path / "skip", cfg, guidance=NaNEvery(inner, {3, 4}))
    assert result.skipped_steps == 2
    assert all(torch.isfinite(t).all() for t in result.maps.tensors().values())
    assert "non-finite" in caplog.text
    with pytest.raises(StageError, match="3 consecutive steps"):
        _run(setup, tmp_path / "stop", cfg, guidance=NaNEvery(inner, {5, 6, 7}))


def test_checkpoint_with_wrong_shapes_is_ignored_and_the_stage_recomputes(setup, tmp_path, caplog):
    """Issue #27: an intact checkpoint record (right run key, matching hash) whose tensors have other shapes —
    forged, or left by other maps — is ignored with a warning; the run equals one that never saw it."""
    renderer, target_fn = setup
    cfg = _cfg(steps=5)
    fresh = lambda: make_reference_guidance(cfg.guidance, 1, "cpu", target_fn=target_fn, resolution=32)  # noqa: E731
    with pytest.raises(Interrupt):  # a 16² run leaves its step-4 checkpoint under the same run key
        optimize_textures(renderer=renderer, guidance=StopAt(fresh(), 5), embeddings=None,
                          init_maps=PBRMaps.constant(16), cfg=cfg, render_cfg=RENDER, stage_dir=tmp_path / "b",
                          seed=7, run_key="k", progress=False)
    assert Checkpoint.latest(tmp_path / "b" / "checkpoints", "k").maps["kd"].shape[0] == 16
    straight = _run(setup, tmp_path / "a", cfg, guidance=fresh())
    with caplog.at_level("WARNING", logger="castex"):
        resumed = _run(setup, tmp_path / "b", cfg, guidance=fresh())
    assert resumed.resumed_from is None
    assert any("ignoring checkpoint at step 4" in r.getMessage() and "map kd is (16, 16, 3)" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]
    for name, t in straight.maps.tensors().items():
        assert torch.equal(t, getattr(resumed.maps, name)), name


def test_refused_optimizer_state_leaves_one_configured_optimizer_hooked(setup, tmp_path, caplog, monkeypatch):
    """A checkpoint whose optimizer state does not fit (torch.optim.Adam's, as older castex wrote) is
    refused and the stage starts over: with the *configured* optimizer (it was the default one), and with the
    refused optimizer's hooks removed (they stayed on the maps, ahead of the new one's): the run equals a
    straight block2 run bit for bit and each map carries exactly one post-accumulate hook."""
    renderer, target_fn = setup
    adam, block2 = (_cfg(steps=5, optimizer=OptimizerConfig(name="adam")),
                    _cfg(steps=5, optimizer=OptimizerConfig(second_moment="block2")))
    fresh = lambda: make_reference_guidance(adam.guidance, 1, "cpu", target_fn=target_fn, resolution=32)  # noqa: E731
    with pytest.raises(Interrupt):  # a plain-Adam checkpoint at step 4 under the same run key
        _run(setup, tmp_path / "b", adam, guidance=StopAt(fresh(), 5))
    straight = _run(setup, tmp_path / "a", block2, guidance=fresh())
    made = []

    def recording(*args, **kw):
        made.append(make_texture_optimizer(*args, **kw))
        return made[-1]

    monkeypatch.setattr(castex.optimize, "make_texture_optimizer", recording)
    with caplog.at_level("WARNING", logger="castex"):
        resumed = _run(setup, tmp_path / "b", block2, guidance=fresh())
    assert resumed.resumed_from is None
    assert any("incompatible optimizer state" in r.getMessage() for r in caplog.records)
    assert len(made) == 2 and all(isinstance(o, TextureAdam) for o in made)
    assert made[-1].param_groups[0]["block"] == 2  # the configured one (the first took the refused groups)
    for p in made[-1].param_groups[0]["params"]:
        assert len(p._post_accumulate_grad_hooks or {}) == 1  # torch keeps a leaf's hooks in this dict
        assert any(getattr(p, GRAD_SINK_ATTR) is sink for sink in made[-1]._sinks)  # the new one's sink
    for name, t in straight.maps.tensors().items():
        assert torch.equal(t, getattr(resumed.maps, name)), name


# --- public-code details as options (issue #23) ---------------------------------------------------
def test_normalize_then_clamp_is_the_public_codes_order():
    """OptimConfig.normal_projection. Known answers on n = (0.9, 0, 0.3): public (F.normalize, then
    clamp xy to ±0.5 and z to [0.5, 1]) → (0.5, 0, 0.5), not unit; castex (clamp, then normalise) →
    (1/√2, 0, 1/√2)."""
    import torch.nn.functional as F

    n = torch.tensor([[[0.9, 0.0, 0.3], [-0.2, 0.1, 0.9]]])
    public = F.normalize(n, dim=-1)
    public[..., :2].clamp_(-0.5, 0.5)
    public[..., 2:].clamp_(0.5, 1.0)
    maps = PBRMaps.constant((1, 2))
    maps.normal.copy_(n)
    assert torch.equal(maps.project_(["normal"], "normalize-clamp").normal, public)
    assert torch.allclose(public[0, 0], torch.tensor([0.5, 0.0, 0.5]))
    maps.normal.copy_(n)
    assert torch.allclose(maps.project_(["normal"]).normal[0, 0], torch.tensor([0.5 ** 0.5, 0.0, 0.5 ** 0.5]))


def test_condition_render_gets_its_own_background_drawn_from_the_run_generator():
    """Stage2Config.condition_background=own (public code: its condition render draws its own random
    background): same cameras and light, a background that is the generator's next draw."""
    from castex.config import Stage2Config
    from castex.optimize import condition_views, sample_views

    g = torch.Generator().manual_seed(3)
    views = sample_views(4, RENDER, g)
    state = g.get_state()
    own = condition_views(views, Stage2Config(condition_background="own"), RENDER, g)
    expect = torch.rand(4, 3, generator=torch.Generator().set_state(state))
    assert own.cameras is views.cameras and torch.equal(own.light_rotation_deg, views.light_rotation_deg)
    assert torch.equal(own.background, expect) and not torch.equal(own.background, views.background)
    assert condition_views(views, Stage2Config(), RENDER, g) is views


def test_stage_2_bilinear_antialias_resize_equals_torch_interpolate(setup):
    """render.stage_2_resize=bilinear-antialias (public code: 512² render → 256² by bilinear +
    antialias): the stage-II render is resolution·supersample at supersample 1, and what the
    model sees equals F.interpolate(render, bilinear, antialias=True) of that fixed image exactly;
    the box path (castex) differs from it."""
    import torch.nn.functional as F

    from castex.guidance.base import to_model_space
    from castex.optimize import _render_for_guidance, sample_views
    from castex.render.encoding import guidance_render_settings

    renderer, _ = setup
    cfg = RenderConfig(device="cpu", supersample=2, stage_2_resize="bilinear-antialias")
    assert guidance_render_settings(256, cfg, stage_1=False) == (512, 1, 0.0)
    assert guidance_render_settings(256, RenderConfig(device="cpu", supersample=2), stage_1=False) == (256, 2, 0.0)
    views = sample_views(2, cfg, torch.Generator().manual_seed(1))
    renderer.cfg = cfg
    try:
        big = _render_for_guidance(renderer, make_test_maps(32), views, 32)  # [2, 3, 64, 64]
    finally:
        renderer.cfg = RENDER
    assert big.shape == (2, 3, 64, 64)
    expect = F.interpolate(big, size=(32, 32), mode="bilinear", antialias=True, align_corners=False) * 2 - 1
    assert torch.equal(to_model_space(big, 32), expect)
    box = F.avg_pool2d(big, 2) * 2 - 1
    assert (box - expect).abs().max() > 0.01
