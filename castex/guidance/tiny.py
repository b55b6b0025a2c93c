"""Tiny, randomly initialised models with DeepFloyd IF's structure (DESIGN §7).

Stage I: pixel-space ``UNet2DConditionModel`` with 3 input and 6 output
channels (ε + learned variance), ``encoder_hid_dim`` text projection and
attention-pooled text embedding (``addition_embed_type="text"``), simple
cross-attention blocks, scale-shift norm, GELU — IF-I's block types at a toy
width. Stage II: the same plus 6 input channels (x_t ‖ noisy upscaled
condition) and a timestep-style class embedding for the condition's noise
level. Both come with a tiny T5 encoder, a tokenizer trained locally with
``tokenizers`` (Unigram + Metaspace like T5's SentencePiece, no hub), and IF's
DDPM scheduler configs. They are saved with ``save_pretrained`` (fp16 variant,
like the real repositories) into a folder laid out like ``DeepFloyd/IF-*``::

    model_index.json  unet/  scheduler/  text_encoder/  tokenizer/  [image_noising_scheduler/]

and loaded through :mod:`castex.guidance.deepfloyd`'s loader, the same code
that loads real weights. Weights are seeded (deterministic) and rounded to
fp16-representable values so the fp16 files reload bit-exactly in fp32.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from ..cache import code_version
from ..data import TINY_MODEL_IDS, TINY_SD_MODEL_IDS, is_tiny_model_id  # noqa: F401  (re-exported: the guidance code asks here)
from .base import SEED, _round_to_fp16, build_once, cache_root, tiny_corpus
from .tiny_sd import ensure_tiny_sd_model, tiny_sd_model_dir

TINY_VERSION = 2  # bump when the architecture or corpus changes: a new folder is built
T5_DIM = 32

def tiny_vocab() -> list[tuple[str, float]]:
    """Unigram pieces with log-probability scores from :func:`tiny_corpus`, in a fixed order.

    Built in Python rather than with ``tokenizers``' UnigramTrainer, whose
    output varies between runs (hash-map order), so the tiny models are reproducible.
    """
    import math
    from collections import Counter

    words: Counter[str] = Counter()
    chars: Counter[str] = Counter()
    for line in tiny_corpus():
        for w in line.replace(",", " ,").lower().split():
            words["▁" + w] += 1
            chars.update(w)
    pieces = sorted(words.items(), key=lambda kv: (-kv[1], kv[0])) + sorted(
        [("▁", 1)] + [(c, n) for c, n in chars.items()], key=lambda kv: (-kv[1], kv[0]))
    total = sum(n for _, n in pieces)
    vocab = [("<pad>", 0.0), ("</s>", 0.0), ("<unk>", 0.0)]
    seen = {p for p, _ in vocab}
    for piece, n in pieces:
        if piece not in seen:
            seen.add(piece)
            vocab.append((piece, math.log(n / total) - (10.0 if len(piece) == 1 else 0.0)))
    return vocab


def build_tokenizer():
    """A T5-like Unigram tokenizer (pad=0, eos=1, unk=2; EOS appended) over :func:`tiny_vocab`."""
    from tokenizers import Regex, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.Unigram(tiny_vocab(), unk_id=2))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Replace(Regex(" {2,}"), " ")])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="always")
    tok.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="always")
    tok.post_processor = processors.TemplateProcessing(
        single="$A </s>", pair="$A </s> $B </s>", special_tokens=[("</s>", 1)])
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>",
                                   model_max_length=77)


def build_text_encoder(vocab_size: int):
    from transformers import T5Config, T5EncoderModel

    config = T5Config(vocab_size=vocab_size, d_model=T5_DIM, d_kv=8, d_ff=64, num_layers=2, num_heads=4,
                      relative_attention_num_buckets=8, relative_attention_max_distance=20,
                      feed_forward_proj="gated-gelu", dropout_rate=0.0, pad_token_id=0, eos_token_id=1,
                      decoder_start_token_id=0, is_encoder_decoder=False, use_cache=False)
    return _round_to_fp16(T5EncoderModel(config).eval())


def unet_kwargs(stage: int) -> dict[str, Any]:
    """UNet2DConditionModel arguments of the tiny IF-shaped UNets."""
    common = dict(
        out_channels=6,  # ε and the learned-variance interpolation, like IF
        cross_attention_dim=64,
        encoder_hid_dim=T5_DIM,  # T5 hidden size → projected to cross_attention_dim (IF: 4096)
        attention_head_dim=32,
        addition_embed_type="text",  # attention-pooled text added to the time embedding
        addition_embed_type_num_heads=2,
        cross_attention_norm="group_norm",
        resnet_time_scale_shift="scale_shift",
        act_fn="gelu",
        mid_block_type="UNetMidBlock2DSimpleCrossAttn",
        norm_num_groups=8,
    )
    if stage == 1:
        # Attention only at the coarsest level (16²): 1024-token attention at 32² would dominate a CPU step.
        return dict(common, sample_size=64, in_channels=3, layers_per_block=1, block_out_channels=[16, 32, 64],
                    down_block_types=["ResnetDownsampleBlock2D"] * 2 + ["SimpleCrossAttnDownBlock2D"],
                    up_block_types=["SimpleCrossAttnUpBlock2D"] + ["ResnetUpsampleBlock2D"] * 2)
    # Stage II works at 256²: attention only at the coarsest level (32²) keeps it cheap on CPU.
    return dict(common, sample_size=256, in_channels=6, layers_per_block=1, block_out_channels=[16, 32, 32, 64],
                down_block_types=["ResnetDownsampleBlock2D"] * 3 + ["SimpleCrossAttnDownBlock2D"],
                up_block_types=["SimpleCrossAttnUpBlock2D"] + ["ResnetUpsampleBlock2D"] * 3,
                class_embed_type="timestep",  # noise level of the condition → class embedding
                mid_block_scale_factor=1.414, time_embedding_act_fn="gelu")


def build_unet(stage: int):
    from diffusers import UNet2DConditionModel

    return _round_to_fp16(UNet2DConditionModel(**unet_kwargs(stage)).eval())


def build_schedulers(stage: int) -> dict[str, Any]:
    """IF's scheduler configs (diffusers scripts/convert_if.py)."""
    from diffusers import DDPMScheduler

    out = {"scheduler": DDPMScheduler(variance_type="learned_range", beta_schedule="squaredcos_cap_v2",
                                      prediction_type="epsilon", thresholding=True, dynamic_thresholding_ratio=0.95,
                                      sample_max_value=1.5 if stage == 1 else 1.0)}
    if stage == 2:
        out["image_noising_scheduler"] = DDPMScheduler(beta_schedule="squaredcos_cap_v2")
    return out


def build_components(stage: int, seed: int = SEED) -> dict[str, Any]:
    """In-memory tiny components (fp32 modules), deterministic for a given seed."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        tokenizer = build_tokenizer()
        text_encoder = build_text_encoder(len(tokenizer))
        torch.manual_seed(seed + stage)
        unet = build_unet(stage)
    return {"unet": unet, "text_encoder": text_encoder, "tokenizer": tokenizer, **build_schedulers(stage)}


def _save_weights(components: dict[str, Any], folder: Path) -> None:
    for name in ("unet", "text_encoder"):
        module = components[name]
        module.to(torch.float16).save_pretrained(folder / name, variant="fp16")  # like the IF repos' fp16 files
        module.to(torch.float32)
    components["tokenizer"].save_pretrained(folder / "tokenizer")


def save_components(components: dict[str, Any], folder: str | Path, stage: int) -> Path:
    """``save_pretrained`` each component (weights as the fp16 variant) plus a ``model_index.json``."""
    import diffusers
    import transformers
    from transformers.utils import logging as tlog

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    bars = tlog.is_progress_bar_enabled()
    tlog.disable_progress_bar()  # "Writing model shards" bars for a 1 MB model are noise
    try:
        _save_weights(components, folder)
    finally:
        if bars:
            tlog.enable_progress_bar()
    index: dict[str, Any] = {
        "_class_name": "IFPipeline" if stage == 1 else "IFSuperResolutionPipeline",
        "_diffusers_version": diffusers.__version__,
        "unet": ["diffusers", "UNet2DConditionModel"],
        "text_encoder": ["transformers", "T5EncoderModel"],
        "tokenizer": ["transformers", type(components["tokenizer"]).__name__],
        "safety_checker": [None, None], "feature_extractor": [None, None], "watermarker": [None, None],
        "requires_safety_checker": False,
        "_castex": {"tiny": True, "version": TINY_VERSION, "transformers": transformers.__version__},
    }
    for name in ("scheduler", "image_noising_scheduler"):
        if name in components:
            components[name].save_pretrained(folder / name)
            index[name] = ["diffusers", "DDPMScheduler"]
    (folder / "model_index.json").write_text(json.dumps(index, indent=2) + "\n")
    return folder



def tiny_model_dir(model_id: str, root: Path | None = None) -> Path:
    """The model's folder, named with this module's code version (:mod:`castex.cache`)."""
    if model_id not in TINY_MODEL_IDS:
        return tiny_sd_model_dir(model_id, root)
    return (root or cache_root() / "models") / f"{model_id.replace('/', '--')}-v{TINY_VERSION}-{code_version((__name__,))[:12]}"


def ensure_tiny_model(model_id: str, root: Path | None = None) -> Path:
    """The folder of tiny model ``model_id`` (``castex/tiny-if-I``, ``-II``, ``castex/tiny-sd*``), built on first use."""
    if model_id not in TINY_MODEL_IDS:
        return ensure_tiny_sd_model(model_id, root)
    stage = TINY_MODEL_IDS[model_id]
    return build_once(tiny_model_dir(model_id, root), lambda tmp: save_components(build_components(stage), tmp, stage))
