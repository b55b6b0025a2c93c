"""Randomly initialised UNets with the *shape* of real IF stage-I models, for benchmarks.

They cost what the real models cost per step (same layer types, widths, depths
and token counts) without needing the gated weights. The layouts are
reconstructions, not copies of the published configs: ``M`` (model_channels 192
× (1, 2, 3, 4), 3 res blocks per level, attention at 32/16/8, 372 M parameters;
published: 400 M) and ``XL`` (the same layout at model_channels 640, ≈ 4.1 G
parameters; published: 4.3 G). Stage II ``L`` (IF-II-L's super-resolution layout at
256²: model_channels 160 × (1, 2, 4, 6, 8), res blocks (2, 3, 4, 4, 4), cross-attention at
32² and 16², noise-level class embedding, 6 input channels = x_t ⊕ condition; ≈ 1.06 G
parameters; published: 1.2 G).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from .deepfloyd import IFStage
from .tiny import build_schedulers

WIDTHS = {"M": 192, "XL": 640}


def if_stage_1_kwargs(size: str = "M") -> dict[str, Any]:
    """UNet2DConditionModel arguments of an IF-I-{M,XL}-shaped model."""
    mc = WIDTHS[size]
    return dict(sample_size=64, in_channels=3, out_channels=6, layers_per_block=3,
                block_out_channels=[mc, 2 * mc, 3 * mc, 4 * mc],
                down_block_types=["ResnetDownsampleBlock2D"] + ["SimpleCrossAttnDownBlock2D"] * 3,
                up_block_types=["SimpleCrossAttnUpBlock2D"] * 3 + ["ResnetUpsampleBlock2D"],
                mid_block_type="UNetMidBlock2DSimpleCrossAttn", cross_attention_dim=4 * mc, encoder_hid_dim=4096,
                attention_head_dim=64, addition_embed_type="text", addition_embed_type_num_heads=64,
                cross_attention_norm="group_norm", resnet_time_scale_shift="scale_shift", act_fn="gelu")


STAGE_2_WIDTHS = {"L": 160}


def if_stage_2_kwargs(size: str = "L") -> dict[str, Any]:
    """UNet2DConditionModel arguments of an IF-II-L-shaped super-resolution model (256²)."""
    mc = STAGE_2_WIDTHS[size]
    return dict(sample_size=256, in_channels=6, out_channels=6, layers_per_block=[2, 3, 4, 4, 4],
                block_out_channels=[mc, 2 * mc, 4 * mc, 6 * mc, 8 * mc],
                down_block_types=["ResnetDownsampleBlock2D"] * 3 + ["SimpleCrossAttnDownBlock2D"] * 2,
                up_block_types=["SimpleCrossAttnUpBlock2D"] * 2 + ["ResnetUpsampleBlock2D"] * 3,
                mid_block_type="UNetMidBlock2DSimpleCrossAttn", cross_attention_dim=8 * mc, encoder_hid_dim=4096,
                attention_head_dim=64, addition_embed_type="text", addition_embed_type_num_heads=64,
                cross_attention_norm="group_norm", resnet_time_scale_shift="scale_shift", act_fn="gelu",
                class_embed_type="timestep", mid_block_scale_factor=1.414, time_embedding_act_fn="gelu",
                resnet_skip_time_act=True, resnet_out_scale_factor=1.414)


def random_if_stage_2(size: str, device: torch.device, dtype: torch.dtype, seed: int = 0):
    """An :class:`~castex.guidance.deepfloyd.IFStage` holding a random IF-II-shaped UNet (see :func:`random_if_stage_1`)."""
    return _random_stage(2, f"random/IF-II-{size}", if_stage_2_kwargs(size), device, dtype, seed)


def random_if_stage_1(size: str, device: torch.device, dtype: torch.dtype, seed: int = 0):
    """An :class:`~castex.guidance.deepfloyd.IFStage` holding a random IF-I-shaped UNet.

    Weights are allocated on the meta device and filled in place, so building
    even the XL shape takes seconds, not minutes of default initialisation.
    """
    return _random_stage(1, f"random/IF-I-{size}", if_stage_1_kwargs(size), device, dtype, seed)


def _random_stage(stage: int, model_id: str, kwargs: dict[str, Any], device: torch.device, dtype: torch.dtype,
                  seed: int):
    from diffusers import UNet2DConditionModel

    with torch.device("meta"):
        unet = UNet2DConditionModel(**kwargs)
    unet = unet.to_empty(device=device)
    gen = torch.Generator(device=device).manual_seed(seed)
    with torch.no_grad():
        for p in unet.parameters():
            if p.ndim > 1:
                p.normal_(0.0, 0.02, generator=gen)
            else:
                p.zero_()
    unet = unet.to(dtype).eval().requires_grad_(False)
    if device.type == "cuda":
        unet.to(memory_format=torch.channels_last)
    schedulers = build_schedulers(stage)
    return IFStage(model_id, Path("."), stage, unet, schedulers["scheduler"], schedulers.get("image_noising_scheduler"),
                   device, dtype)
