"""Stage ``encode_prompt``: encode the prompt's view variants and the negative prompt once
(T5 for IF, CLIP for Stable Diffusion: whichever ``text_encoder/`` the repository holds).

Writes ``out_dir/prompt/embeddings.pt`` (:class:`castex.guidance.base.PromptEmbeddings`)
and ``out_dir/prompt/embeddings.json`` (report, written last). Encodings are
cached in ``cache_dir`` (default ``$CASTEX_CACHE/embeddings``, i.e.
``~/.cache/castex/embeddings``) keyed by the prompt, the text encoder's weights,
the exact variant texts and this module's code version (:mod:`castex.cache`), so encoding the same prompt again never builds T5
(T5-XXL is the memory hog). The encoder is freed before returning.
"""

from __future__ import annotations

import gc
import time
from pathlib import Path
from typing import Any

import torch

from ..config import GuidanceConfig
from ..cache import load_or_build, entry_path, weights_identity
from ..io import sha256_file, write_json_atomic
from ..guidance.base import PromptEmbeddings
from ..guidance.prompts import IF_MAX_LENGTH, view_prompts, encode_texts
from ..guidance.deepfloyd import TEXT_COMPONENTS, load_text_encoder, resolve_device, resolve_dtype, resolve_model_dir
from ..guidance.stable_diffusion import encode_texts_clip, is_clip_text_encoder, load_clip_text_encoder

def text_encoder_source(cfg: GuidanceConfig) -> tuple[str, str | None]:
    """(id, local folder or None) of the T5 encoder: ``text_encoder_id``, unless ``model_path``
    holds ``text_encoder/`` and ``tokenizer/`` (every IF repository ships the same T5-XXL)."""
    if cfg.model_path:
        p = Path(cfg.model_path).expanduser()
        if (p / "text_encoder").is_dir() and (p / "tokenizer").is_dir():
            return cfg.text_encoder_id, str(p)
    return cfg.text_encoder_id, None


def cache_entry(prompt: str, encoder_id: str, texts: dict[str, str], negative_prompt: str,
                encoder_path: str | None = None, view_thresholds: tuple[float, float] = (45.0, 45.0),
                cache_dir: Path | None = None) -> Path:
    """The machine-cache file of these embeddings (:mod:`castex.cache`: key = inputs + code version)."""
    params = {"prompt": prompt, "encoder": weights_identity(encoder_id, encoder_path), "texts": texts,
              "negative": negative_prompt, "max_length": IF_MAX_LENGTH, "views": list(view_thresholds)}
    return entry_path("embeddings", params, (__name__,), suffix=".pt", root=cache_dir)


def _encode(texts: list[str], encoder_id: str, encoder_path: str | None, device: str) -> torch.Tensor:
    dev = resolve_device(device)
    folder = resolve_model_dir(encoder_id, encoder_path, components=TEXT_COMPONENTS,
                               setting="stage_1.guidance.model_path")
    if is_clip_text_encoder(folder):  # Stable Diffusion repositories: CLIP instead of T5
        tokenizer, encoder = load_clip_text_encoder(folder, dev, resolve_dtype("auto", dev))
        encode = encode_texts_clip
    else:
        tokenizer, encoder = load_text_encoder(folder, dev, resolve_dtype("auto", dev))
        encode = encode_texts
    try:
        return encode(tokenizer, encoder, texts)
    finally:
        del encoder, tokenizer
        gc.collect()
        if dev.type == "cuda":
            torch.cuda.empty_cache()


def run(prompt: str, cfg: GuidanceConfig, out_dir: Path, *, cache_dir: Path | None = None,
        device: str = "auto") -> dict[str, Any]:
    """Encode ``prompt`` (view variants + negative prompt) into ``out_dir/prompt/``; returns the report."""
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    encoder_id, encoder_path = text_encoder_source(cfg)
    texts = view_prompts(prompt, cfg.view_prompts, cfg.view_prompt_wording)
    cached = cache_entry(prompt, encoder_id, texts, cfg.negative_prompt, encoder_path,
                         (cfg.view_front_deg, cfg.view_overhead_deg), cache_dir)
    key = cached.stem
    embeddings_path = out_dir / "prompt" / "embeddings.pt"

    def encode() -> PromptEmbeddings:
        names = list(texts)
        enc = _encode([texts[n] for n in names] + [cfg.negative_prompt], encoder_id, encoder_path, device)
        return PromptEmbeddings(prompt=prompt, model_id=encoder_id, cond={n: enc[i] for i, n in enumerate(names)},
                                uncond=enc[-1], texts=texts, negative_prompt=cfg.negative_prompt,
                                front_deg=cfg.view_front_deg, overhead_deg=cfg.view_overhead_deg)

    # a corrupt or foreign cache entry fails the safe load and is re-encoded, not trusted
    emb, hit = load_or_build(cached, encode, lambda e, p: e.save(p), PromptEmbeddings.load)
    emb.save(embeddings_path)  # deterministic bytes: the same embeddings hash the same
    report = {
        "stage": "encode_prompt",
        "prompt": prompt,
        "negative_prompt": cfg.negative_prompt,
        "text_encoder_id": encoder_id,
        "text_encoder_path": encoder_path,
        "variants": texts,
        "shape": list(emb.uncond.shape),
        "cache_key": key,
        "cache_hit": hit,
        "cache_file": str(cached),
        "embeddings": str(embeddings_path),
        "sha256": sha256_file(embeddings_path),
        "seconds": round(time.perf_counter() - t0, 3),
    }
    write_json_atomic(out_dir / "prompt" / "embeddings.json", report)
    return report


def node(inputs: dict[str, Path], cfg, out_dir: Path, params: dict) -> dict[str, Path]:
    """DAG entry point (castex.stages.dag): stage I's text encoder, or stage II's when stage I is off."""
    g = cfg.stage_1.guidance if cfg.stage_1.enabled else cfg.stage_2.guidance
    report = run(params["prompt"], g, out_dir)
    return {"embeddings": Path(report["embeddings"]), "report": Path(out_dir) / "prompt" / "embeddings.json"}
