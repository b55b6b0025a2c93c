"""Randomly initialised models with the *published* shapes of SD 2.1-base and the SD ×4 upscaler, for benchmarks.

They cost what the real models cost per step (same layer types, widths, depths,
token counts) without the weights. Sources, translated to diffusers arguments
the way diffusers' single-file loader does (``diffusers/loaders/single_file_utils.py``):

- SD 2.x base, Stability-AI/stablediffusion ``configs/stable-diffusion/v2-inference.yaml``:
  UNet model_channels 320 × (1, 2, 4, 4), 2 res blocks, attention at downsampling 4, 2, 1
  with 64-channel heads (diffusers ``attention_head_dim`` = heads per level: 5, 10, 20, 20),
  context 1024 (OpenCLIP-ViT/H), linear projections in the transformers; VAE ch 128 ×
  (1, 2, 4, 4), 4 latent channels, scale factor 0.18215; scaled-linear betas 0.00085…0.012.
- ×4 upscaler, ``configs/stable-diffusion/x4-upscaling.yaml``: UNet in 7 / out 4,
  model_channels 256 × (1, 2, 2, 4), attention at downsampling 2, 4, 8 with 8 heads,
  self-attention disabled in the first three attention levels (``only_cross_attention``),
  ``num_classes: 1000`` (noise-level embedding), context 1024, v-parameterization; VAE ch 128 ×
  (1, 2, 4) (4× downsampling), scale factor 0.08333.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from .stable_diffusion import DEFAULT_MAX_NOISE_LEVEL, SDModel
from .tiny_sd import build_schedulers

KINDS = {"sd21-base": 1, "x4-upscaler": 2}


def sd21_base_unet_kwargs() -> dict[str, Any]:
    return dict(sample_size=64, in_channels=4, out_channels=4, layers_per_block=2,
                block_out_channels=[320, 640, 1280, 1280],
                down_block_types=["CrossAttnDownBlock2D"] * 3 + ["DownBlock2D"],
                up_block_types=["UpBlock2D"] + ["CrossAttnUpBlock2D"] * 3,
                cross_attention_dim=1024, attention_head_dim=[5, 10, 20, 20], use_linear_projection=True)


def x4_upscaler_unet_kwargs() -> dict[str, Any]:
    return dict(sample_size=128, in_channels=7, out_channels=4, layers_per_block=2,
                block_out_channels=[256, 512, 512, 1024],
                down_block_types=["DownBlock2D"] + ["CrossAttnDownBlock2D"] * 3,
                up_block_types=["CrossAttnUpBlock2D"] * 3 + ["UpBlock2D"],
                only_cross_attention=[True, True, True, False], attention_head_dim=8, cross_attention_dim=1024,
                num_class_embeds=1000, use_linear_projection=True)


def vae_kwargs(kind: str) -> dict[str, Any]:
    blocks, scale = ([128, 256, 512, 512], 0.18215) if kind == "sd21-base" else ([128, 256, 512], 0.08333)
    return dict(in_channels=3, out_channels=3, latent_channels=4, block_out_channels=blocks, layers_per_block=2,
                down_block_types=["DownEncoderBlock2D"] * len(blocks),
                up_block_types=["UpDecoderBlock2D"] * len(blocks),
                sample_size=512, scaling_factor=scale)


def _random_init(module: torch.nn.Module, device: torch.device, seed: int) -> torch.nn.Module:
    """Allocate a meta-device module on ``device`` and fill it: N(0, 0.02) matrices/kernels, unit norm
    scales, zero biases (seconds instead of minutes of default initialisation)."""
    module = module.to_empty(device=device)
    gen = torch.Generator(device=device).manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            if p.ndim > 1:
                p.normal_(0.0, 0.02, generator=gen)
            elif "norm" in name and name.endswith("weight"):
                p.fill_(1.0)
            else:
                p.zero_()
    return module


def random_sd_model(kind: str, device: torch.device, dtype: torch.dtype, seed: int = 0):
    """A :class:`~castex.guidance.stable_diffusion.SDModel` with random true-shape UNet + VAE (``kind``:
    ``sd21-base`` or ``x4-upscaler``) and the real repositories' scheduler configs."""
    from diffusers import AutoencoderKL, UNet2DConditionModel

    stage = KINDS[kind]
    with torch.device("meta"):
        unet = UNet2DConditionModel(**(sd21_base_unet_kwargs() if stage == 1 else x4_upscaler_unet_kwargs()))
        vae = AutoencoderKL(**vae_kwargs(kind))
    unet = _random_init(unet, device, seed).to(dtype).eval().requires_grad_(False)
    vae = _random_init(vae, device, seed + 1).to(dtype).eval().requires_grad_(False)
    if device.type == "cuda":
        unet.to(memory_format=torch.channels_last)
    sched = build_schedulers(stage)
    return SDModel(f"random/{kind}", Path("."), stage, unet, vae, sched["scheduler"], sched.get("low_res_scheduler"),
                   DEFAULT_MAX_NOISE_LEVEL, device, dtype)
