"""Stable Diffusion guidance (stage I latent SDS, ×4-upscaler stage II) with tiny random SD-shaped models.

The tiny models are saved with ``save_pretrained`` and loaded through the plugin's real loader; the
replica tests check the plugin against diffusers' own ``StableDiffusionPipeline`` /
``StableDiffusionUpscalePipeline`` loaded from the same folder and called by hand.
"""

from __future__ import annotations

import math
import time

import pytest
import torch

from castex import plugins
from castex.config import GuidanceConfig, load_config
from castex.errors import ConfigError, ModelError
from castex.guidance.base import PromptEmbeddings, to_model_space
from castex.guidance.deepfloyd import noise_condition, upscale_condition
from castex.guidance.sds import sample_timestep
from castex.guidance.stable_diffusion import (StableDiffusionGuidance, encode_texts_clip, load_clip_text_encoder,
                                              load_sd_model)
from castex.guidance.tiny_sd import CLIP_DIM, build_components, ensure_tiny_sd_model, save_components

CPU = torch.device("cpu")
VIEWS = ("front", "side", "back", "top", "bottom")
PIPE_KW = dict(variant="fp16", dtype=torch.float32)  # the tiny repositories hold fp16-variant files


@pytest.fixture(scope="module")
def sd_cache(tmp_path_factory):
    """A private cache with both tiny SD models built once for this module."""
    root = tmp_path_factory.mktemp("castex-sd-cache")
    for model_id in ("castex/tiny-sd", "castex/tiny-sd-x4"):
        ensure_tiny_sd_model(model_id, root=root / "models")
    return root


@pytest.fixture
def sd_env(sd_cache, monkeypatch):
    monkeypatch.setenv("CASTEX_CACHE", str(sd_cache))
    return sd_cache


@pytest.fixture(scope="module")
def smoke():
    return load_config("sd+x4-smoke")


def _embeddings(seed: int = 0) -> PromptEmbeddings:
    g = torch.Generator().manual_seed(seed)
    return PromptEmbeddings("p", "castex/tiny-sd", {n: torch.randn(77, CLIP_DIM, generator=g) for n in VIEWS},
                            torch.randn(77, CLIP_DIM, generator=g))


def _guidance(smoke, stage: int, **kw) -> StableDiffusionGuidance:
    opt = smoke.stage_1 if stage == 1 else smoke.stage_2
    name = "stable-diffusion" if stage == 1 else "sd-x4-upscaler"
    kwargs = {"resolution": opt.resolution}
    if stage == 2:
        kwargs.update(condition_resolution=opt.condition_resolution, noise_level=opt.noise_level)
    kwargs.update(kw)
    return plugins.get("guidance", name)(opt.guidance, stage, CPU, **kwargs)


@pytest.mark.parametrize("stage", [1, 2])
def test_save_pretrained_then_real_loader_gives_identical_modules(stage, tmp_path):
    comps = build_components(stage)
    folder = save_components(comps, tmp_path / f"sd-{stage}", stage)
    for rel in ("model_index.json", "unet/diffusion_pytorch_model.fp16.safetensors",
                "vae/diffusion_pytorch_model.fp16.safetensors", "text_encoder/config.json",
                "scheduler/scheduler_config.json"):
        assert (folder / rel).is_file(), rel
    assert (folder / "low_res_scheduler" / "scheduler_config.json").is_file() == (stage == 2)
    m = load_sd_model("unused", str(folder), stage, CPU, "fp32")
    # SD 2.1-base: 8x VAE, 4 -> 4 channels, epsilon; x4 upscaler: 4x VAE, 7 -> 4, 1000 noise-level classes, v
    assert m.vae_scale_factor == (8 if stage == 1 else 4)
    assert (m.unet.config.in_channels, m.unet.config.out_channels) == ((4, 4) if stage == 1 else (7, 4))
    assert m.prediction_type == ("epsilon" if stage == 1 else "v_prediction")
    assert (m.unet.config.num_class_embeds, m.max_noise_level) == ((None, 350) if stage == 1 else (1000, 350))
    g = torch.Generator().manual_seed(3)
    x = torch.rand(1, 3, 32, 32, generator=g) * 2 - 1
    with torch.no_grad():
        assert torch.equal(m.vae.encode(x).latent_dist.mean, comps["vae"].encode(x).latent_dist.mean)
        r = 32 // m.vae_scale_factor
        sample = torch.randn(2, m.unet.config.in_channels, r, r, generator=g)
        kw = {"class_labels": torch.tensor([20, 300])} if stage == 2 else {}
        args = (sample, torch.tensor([700, 300]), torch.randn(2, 77, CLIP_DIM, generator=g))
        # same weights bit for bit (fp16-representable); outputs differ by float rounding only
        # (measured 8.6e-7 on the 2-core CPU: the loaded tensors' layout picks other conv kernels)
        assert (m.unet(*args, **kw).sample - comps["unet"](*args, **kw).sample).abs().max() <= 1e-5
    for a, b in zip(m.unet.state_dict().values(), comps["unet"].state_dict().values()):
        assert torch.equal(a, b)
    tok, enc = load_clip_text_encoder(folder, CPU, torch.float32)
    texts = ["a red cow, front view", ""]
    assert tok(texts, padding="max_length", max_length=77).input_ids == \
        comps["tokenizer"](texts, padding="max_length", max_length=77).input_ids
    assert torch.equal(encode_texts_clip(tok, enc, texts),
                       encode_texts_clip(comps["tokenizer"], comps["text_encoder"], texts))


def test_encode_prompt_uses_clip_like_the_pipeline(sd_env, tmp_path, smoke):
    """encode_prompt's CLIP path == StableDiffusionPipeline.encode_prompt (prompt and negative prompt)."""
    from diffusers import StableDiffusionPipeline

    from castex.stages import encode_prompt

    report = encode_prompt.run("a cow", smoke.stage_1.guidance, tmp_path, device="cpu")
    assert report["shape"] == [77, CLIP_DIM] and not report["cache_hit"]
    emb = PromptEmbeddings.load(tmp_path / "prompt" / "embeddings.pt")
    pipe = StableDiffusionPipeline.from_pretrained(ensure_tiny_sd_model("castex/tiny-sd"), **PIPE_KW)
    pos, neg = pipe.encode_prompt("a cow, front view", CPU, 1, True, negative_prompt="")
    assert (emb.cond["front"] - pos[0]).abs().max() <= 1e-6
    assert (emb.uncond - neg[0]).abs().max() <= 1e-6
    assert encode_prompt.run("a cow", smoke.stage_1.guidance, tmp_path / "again", device="cpu")["cache_hit"]


def test_stage1_replica_of_the_diffusers_pipeline(sd_env, smoke):
    """Plugin latents and ε̂ == StableDiffusionPipeline components by hand (fp32, max abs ≤ 1e-5).
    Measured: 0 (latents) and ~1e-7 (ε̂) on the 2-core CPU."""
    from diffusers import StableDiffusionPipeline

    g = _guidance(smoke, 1)
    pipe = StableDiffusionPipeline.from_pretrained(g.model.folder, **PIPE_KW)
    emb = _embeddings(1)
    gen = torch.Generator().manual_seed(5)
    images = torch.rand(2, 3, 128, 128, generator=gen)
    x = to_model_space(images, 128)
    with torch.no_grad():
        z = g.encode(x)
        z_ref = pipe.vae.encode(x).latent_dist.mean * pipe.vae.config.scaling_factor
        assert z.shape == (2, 4, 16, 16) and (z - z_ref).abs().max() <= 1e-5
        noise = torch.randn(z.shape, generator=gen)
        t = 437
        z_t = pipe.scheduler.add_noise(z_ref, noise, torch.tensor([t]))
        az, el = torch.tensor([0.0, 180.0]), torch.tensor([0.0, 10.0])
        eps, _ = g.predict_eps(z_t, t, emb, az, el, condition=None, views=None, generator=None)
        text = torch.cat([emb.uncond.expand(2, 77, CLIP_DIM), torch.stack([emb.cond["front"], emb.cond["back"]])])
        out = pipe.unet(torch.cat([z_t] * 2), t, encoder_hidden_states=text).sample
        unc, cond = out.chunk(2)
        ref = unc + smoke.stage_1.guidance.cfg_scale * (cond - unc)
    assert (eps - ref).abs().max() <= 1e-5 * max(1.0, float(ref.abs().max()))


def test_stage2_replica_of_the_diffusers_upscale_pipeline(sd_env, smoke):
    """Plugin ε̂ == StableDiffusionUpscalePipeline components by hand: low_res_scheduler noising,
    7-channel input, noise level as class label, and v→ε via DDPMScheduler.step's x̂0 (fp32, ≤ 1e-5)."""
    from diffusers import DDPMScheduler, StableDiffusionUpscalePipeline

    g = _guidance(smoke, 2)
    pipe = StableDiffusionUpscalePipeline.from_pretrained(g.model.folder, **PIPE_KW)
    emb = _embeddings(2)
    gen = torch.Generator().manual_seed(6)
    z_t = torch.randn(2, 4, 32, 32, generator=gen)
    condition = torch.rand(2, 3, 128, 128, generator=gen)
    t, level = 611, g.noise_level
    az, el = torch.tensor([90.0, 0.0]), torch.tensor([0.0, 70.0])
    with torch.no_grad():
        eps, diag = g.predict_eps(z_t, t, emb, az, el, condition=condition, views=None,
                                  generator=torch.Generator().manual_seed(7))
        low = condition[:, :, ::4, ::4] * 2 - 1  # nearest 128 -> 32
        c_noise = torch.randn(low.shape, generator=torch.Generator().manual_seed(7))
        image = pipe.low_res_scheduler.add_noise(low, c_noise, torch.tensor([level]))
        text = torch.cat([emb.uncond.expand(2, 77, CLIP_DIM), torch.stack([emb.cond["side"], emb.cond["top"]])])
        v = pipe.unet(torch.cat([torch.cat([z_t] * 2), torch.cat([image] * 2)], 1), t, encoder_hidden_states=text,
                      class_labels=torch.tensor([level] * 4)).sample
        unc, cond = v.chunk(2)
        v_cfg = unc + smoke.stage_2.guidance.cfg_scale * (cond - unc)
        ddpm = DDPMScheduler.from_config(pipe.scheduler.config)
        x0 = ddpm.step(v_cfg, t, z_t).pred_original_sample
        ab = float(ddpm.alphas_cumprod[t])
        ref = (z_t - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
    assert diag["noise_level"] == level == 175
    assert (eps - ref).abs().max() <= 1e-5 * max(1.0, float(ref.abs().max()))


def test_upscaler_receives_the_frozen_condition_at_the_configured_level(sd_env, smoke):
    """Hooks on the upscaler UNet: 7 channels = z_t ‖ noised nearest-down condition (not the current
    render), timestep t for both CFG halves, the configured noise level as class label."""
    seen = []
    for noise_level in (0.175, 0.3):
        g = _guidance(smoke, 2, noise_level=noise_level)
        g.t_max, g.t_min = (0.5, 0.5), (0.5, 0.5)
        rec = {}

        def hook(module, args, kwargs, rec=rec):
            rec.update(sample=args[0].clone(), t=args[1].clone(), labels=kwargs["class_labels"].clone(),
                       text=kwargs["encoder_hidden_states"].clone())

        handle = g.model.unet.register_forward_pre_hook(hook, with_kwargs=True)
        try:
            images = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(8))
            condition = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(9))
            g(images, _embeddings(), torch.zeros(2), torch.zeros(2), 0.5, condition=condition,
              generator=torch.Generator().manual_seed(10))
        finally:
            handle.remove()
        level = round(noise_level * 1000)
        assert rec["labels"].tolist() == [level] * 4 and rec["t"].tolist() == [500] * 4
        assert rec["sample"].shape == (4, 7, 32, 32) and rec["text"].shape == (4, 77, CLIP_DIM)
        # replay the generator: t, the latent noise, then the condition noise
        gen = torch.Generator().manual_seed(10)
        sample_timestep(0.5, (0.5, 0.5), (0.5, 0.5), 1000, gen)
        torch.randn(2, 4, 32, 32, generator=gen)
        c_noise = torch.randn(2, 3, 32, 32, generator=gen)
        ab_c = float(g.model.low_res_scheduler.alphas_cumprod[level])
        expect = math.sqrt(ab_c) * upscale_condition(condition, 32, 32) + math.sqrt(1 - ab_c) * c_noise
        assert torch.allclose(rec["sample"][:2, 4:], expect, atol=1e-5)
        wrong = math.sqrt(ab_c) * upscale_condition(images, 32, 32) + math.sqrt(1 - ab_c) * c_noise
        assert (rec["sample"][:2, 4:] - wrong).abs().max() > 0.1  # the current render is not the condition
        # the latent channels are the current render's latents, noised at t
        z = g.encode(to_model_space(images, 128)).detach()
        gen = torch.Generator().manual_seed(10)
        sample_timestep(0.5, (0.5, 0.5), (0.5, 0.5), 1000, gen)
        ab = float(g.alphas_cumprod[500])
        z_t = math.sqrt(ab) * z + math.sqrt(1 - ab) * torch.randn(2, 4, 32, 32, generator=gen)
        assert torch.allclose(rec["sample"][:2, :4], z_t, atol=1e-5)
        assert torch.equal(rec["sample"][:2], rec["sample"][2:])
        seen.append(rec["sample"][:2, 4:])
    assert (seen[0] - seen[1]).abs().max() > 0.05  # the level changes the condition's noise


def test_stage1_hooks_latent_shapes_and_t_window(sd_env, smoke):
    g = _guidance(smoke, 1)
    rec = {}
    handle = g.model.unet.register_forward_pre_hook(
        lambda m, a, k: rec.update(shape=tuple(a[0].shape), t=a[1].tolist(), kw=set(k)), with_kwargs=True)
    try:
        g(torch.rand(3, 3, 128, 128), _embeddings(), torch.zeros(3), torch.zeros(3), 0.7,
          generator=torch.Generator().manual_seed(11))
    finally:
        handle.remove()
    assert rec["shape"] == (6, 4, 16, 16)  # CFG-doubled latents of 128² renders (8x VAE)
    assert len(set(rec["t"])) == 1 and 20 <= rec["t"][0] <= 500  # sd preset window [0.02, 0.50]·T
    assert "class_labels" not in rec["kw"]


def test_gradient_is_the_eps_form_through_the_vae_encoder(sd_env, smoke):
    """d loss / d images == J_Eᵀ (1−ᾱ)(ε̂ − ε)/B: x0 form without clamp + castex weighting is the ε form
    with threestudio's "sds" weighting, back-propagated through the VAE encoder."""
    g = _guidance(smoke, 1)
    emb = _embeddings(4)
    az, el = torch.tensor([0.0, 100.0]), torch.tensor([5.0, -5.0])
    images = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(12), requires_grad=True)
    out = g(images, emb, az, el, 0.3, generator=torch.Generator().manual_seed(13))
    out.loss.backward()
    gen = torch.Generator().manual_seed(13)
    t = sample_timestep(0.3, g.t_max, g.t_min, 1000, gen)
    assert out.diagnostics["t"] == t
    ab = float(g.alphas_cumprod[t])
    x = images.detach().clone().requires_grad_(True)
    z = g.encode(to_model_space(x, 128))
    noise = torch.randn(z.shape, generator=gen)
    z_t = math.sqrt(ab) * z.detach() + math.sqrt(1 - ab) * noise
    with torch.no_grad():
        eps, _ = g.predict_eps(z_t, t, emb, az, el, condition=None, views=None, generator=None)
    (expected,) = torch.autograd.grad(z, x, grad_outputs=(1 - ab) * (eps - noise) / 2)
    assert out.x0.shape == (2, 4, 16, 16)
    assert torch.allclose(images.grad, expected, rtol=1e-4, atol=1e-6 * float(expected.abs().max()))


def test_gradcheck_through_the_vae_encoder(sd_env, smoke):
    """torch.autograd.gradcheck of the plugin's encode (render → latents) in float64 (fast mode: random
    projections of the Jacobian; the full Jacobian took 600 s under load for 768 inputs)."""
    g = _guidance(smoke, 1)
    g.model.vae.to(torch.float64)
    g.model.dtype = torch.float64
    x = (torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(14), dtype=torch.float64) * 2 - 1)
    assert torch.autograd.gradcheck(g.encode, (x.requires_grad_(True),), eps=1e-6, atol=1e-5, fast_mode=True)


def test_wrong_stage_models_and_levels_are_clear_errors(sd_env, smoke):
    with pytest.raises(ModelError, match="stage 1 needs in 4"):
        load_sd_model("castex/tiny-sd-x4", None, 1, CPU)
    with pytest.raises(ModelError, match="stage 2 needs in 7"):
        load_sd_model("castex/tiny-sd", None, 2, CPU)
    with pytest.raises(ConfigError, match="stage-I model"):
        plugins.get("guidance", "stable-diffusion")(smoke.stage_1.guidance, 2, CPU)
    with pytest.raises(ConfigError, match=r"outside the upscaler's range \[0, 350\]"):
        _guidance(smoke, 2, noise_level=0.5)
    with pytest.raises(ConfigError, match="condition"):
        _guidance(smoke, 2)(torch.rand(1, 3, 128, 128), _embeddings(), torch.zeros(1), torch.zeros(1), 0.0)


@pytest.mark.parametrize("name,stage,model_id", [("stable-diffusion", 1, "stabilityai/stable-diffusion-2-1-base"),
                                                  ("sd-x4-upscaler", 2, "stabilityai/stable-diffusion-x4-upscaler")])
def test_missing_weights_offline_is_a_one_line_error_in_under_a_second(name, stage, model_id, monkeypatch, tmp_path):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "hub"))  # an empty cache, whatever this machine holds
    import huggingface_hub.constants as hc

    monkeypatch.setattr(hc, "HF_HUB_CACHE", str(tmp_path / "hub"))
    factory = plugins.get("guidance", name)
    import huggingface_hub  # noqa: F401  (imports are start-up cost, timed separately by nobody; the lookup is timed)

    import castex.guidance.stable_diffusion  # noqa: F401

    t0 = time.monotonic()  # measured 0.69 s *with* the imports, 2-core CPU under load (load average 13)
    with pytest.raises(ModelError) as err:
        factory(GuidanceConfig(model_id=model_id), stage, CPU)
    assert time.monotonic() - t0 < 1.0
    msg = str(err.value)  # "<what>\n  hint: <what to do>", one line each, as IF's
    assert "\n" not in err.value.what and "\n" not in err.value.hint and err.value.__cause__ is None
    assert model_id in err.value.what and "HF_HUB_OFFLINE" in msg
    assert f"https://huggingface.co/{model_id}" in msg and f"stage_{stage}.guidance.model_path" in msg


def test_plugins_command_lists_the_licences():
    from typer.testing import CliRunner

    from castex.cli import app

    res = CliRunner().invoke(app, ["plugins"])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()

    def licence_of(name):
        i = next(i for i, ln in enumerate(lines) if ln.strip().startswith(name + " "))
        return lines[i + 1].strip()

    assert licence_of("stable-diffusion") == ("weights licence: CreativeML Open RAIL++-M License "
                                              "(https://huggingface.co/stabilityai/stable-diffusion-2-1-base)")
    assert licence_of("sd-x4-upscaler") == ("weights licence: CreativeML Open RAIL++-M License "
                                            "(https://huggingface.co/stabilityai/stable-diffusion-x4-upscaler)")
    assert licence_of("deepfloyd-if") == ("weights licence: DeepFloyd LICENSE AGREEMENT "
                                          "(https://huggingface.co/DeepFloyd/IF-I-XL-v1.0)")
    assert licence_of("tiny") == "weights licence: none (random weights / no weights)"


def test_gpu_check_sd_dry_run_prints_one_markdown_section(capsys):
    """bench/gpu_check_sd.py --cpu-dry-run (what CI runs so the GPU check never rots): one section, both cases."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "bench" / "gpu_check_sd.py"
    spec = importlib.util.spec_from_file_location("gpu_check_sd", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.main(["--cpu-dry-run", "--steps", "1", "--warmup", "0", "--views", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n## ") + out.startswith("## ") == 1
    rows = [ln for ln in out.splitlines() if ln.startswith("| sd21-base ") or ln.startswith("| x4-upscaler ")]
    assert len(rows) == 2 and "64² → 8²" in rows[0] and "64² → 16²" in rows[1]


def test_x4_area_condition_and_fp32_vae(sd_env, smoke):
    """sd+x4's ×4 settings (issue #23): the condition goes to the latent size by area averaging (exactly
    avg_pool2d, antialiased; nearest picks one texel per 4×4 block), then is noised as configured;
    vae_dtype=fp32 loads the VAE in fp32 while the UNet keeps guidance.dtype, and encodes in fp32."""
    import torch.nn.functional as F

    cfg = smoke.stage_2.guidance.model_copy(update={"dtype": "bf16", "vae_dtype": "fp32"})
    g = StableDiffusionGuidance(cfg, 2, CPU, resolution=128, condition_resolution=32, noise_level=0.35,
                                condition_downsample="area")
    assert g.model.vae.dtype == torch.float32 and g.model.unet.dtype == torch.bfloat16 and g.noise_level == 350
    condition = torch.rand(2, 3, 128, 128, generator=torch.Generator().manual_seed(9))
    got = g.prepare_condition(condition, torch.Generator().manual_seed(4))
    area = F.avg_pool2d(condition, 4) * 2 - 1
    expect = noise_condition(area, g.model.low_res_scheduler, 350, torch.Generator().manual_seed(4))
    assert torch.allclose(got, expect, atol=1e-6)
    nearest = noise_condition(upscale_condition(condition, 32, 32), g.model.low_res_scheduler, 350,
                              torch.Generator().manual_seed(4))
    assert (got - nearest).abs().max() > 0.1
    z = g.encode(torch.rand(1, 3, 128, 128) * 2 - 1)
    assert z.dtype == torch.float32 and z.shape == (1, 4, 32, 32)


def test_sd_presets_follow_threestudio_and_match_castex_condition_strength():
    """`castex config show --preset sd+x4` values (issue #23): renders clamped to [0, 1] before the VAE,
    object-frame view prompts with overhead above 60°; ×4 noise level 350, whose low_res_scheduler
    noise std √(1−ᾱ) is 0.600 — the closest the upscaler (max_noise_level 350) gets to CasTex's IF-II
    level 500 (std 0.713, squaredcos); 175 gave 0.292."""
    from diffusers import DDPMScheduler

    for name in ("sd", "sd+x4"):
        c = load_config(name)
        assert c.render.clamp_model_input is True
        stages = [c.stage_1] + ([c.stage_2] if c.stage_2.enabled else [])
        for st in stages:
            assert (st.guidance.view_prompts, st.guidance.view_overhead_deg) == ("object", 60.0)
    x4 = load_config("sd+x4").stage_2
    assert (x4.noise_level, x4.condition_downsample, x4.guidance.vae_dtype) == (0.35, "area", "fp32")
    low_res = DDPMScheduler(beta_schedule="scaled_linear", beta_start=0.0001, beta_end=0.02, num_train_timesteps=1000)
    if_noise = DDPMScheduler(beta_schedule="squaredcos_cap_v2", num_train_timesteps=1000)
    std = lambda s, t: float((1 - s.alphas_cumprod[t]).sqrt())  # noqa: E731
    assert std(low_res, 350) == pytest.approx(0.600, abs=1e-3) and std(if_noise, 500) == pytest.approx(0.713, abs=1e-3)
    assert std(low_res, 175) == pytest.approx(0.292, abs=1e-3)
