"""DeepFloyd IF plugin: stage-II condition path, noise level reaching the UNet, model resolution errors."""

from __future__ import annotations

import math
import time

import pytest
import torch

from castex import plugins
from castex.config import GuidanceConfig, load_config
from castex.errors import ConfigError, ModelError
from castex.guidance.base import PromptEmbeddings
from castex.guidance.deepfloyd import noise_condition, resolve_model_dir, upscale_condition
from castex.guidance.sds import sample_timestep
from castex.guidance.tiny import T5_DIM

CPU = torch.device("cpu")


@pytest.fixture
def tiny_env(tiny_cache, monkeypatch):
    monkeypatch.setenv("CASTEX_CACHE", str(tiny_cache))
    return tiny_cache


def _embeddings() -> PromptEmbeddings:
    g = torch.Generator().manual_seed(0)
    return PromptEmbeddings("p", "castex/tiny-if-I",
                            {n: torch.randn(77, T5_DIM, generator=g) for n in ("front", "side", "back", "top", "bottom")},
                            torch.randn(77, T5_DIM, generator=g))


def cosine_alpha_bar(t: int, T: int = 1000, s: float = 0.008) -> float:
    """IF's squaredcos_cap_v2 schedule from its definition (Nichol & Dhariwal 2021), independent of diffusers."""
    f = lambda u: math.cos((u / T + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
    ab = 1.0
    for i in range(t + 1):
        ab *= 1.0 - min(1.0 - f(i + 1) / f(i), 0.999)
    return ab


def test_condition_upscale_is_exact_nearest():
    g = torch.Generator().manual_seed(1)
    cond = torch.rand(2, 3, 256, 256, generator=g)
    out = upscale_condition(cond, 64, 256)
    # nearest 256 -> 64 keeps every 4th texel; nearest 64 -> 256 repeats each 4x4
    expected = cond[:, :, ::4, ::4].repeat_interleave(4, dim=2).repeat_interleave(4, dim=3) * 2 - 1
    assert torch.equal(out, expected)
    # a 128² render: 128 -> 64 keeps every 2nd texel
    c128 = torch.rand(1, 3, 128, 128, generator=g)
    assert torch.equal(upscale_condition(c128, 64, 256),
                       c128[:, :, ::2, ::2].repeat_interleave(4, 2).repeat_interleave(4, 3) * 2 - 1)


def test_condition_noising_uses_the_if_schedule_at_half_T(tiny_env):
    from castex.guidance.deepfloyd import load_if_stage

    stage = load_if_stage("castex/tiny-if-II", None, 2, CPU)
    ab = cosine_alpha_bar(500)
    assert float(stage.image_noising_scheduler.alphas_cumprod[500]) == pytest.approx(ab, rel=1e-5)
    c = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(2)) * 2 - 1
    noisy = noise_condition(c, stage.image_noising_scheduler, 500, torch.Generator().manual_seed(3))
    noise = torch.randn(2, 3, 16, 16, generator=torch.Generator().manual_seed(3))
    assert torch.allclose(noisy, math.sqrt(ab) * c + math.sqrt(1 - ab) * noise, atol=1e-5)


def _stage2(cfg_overrides=None, **kw):
    gcfg = load_config("smoke").stage_2.guidance.model_copy(
        update={"t_max": (0.5, 0.5), "t_min": (0.5, 0.5), **(cfg_overrides or {})})
    # 64² model resolution / 16² condition resolution keep the CPU test fast; the path is the same
    return plugins.get("guidance", "tiny")(gcfg, 2, CPU, resolution=64, condition_resolution=16, **kw)


def test_stage2_noise_level_and_condition_reach_the_unet(tiny_env):
    g = _stage2()
    assert g.noise_level == 500
    seen = {}

    def hook(module, args, kwargs):
        seen["sample"] = args[0].detach().clone()
        seen["class_labels"] = kwargs["class_labels"].detach().clone()
        seen["timestep"] = args[1].detach().clone()

    handle = g.model.unet.register_forward_pre_hook(hook, with_kwargs=True)
    try:
        images = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(4))
        condition = torch.rand(2, 3, 64, 64, generator=torch.Generator().manual_seed(5))
        out = g(images, _embeddings(), torch.zeros(2), torch.zeros(2), 0.5, condition=condition,
                generator=torch.Generator().manual_seed(6))
    finally:
        handle.remove()
    assert seen["class_labels"].tolist() == [500] * 4  # CFG doubles the batch
    assert seen["timestep"].tolist() == [500] * 4 and out.diagnostics["noise_level"] == 500
    sample = seen["sample"]
    assert sample.shape == (4, 6, 64, 64)
    # replay the generator: t, the x_t noise, then the condition noise
    gen = torch.Generator().manual_seed(6)
    sample_timestep(0.5, (0.5, 0.5), (0.5, 0.5), 1000, gen)
    noise_x = torch.randn(2, 3, 64, 64, generator=gen)
    noise_c = torch.randn(2, 3, 64, 64, generator=gen)
    ab_t = float(g.alphas_cumprod[500])
    x = images * 2 - 1
    assert torch.allclose(sample[:2, :3], math.sqrt(ab_t) * x + math.sqrt(1 - ab_t) * noise_x, atol=1e-5)
    ab_c = cosine_alpha_bar(500)
    c = upscale_condition(condition, 16, 64)
    assert torch.allclose(sample[:2, 3:], math.sqrt(ab_c) * c + math.sqrt(1 - ab_c) * noise_c, atol=1e-5)
    assert torch.equal(sample[:2], sample[2:])  # same x_t and condition for both CFG halves


def test_noise_level_changes_the_prediction(tiny_env):
    a = _stage2()
    assert _stage2(noise_level=0.25).noise_level == 250
    b = _stage2()
    b.noise_level = 250
    x_t = torch.randn(1, 3, 64, 64, generator=torch.Generator().manual_seed(7))
    cond = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(8))
    args = (x_t, 500, _embeddings(), torch.zeros(1), torch.zeros(1))
    with torch.no_grad():
        ea, _ = a.predict_eps(*args, condition=cond, views=None, generator=torch.Generator().manual_seed(9))
        eb, _ = b.predict_eps(*args, condition=cond, views=None, generator=torch.Generator().manual_seed(9))
        # same class label, different condition noise only through the input: isolate the label's effect
        kw = dict(encoder_hidden_states=_embeddings().uncond[None], return_dict=False)
        inp = torch.cat([x_t, upscale_condition(cond, 16, 64)], 1)
        la = a.model.unet(inp, torch.tensor([500]), class_labels=torch.tensor([500]), **kw)[0]
        lb = a.model.unet(inp, torch.tensor([500]), class_labels=torch.tensor([250]), **kw)[0]
    assert not torch.allclose(ea, eb, atol=1e-4)
    assert (la - lb).abs().max() > 1e-4


def test_stage2_without_condition_is_a_clear_error(tiny_env):
    with pytest.raises(ConfigError, match="condition"):
        _stage2()(torch.rand(1, 3, 64, 64), _embeddings(), torch.zeros(1), torch.zeros(1), 0.0)


def test_plugins_are_registered():
    assert {"deepfloyd-if", "tiny", "reference"} <= set(plugins.names("guidance"))


def _assert_actionable(msg: str, setting: str = "stage_1.guidance.model_path"):
    assert "licence" in msg and "huggingface.co" in msg
    assert "hf auth login" in msg and "huggingface-cli login" in msg
    assert setting in msg


def test_missing_model_offline_is_a_clear_fast_error(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    t0 = time.monotonic()
    with pytest.raises(ModelError) as err:
        plugins.get("guidance", "deepfloyd-if")(GuidanceConfig(model_id="DeepFloyd/IF-I-NOPE-v1.0"), 1, CPU)
    assert time.monotonic() - t0 < 10
    _assert_actionable(str(err.value))
    assert err.value.__cause__ is None or isinstance(err.value.__cause__, ModelError)


def test_missing_model_without_network_is_a_clear_fast_error(monkeypatch):
    # The project machines cannot reach the hub: the lookup must fail within seconds, not hang.
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setenv("HF_ENDPOINT", "https://hub.invalid")
    import huggingface_hub.constants as hc

    monkeypatch.setattr(hc, "ENDPOINT", "https://hub.invalid")
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", False)
    t0 = time.monotonic()
    with pytest.raises(ModelError) as err:
        resolve_model_dir("DeepFloyd/IF-II-NOPE-v1.0", setting="stage_2.guidance.model_path",
                          components=("unet", "scheduler", "image_noising_scheduler"))
    assert time.monotonic() - t0 < 20
    assert "cannot be reached" in str(err.value) or "could not download" in str(err.value)
    _assert_actionable(str(err.value), "stage_2.guidance.model_path")


def test_bad_model_path_is_a_clear_error(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        resolve_model_dir("DeepFloyd/IF-I-M-v1.0", tmp_path / "nope")
    (tmp_path / "unet").mkdir()
    (tmp_path / "unet" / "config.json").write_text("{}")
    with pytest.raises(ModelError, match=r"missing unet/ weights.*scheduler/scheduler_config.json"):
        resolve_model_dir("DeepFloyd/IF-I-M-v1.0", tmp_path)
