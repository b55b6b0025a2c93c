"""View-dependent prompts, PromptEmbeddings and T5 encoding (castex.guidance.prompts / base)."""

from __future__ import annotations

import pytest
import torch

from castex.errors import InputError
from castex.guidance.base import PromptEmbeddings
from castex.guidance.prompts import encode_texts, view_prompts, view_variant_names


def test_view_prompt_texts():
    assert view_prompts("  a cow ") == {
        "front": "a cow, front view", "side": "a cow, side view", "back": "a cow, back view",
        "top": "a cow, overhead view", "bottom": "a cow, bottom view"}
    assert view_prompts("a cow", "none") == {"": "a cow"}
    assert view_prompts("a cow", False) == {"": "a cow"}
    # the public CasTex code's words
    assert view_prompts("a cow", "camera", "public") == {
        "front": "a cow, front view", "side": "a cow, side view", "back": "a cow, backside view",
        "top": "a cow, top view", "bottom": "a cow, bottom view"}


def test_view_variant_by_azimuth_and_elevation():
    az = torch.tensor([0.0, 30.0, 45.0, 90.0, 180.0, -170.0, 270.0, 350.0, 720.0, 10.0, 200.0, 135.0])
    el = torch.tensor([0.0, 10.0, -20.0, 0.0, 0.0, 30.0, 0.0, -44.0, 0.0, 45.0, -50.0, 0.0])
    assert view_variant_names(az, el) == ["front", "front", "front", "side", "back", "back", "side", "front",
                                          "front", "top", "bottom", "back"]
    assert view_variant_names(torch.tensor([60.0]), torch.tensor([0.0]), front_deg=60.0) == ["front"]


def _embeddings(view_prompts_on: bool = True) -> PromptEmbeddings:
    names = ["front", "side", "back", "top", "bottom"] if view_prompts_on else [""]
    cond = {n: torch.full((4, 3), float(i)) for i, n in enumerate(names)}
    return PromptEmbeddings("a cow", "test/model", cond, torch.full((4, 3), -1.0))


def test_select_picks_each_views_variant():
    emb = _embeddings()
    out = emb.select(torch.tensor([0.0, 90.0, 180.0, 0.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 60.0, -60.0]))
    assert out.shape == (5, 4, 3)
    assert out[:, 0, 0].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    plain = _embeddings(False).select(torch.tensor([0.0, 180.0]), torch.tensor([0.0, 60.0]))
    assert plain.shape == (2, 4, 3) and plain.abs().sum() == 0


def test_save_load_roundtrip_and_errors(tmp_path):
    emb = _embeddings()
    path = emb.save(tmp_path / "e.pt")
    back = PromptEmbeddings.load(path)
    assert back.prompt == "a cow" and back.model_id == "test/model"
    assert set(back.cond) == set(emb.cond) and all(torch.equal(back.cond[k], emb.cond[k]) for k in emb.cond)
    assert torch.equal(back.uncond, emb.uncond)
    with pytest.raises(InputError, match="not found"):
        PromptEmbeddings.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(InputError, match="readable"):
        PromptEmbeddings.load(tmp_path / "junk.pt")


@pytest.fixture(scope="module")
def tiny_text(tiny_cache):
    from castex.guidance.deepfloyd import load_text_encoder
    from castex.guidance.tiny import tiny_model_dir

    return load_text_encoder(tiny_model_dir("castex/tiny-if-I", tiny_cache / "models"), torch.device("cpu"),
                             torch.float32)


def test_t5_encoding_pads_to_77_and_masks_padding(tiny_text):
    tokenizer, encoder = tiny_text
    e77 = encode_texts(tokenizer, encoder, ["a red cow, front view", ""])
    assert e77.shape == (2, 77, encoder.config.d_model) and e77.dtype == torch.float32
    # With the attention mask passed, real tokens do not see the padding: a shorter pad length
    # gives the same embeddings for the prompt's tokens (T5's relative attention is length-free).
    e20 = encode_texts(tokenizer, encoder, ["a red cow, front view"], max_length=20)
    n = int(tokenizer(["a red cow, front view"]).attention_mask[0].__len__())
    assert torch.allclose(e77[0, :n], e20[0, :n], atol=1e-5)
    # IF lower-cases and strips prompts before tokenizing
    assert torch.equal(encode_texts(tokenizer, encoder, ["  A Red COW, Front View"]), e77[:1])


def test_if_style_sentencepiece_tokenizer_loads(tmp_path):
    """The real IF repositories ship tokenizer/spiece.model + a T5Tokenizer config (no tokenizer.json)."""
    import json

    import sentencepiece as spm

    from castex.guidance.deepfloyd import load_tokenizer

    (tmp_path / "tokenizer").mkdir()
    corpus = ["a cow in a field", "a red car", "front view of a house", "side view", "back view"] * 50
    spm.SentencePieceTrainer.train(sentence_iterator=iter(corpus), model_prefix=str(tmp_path / "tokenizer" / "spiece"),
                                   vocab_size=24, model_type="unigram", pad_id=0, eos_id=1, unk_id=2, bos_id=-1,
                                   minloglevel=2)
    (tmp_path / "tokenizer" / "tokenizer_config.json").write_text(
        json.dumps({"tokenizer_class": "T5Tokenizer", "model_max_length": 77, "extra_ids": 0}))
    tok = load_tokenizer(tmp_path)
    sp = spm.SentencePieceProcessor(model_file=str(tmp_path / "tokenizer" / "spiece.model"))
    ids = tok("a cow, front view").input_ids
    assert ids == sp.encode("a cow, front view") + [1]  # SentencePiece ids + EOS, as T5 does


def test_light_coupled_view_labels_are_camera_azimuth_minus_light_rotation():
    """guidance.view_prompt_turn=light (the public code, issue #23): castex turns the environment by ρ
    (castex.render.shading.rotate_y adds ρ to a direction's azimuth), the public code turns the mesh
    by −ρ under a fixed light, so a camera at mesh azimuth a sits at world azimuth a − ρ. Known
    answer: rotate the camera direction by −ρ with rotate_y and read its azimuth back."""
    import math

    from castex.guidance.prompts import label_azimuth
    from castex.render.shading import rotate_y

    az = torch.tensor([10.0, 100.0, 200.0, 350.0])
    rho = torch.tensor([30.0, 250.0, 90.0, 5.0])
    got = label_azimuth(az, "camera", None, rho, "light")
    assert torch.allclose(got, torch.tensor([340.0, 210.0, 110.0, 345.0]))
    a, r = torch.deg2rad(az), torch.deg2rad(rho)
    d = torch.stack([torch.sin(a), torch.zeros(4), torch.cos(a)], -1)  # castex: (sin az, ·, cos az)
    world = rotate_y(d, torch.cos(-r), torch.sin(-r))
    world_az = torch.remainder(torch.rad2deg(torch.atan2(world[:, 0], world[:, 2])), 360.0)
    assert torch.allclose(world_az, got, atol=1e-4)
    # the random turn draws from the generator; the light turn does not, and object mode ignores both
    g = torch.Generator().manual_seed(0)
    assert not torch.allclose(label_azimuth(az, "camera", g), got)
    assert torch.equal(label_azimuth(az, "object", None, rho, "light"), az)
    with pytest.raises(ValueError, match="light rotation"):
        label_azimuth(az, "camera", None, None, "light")
    assert math.isclose(float(got[0]), 340.0)
