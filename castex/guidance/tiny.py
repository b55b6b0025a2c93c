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
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch

from ..data import TINY_MODEL_IDS, is_tiny_model_id  # noqa: F401  (re-exported: the guidance code asks here)
from .base import cache_root

TINY_VERSION = 2  # bump when the architecture or corpus changes: a new folder is built
SEED = 1234
T5_DIM = 32

# A small built-in corpus for the tokenizer: prompt-like words and the view suffixes.
_CORPUS = """
a cow a horse a dog a cat a rubber duck a teapot a wooden chair a leather armchair a stone statue a bronze bust
a ceramic vase painted blue a red sports car a vintage motorcycle a treasure chest a medieval helmet a robot
a fox a rabbit a turtle an owl a dragon a knight a castle a lamp a shoe a sneaker a backpack a guitar a drum
made of wood metal gold silver rust moss marble brick fabric plastic glass leather fur scales feathers
old new shiny matte dirty clean weathered painted carved polished cracked striped spotted checkered
red orange yellow green blue purple pink brown black white gray grey beige cyan magenta
front view side view back view overhead view bottom view, a photo of, highly detailed, realistic, 3d render
spot blub bob the with and of in on at from by for to
"""


def tiny_corpus() -> list[str]:
    lines = [ln.strip() for ln in _CORPUS.strip().splitlines() if ln.strip()]
    words = " ".join(lines).split()
    # Repeat with a few shifted phrasings so Unigram sees frequent sub-words.
    return lines * 4 + [" ".join(words[i:i + 6]) for i in range(0, len(words), 3)]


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


def _round_to_fp16(model: torch.nn.Module) -> torch.nn.Module:
    """Make every weight exactly representable in fp16 (so the fp16 files reload exactly)."""
    with torch.no_grad():
        for t in list(model.parameters()) + list(model.buffers()):
            if t.is_floating_point():
                t.copy_(t.half().float())
    return model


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
    from ..cache import code_version

    if model_id not in TINY_MODEL_IDS:
        from .tiny_sd import tiny_sd_model_dir

        return tiny_sd_model_dir(model_id, root)
    return (root or cache_root() / "models") / f"{model_id.replace('/', '--')}-v{TINY_VERSION}-{code_version((__name__,))[:12]}"


def build_once(target: Path, build: Any) -> Path:
    """Run ``build(tmp_folder)`` once and rename the folder to ``target`` (which gets ``model_index.json``).

    Built into a temporary sibling and renamed into place, under a file lock, so
    concurrent first uses and crashes never leave a half-written folder.
    """
    from filelock import FileLock

    from ..cache import tree_intact, write_tree_manifest

    if tree_intact(target):  # every file as written: a planted or edited file means a rebuild
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    from diffusers.utils import logging as dlog

    from .deepfloyd import FROM_PRETRAINED_LOCK

    dlog.set_verbosity_error()  # "modules to keep in float32" chatter while casting for the fp16 files
    # threads of this process: the model lock (building models is not thread-safe); other processes: the file lock
    with FROM_PRETRAINED_LOCK, FileLock(str(target) + ".lock"):
        if tree_intact(target):
            return target
        tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=target.parent))
        try:
            build(tmp)
            write_tree_manifest(tmp)
            if target.exists():  # a stale, incomplete folder
                shutil.rmtree(target)
            os.replace(tmp, target)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def ensure_tiny_model(model_id: str, root: Path | None = None) -> Path:
    """The folder of tiny model ``model_id`` (``castex/tiny-if-I``, ``-II``, ``castex/tiny-sd*``), built on first use."""
    if model_id not in TINY_MODEL_IDS:
        from .tiny_sd import ensure_tiny_sd_model

        return ensure_tiny_sd_model(model_id, root)
    stage = TINY_MODEL_IDS[model_id]
    return build_once(tiny_model_dir(model_id, root), lambda tmp: save_components(build_components(stage), tmp, stage))
