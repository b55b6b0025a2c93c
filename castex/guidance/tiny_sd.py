"""Tiny, randomly initialised models with Stable Diffusion's structure (DESIGN §7).

``castex/tiny-sd`` is shaped like ``stabilityai/stable-diffusion-2-1-base``: a
latent ``UNet2DConditionModel`` (4 → 4 channels, cross-attention down/up
blocks with linear projections, ε-prediction), an ``AutoencoderKL`` that
downsamples 8× (4 encoder blocks, 4 latent channels, scaling factor 0.18215),
a ``CLIPTextModel`` and a BPE ``CLIPTokenizer`` built locally (no hub), and
SD 2.1-base's scheduler config (PNDM, scaled-linear betas 0.00085…0.012).

``castex/tiny-sd-x4`` is shaped like ``stabilityai/stable-diffusion-x4-upscaler``:
a UNet with 7 input channels (4 latent ‖ 3 low-resolution image) and a
1000-entry class embedding indexed by the low-resolution image's noise level
(``num_class_embeds``, as the real model's ``num_classes: 1000``), cross-attention
only in the attention blocks but the last (``only_cross_attention``), an
``AutoencoderKL`` that downsamples 4× (3 blocks, scaling factor 0.08333),
v-prediction, and the ``low_res_scheduler`` (DDPM, scaled-linear 0.0001…0.02);
``max_noise_level`` 350 in ``model_index.json``. The configs mirror
Stability-AI/stablediffusion ``configs/stable-diffusion/x4-upscaling.yaml``
at toy widths. It carries the same tiny CLIP encoder as ``castex/tiny-sd``,
as the real upscaler carries SD 2's OpenCLIP-ViT/H, so one prompt encoding
serves both stages.

Both are written with ``save_pretrained`` (weights as the fp16 variant, rounded
to fp16-representable values so they reload exactly in fp32) into folders laid
out like the Hugging Face repositories and loaded through
:mod:`castex.guidance.stable_diffusion`'s loader — the code real weights take.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..cache import code_version
from ..data import TINY_SD_MODEL_IDS
from .base import SEED, _round_to_fp16, build_once, cache_root, tiny_corpus

TINY_SD_VERSION = 1  # bump when the architecture or corpus changes: a new folder is built
CLIP_DIM = 32
MAX_LENGTH = 77
MAX_NOISE_LEVEL = 350  # StableDiffusionUpscalePipeline / x4-upscaling.yaml low_scale_config


def tiny_bpe() -> tuple[dict[str, int], list[tuple[str, str]]]:
    """(vocab, merges) of a byte-level BPE like CLIP's, over :func:`castex.guidance.base.tiny_corpus`.

    Vocabulary: the 256 byte symbols, the same with the end-of-word marker
    ``</w>``, then one merge chain per corpus word (left to right, most frequent
    words first, ties alphabetical), then the two special tokens. Every merge
    result is in the vocabulary, so any text tokenizes; the order is fixed, so
    the tokenizer is reproducible.
    """
    import re
    from collections import Counter

    from transformers.convert_slow_tokenizer import bytes_to_unicode

    symbols = list(bytes_to_unicode().values())
    vocab_list = symbols + [s + "</w>" for s in symbols]
    words: Counter[str] = Counter()
    for line in tiny_corpus():
        words.update(re.findall(r"[a-z]+", line.lower()))
    merges: list[tuple[str, str]] = []
    seen = set(vocab_list)
    for word, _ in sorted(words.items(), key=lambda kv: (-kv[1], kv[0])):
        parts = list(word[:-1]) + [word[-1] + "</w>"]
        left = parts[0]
        for right in parts[1:]:
            merged = left + right
            if merged not in seen:
                seen.add(merged)
                merges.append((left, right))
                vocab_list.append(merged)
            left = merged
    vocab_list += ["<|startoftext|>", "<|endoftext|>"]
    return {tok: i for i, tok in enumerate(vocab_list)}, merges


def build_clip_tokenizer():
    """A ``CLIPTokenizer`` (BPE, lower-cased, 77 tokens, BOS/EOS like CLIP's) over :func:`tiny_bpe`."""
    from transformers import CLIPTokenizer

    vocab, merges = tiny_bpe()
    return CLIPTokenizer(vocab=vocab, merges=merges, model_max_length=MAX_LENGTH)


def build_clip_text_encoder(tokenizer):
    """A 2-layer ``CLIPTextModel`` (hidden size :data:`CLIP_DIM`, GELU like SD 2's OpenCLIP-ViT/H)."""
    from transformers import CLIPTextConfig, CLIPTextModel

    config = CLIPTextConfig(vocab_size=len(tokenizer), hidden_size=CLIP_DIM, intermediate_size=64,
                            projection_dim=CLIP_DIM,
                            num_hidden_layers=2, num_attention_heads=4, max_position_embeddings=MAX_LENGTH,
                            hidden_act="gelu", bos_token_id=tokenizer.bos_token_id,
                            eos_token_id=tokenizer.eos_token_id, pad_token_id=tokenizer.pad_token_id)
    return _round_to_fp16(CLIPTextModel(config).eval())


def unet_kwargs(stage: int) -> dict[str, Any]:
    """UNet2DConditionModel arguments of the tiny SD-shaped (stage 1) and x4-upscaler-shaped (stage 2) UNets."""
    common = dict(out_channels=4, cross_attention_dim=CLIP_DIM, use_linear_projection=True, norm_num_groups=8,
                  layers_per_block=1)
    if stage == 1:
        # SD 2.x: cross-attention in every block but the coarsest, attention_head_dim = heads per block
        return dict(common, sample_size=16, in_channels=4, block_out_channels=[16, 32, 64],
                    down_block_types=["CrossAttnDownBlock2D", "CrossAttnDownBlock2D", "DownBlock2D"],
                    up_block_types=["UpBlock2D", "CrossAttnUpBlock2D", "CrossAttnUpBlock2D"],
                    attention_head_dim=[2, 4, 8])
    # x4 upscaler: no attention at full latent resolution; cross-attention only except the coarsest level;
    # the low-res image's noise level indexes a class-embedding table (num_class_embeds = 1000)
    return dict(common, sample_size=32, in_channels=7, block_out_channels=[16, 32, 32],
                down_block_types=["DownBlock2D", "CrossAttnDownBlock2D", "CrossAttnDownBlock2D"],
                up_block_types=["CrossAttnUpBlock2D", "CrossAttnUpBlock2D", "UpBlock2D"],
                only_cross_attention=[True, True, False], attention_head_dim=4, num_class_embeds=1000)


def vae_kwargs(stage: int) -> dict[str, Any]:
    """AutoencoderKL arguments: 8× downsampling (SD 2.1-base) or 4× (x4 upscaler)."""
    blocks, scale = ([8, 16, 16, 16], 0.18215) if stage == 1 else ([8, 16, 16], 0.08333)
    return dict(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=blocks, layers_per_block=1,
                down_block_types=["DownEncoderBlock2D"] * len(blocks),
                up_block_types=["UpDecoderBlock2D"] * len(blocks),
                norm_num_groups=8, sample_size=128, scaling_factor=scale)


def build_schedulers(stage: int) -> dict[str, Any]:
    """The real repositories' scheduler configs (SD 2.1-base: PNDM; x4: DDIM v-prediction + DDPM low-res)."""
    from diffusers import DDIMScheduler, DDPMScheduler, PNDMScheduler

    if stage == 1:
        return {"scheduler": PNDMScheduler(beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
                                           skip_prk_steps=True, set_alpha_to_one=False, steps_offset=1,
                                           prediction_type="epsilon")}
    return {"scheduler": DDIMScheduler(beta_start=0.0001, beta_end=0.02, beta_schedule="scaled_linear",
                                       clip_sample=False, set_alpha_to_one=False, steps_offset=1,
                                       prediction_type="v_prediction"),
            # diffusers loaders/single_file_utils.py: the upscaler's low_res_scheduler
            "low_res_scheduler": DDPMScheduler(beta_start=0.0001, beta_end=0.02, beta_schedule="scaled_linear",
                                               clip_sample=True, prediction_type="epsilon",
                                               variance_type="fixed_small")}


def build_components(stage: int, seed: int = SEED) -> dict[str, Any]:
    """In-memory tiny components (fp32 modules), deterministic for a given seed."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        tokenizer = build_clip_tokenizer()
        text_encoder = build_clip_text_encoder(tokenizer)  # the same for both stages, like SD 2 and its x4
        torch.manual_seed(seed + 10 * stage)
        unet = _round_to_fp16(UNet2DConditionModel(**unet_kwargs(stage)).eval())
        vae = _round_to_fp16(AutoencoderKL(**vae_kwargs(stage)).eval())
    return {"unet": unet, "vae": vae, "text_encoder": text_encoder, "tokenizer": tokenizer, **build_schedulers(stage)}


def save_components(components: dict[str, Any], folder: str | Path, stage: int) -> Path:
    """``save_pretrained`` every component (weights as the fp16 variant) plus a ``model_index.json``
    that ``StableDiffusionPipeline`` / ``StableDiffusionUpscalePipeline.from_pretrained`` accept."""
    import diffusers
    import transformers
    from transformers.utils import logging as tlog

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bars = tlog.is_progress_bar_enabled()
    tlog.disable_progress_bar()
    try:
        for name in ("unet", "vae", "text_encoder"):
            module = components[name]
            module.to(torch.float16).save_pretrained(folder / name, variant="fp16")
            module.to(torch.float32)
        components["tokenizer"].save_pretrained(folder / "tokenizer")
    finally:
        if bars:
            tlog.enable_progress_bar()
    index: dict[str, Any] = {
        "_class_name": "StableDiffusionPipeline" if stage == 1 else "StableDiffusionUpscalePipeline",
        "_diffusers_version": diffusers.__version__,
        "unet": ["diffusers", "UNet2DConditionModel"],
        "vae": ["diffusers", "AutoencoderKL"],
        "text_encoder": ["transformers", "CLIPTextModel"],
        "tokenizer": ["transformers", "CLIPTokenizer"],
        "_castex": {"tiny": True, "version": TINY_SD_VERSION, "transformers": transformers.__version__},
    }
    if stage == 1:
        index.update(safety_checker=[None, None], feature_extractor=[None, None], requires_safety_checker=False)
    else:
        index.update(safety_checker=[None, None], feature_extractor=[None, None], watermarker=[None, None],
                     max_noise_level=MAX_NOISE_LEVEL)
    for name in ("scheduler", "low_res_scheduler"):
        if name in components:
            components[name].save_pretrained(folder / name)
            index[name] = ["diffusers", type(components[name]).__name__]
    (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
    return folder


def tiny_sd_model_dir(model_id: str, root: Path | None = None) -> Path:
    """The model's folder, named with this module's code version (:mod:`castex.cache`), like the IF ones."""
    return (root or cache_root() / "models") / f"{model_id.replace('/', '--')}-v{TINY_SD_VERSION}-{code_version((__name__,))[:12]}"


def ensure_tiny_sd_model(model_id: str, root: Path | None = None) -> Path:
    """The folder of ``castex/tiny-sd`` or ``castex/tiny-sd-x4``, built on first use (atomically)."""
    stage = TINY_SD_MODEL_IDS[model_id]
    return build_once(tiny_sd_model_dir(model_id, root),
                      lambda tmp: save_components(build_components(stage), tmp, stage))
