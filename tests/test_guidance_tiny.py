"""Tiny IF-shaped models: structure, save_pretrained -> real loader -> identical outputs, SDS steps."""

from __future__ import annotations

import json

import pytest
import torch

from castex import plugins
from castex.config import load_config
from castex.guidance.base import PromptEmbeddings
from castex.guidance.deepfloyd import (DeepFloydGuidance, load_if_stage, load_scheduler, load_text_encoder, load_unet,
                                       resolve_model_dir)
from castex.guidance.prompts import encode_texts
from castex.guidance.tiny import T5_DIM, build_components, save_components

CPU = torch.device("cpu")


@pytest.fixture
def tiny_env(tiny_cache, monkeypatch):
    monkeypatch.setenv("CASTEX_CACHE", str(tiny_cache))
    return tiny_cache


@pytest.fixture(scope="module")
def smoke():
    return load_config("smoke")


def _embeddings(seed: int = 0, dim: int = T5_DIM) -> PromptEmbeddings:
    g = torch.Generator().manual_seed(seed)
    names = ["front", "side", "back", "top", "bottom"]
    return PromptEmbeddings("p", "castex/tiny-if-I", {n: torch.randn(77, dim, generator=g) for n in names},
                            torch.randn(77, dim, generator=g))


def _unet_inputs(stage: int, B: int = 2):
    g = torch.Generator().manual_seed(11)
    ch = 3 if stage == 1 else 6
    res = 32  # the UNets are resolution-agnostic; small inputs keep the test fast
    kw = {"class_labels": torch.full((B,), 250)} if stage == 2 else {}
    return (torch.randn(B, ch, res, res, generator=g), torch.tensor([700, 300][:B]),
            torch.randn(B, 77, T5_DIM, generator=g)), kw


@pytest.mark.parametrize("stage", [1, 2])
def test_save_pretrained_then_real_loader_gives_identical_outputs(stage, tmp_path):
    comps = build_components(stage)
    folder = save_components(comps, tmp_path / f"tiny-{stage}", stage)
    # laid out like the DeepFloyd repositories
    for rel in ("model_index.json", "unet/config.json", "unet/diffusion_pytorch_model.fp16.safetensors",
                "scheduler/scheduler_config.json", "text_encoder/config.json", "tokenizer/tokenizer.json"):
        assert (folder / rel).is_file(), rel
    assert (folder / "image_noising_scheduler" / "scheduler_config.json").is_file() == (stage == 2)
    assert resolve_model_dir("unused", folder) == folder

    unet = load_unet(folder, CPU, torch.float32)
    args, kw = _unet_inputs(stage)
    with torch.no_grad():
        ref = comps["unet"](*args, **kw, return_dict=False)[0]
        got = unet(*args, **kw, return_dict=False)[0]
    assert ref.shape == (2, 6) + args[0].shape[-2:]
    assert torch.equal(ref, got)

    tok, enc = load_text_encoder(folder, CPU, torch.float32)
    texts = ["a red cow, front view", ""]
    assert tok(texts, padding="max_length", max_length=77).input_ids == \
        comps["tokenizer"](texts, padding="max_length", max_length=77).input_ids
    assert torch.equal(encode_texts(tok, enc, texts), encode_texts(comps["tokenizer"], comps["text_encoder"], texts))
    sched = load_scheduler(folder)
    assert torch.equal(sched.alphas_cumprod, comps["scheduler"].alphas_cumprod)
    assert sched.config.variance_type == "learned_range" and sched.config.beta_schedule == "squaredcos_cap_v2"


def test_tiny_models_have_if_structure_and_are_deterministic():
    one, two = build_components(1), build_components(2)
    c1, c2 = one["unet"].config, two["unet"].config
    assert (c1.in_channels, c1.out_channels, c2.in_channels, c2.out_channels) == (3, 6, 6, 6)
    assert c1.encoder_hid_dim == c2.encoder_hid_dim == one["text_encoder"].config.d_model == T5_DIM
    assert c1.addition_embed_type == c2.addition_embed_type == "text"
    assert c1.class_embed_type is None and c2.class_embed_type == "timestep"
    assert "SimpleCrossAttnDownBlock2D" in c1.down_block_types and c1.mid_block_type == "UNetMidBlock2DSimpleCrossAttn"
    again = build_components(1)
    for a, b in zip(one["unet"].state_dict().values(), again["unet"].state_dict().values()):
        assert torch.equal(a, b)
    assert one["tokenizer"].get_vocab() == again["tokenizer"].get_vocab()


def test_tiny_factory_uses_the_real_loader(tiny_env, smoke):
    g = plugins.get("guidance", "tiny")(smoke.stage_1.guidance, 1, CPU)
    assert isinstance(g, DeepFloydGuidance)
    assert g.model.folder == resolve_model_dir("castex/tiny-if-I") and g.model.folder.is_relative_to(tiny_env)
    assert json.loads((g.model.folder / "model_index.json").read_text())["_class_name"] == "IFPipeline"
    assert g.resolution == 64 and g.cfg_scale == 15.0


def test_stage1_step_gradient_and_determinism(tiny_env, smoke):
    g = plugins.get("guidance", "tiny")(smoke.stage_1.guidance, 1, CPU)
    emb = _embeddings()
    az, el = torch.tensor([0.0, 180.0]), torch.tensor([0.0, 10.0])

    def step(seed):
        images = torch.rand(2, 3, 96, 96, generator=torch.Generator().manual_seed(1), requires_grad=True)
        out = g(images, emb, az, el, 0.2, generator=torch.Generator().manual_seed(seed))
        out.loss.backward()
        return out, images.grad

    (a, ga), (b, gb), (c, _) = step(5), step(5), step(6)
    assert torch.isfinite(a.loss) and ga.shape == (2, 3, 96, 96) and ga.abs().sum() > 0
    assert torch.equal(a.loss, b.loss) and torch.equal(ga, gb)
    assert not torch.equal(a.loss, c.loss)
    for key in ("t", "w", "alpha_bar", "cfg_delta_rms", "eps_cond_rms", "eps_uncond_rms"):
        assert key in a.diagnostics
    assert 300 <= a.diagnostics["t"] <= 980 * 0.8 + 500 * 0.2  # window at progress 0.2


def test_cfg_scale_one_equals_the_conditional_prediction(tiny_env, smoke):
    cfg = smoke.stage_1.guidance.model_copy(update={"cfg_scale": 1.0})
    g = plugins.get("guidance", "tiny")(cfg, 1, CPU)
    emb = _embeddings(3)
    x_t = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    az, el = torch.tensor([90.0, 0.0]), torch.tensor([0.0, 0.0])
    with torch.no_grad():
        eps, _ = g.predict_eps(x_t, 600, emb, az, el, condition=None, views=None, generator=None)
        direct = g.model.unet(x_t, torch.full((2,), 600), encoder_hidden_states=emb.select(az, el),
                              return_dict=False)[0][:, :3]
    assert torch.allclose(eps, direct, atol=1e-5)
    # and CFG s != 1 really mixes in the unconditional branch: uncond + s (cond - uncond)
    g.cfg_scale = 7.0
    with torch.no_grad():
        eps7, _ = g.predict_eps(x_t, 600, emb, az, el, condition=None, views=None, generator=None)
        unc = g.model.unet(x_t, torch.full((2,), 600), encoder_hidden_states=emb.uncond.expand(2, 77, T5_DIM),
                           return_dict=False)[0][:, :3]
    assert torch.allclose(eps7, unc + 7.0 * (direct - unc), atol=1e-4)


def test_stage_model_mismatch_is_a_clear_error(tiny_env):
    from castex.errors import ModelError

    with pytest.raises(ModelError, match="stage 1 needs in 3"):
        load_if_stage("castex/tiny-if-II", None, 1, CPU)
    with pytest.raises(ModelError, match="stage 2 needs in 6"):
        load_if_stage("castex/tiny-if-I", None, 2, CPU)


def test_embedding_width_mismatch_is_a_clear_error(tiny_env, smoke):
    from castex.errors import ModelError

    g = plugins.get("guidance", "tiny")(smoke.stage_1.guidance, 1, CPU)
    with pytest.raises(ModelError, match="width 48"):
        g(torch.rand(1, 3, 64, 64), _embeddings(dim=48), torch.zeros(1), torch.zeros(1), 0.0)
