"""How renders are encoded for diffusion models — the one place that says it.

The renderer produces linear radiance ``[B, H, W, 3]``. What a guidance model
sees is set by two fields of :class:`castex.config.RenderConfig`:

- ``model_input: linear`` (the ``paper`` preset, as the public CasTex code): the
  linear radiance itself, channels-first ``[B, 3, H, W]``;
  ``model_input: srgb``: sRGB-encoded (IEC 61966-2-1 piecewise curve);
- ``clamp_model_input``: clamp to [0, 1] first (the ``paper`` preset: no). A
  clamped pixel has zero gradient, so under a bright light an over-exposed
  albedo could only be learned by going dark; unclamped, it keeps a gradient.

Each guidance plugin then maps the image ``rgb`` to its model's range itself
(``x = 2·rgb − 1`` for IF, :func:`castex.guidance.base.to_model_space`), which
also resizes to the model resolution (bilinear, antialiased).

Stage-I render size (``render.stage_1_mode``, :func:`guidance_render_settings`):
``downsample`` renders ``stage_1_render_size²`` (512², supersample 1) and lets
that resize bring it to 64², the public code's path; ``direct`` renders
``64·supersample`` pixels and biases the texture LOD by
``−log2(stage_1_render_size / (64·supersample))`` so the texture is sampled at
the same mip level as the downsample path (``render.lod_bias`` overrides).

PNG previews are always clamped and sRGB-encoded (:func:`to_uint8`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch

from ..textures import linear_to_srgb, srgb_to_linear  # noqa: F401  (srgb_to_linear re-exported; both live in castex.textures)

if TYPE_CHECKING:  # pragma: no cover
    from ..config import RenderConfig


def to_guidance(rgb_linear: torch.Tensor, model_input: str = "linear", clamp: bool = False) -> torch.Tensor:
    """``[B, H, W, 3]`` linear radiance → ``[B, 3, H, W]`` model input image (see module docstring).

    Defaults are the ``paper`` preset's (linear, unclamped); pass
    ``cfg.model_input, cfg.clamp_model_input`` of a :class:`RenderConfig`.
    """
    x = rgb_linear.clamp(0.0, 1.0) if clamp else rgb_linear
    if model_input == "srgb":
        x = linear_to_srgb(x)
    elif model_input != "linear":
        raise ValueError(f"unknown model_input {model_input!r}; expected 'linear' or 'srgb'")
    return x.permute(0, 3, 1, 2)


def guidance_render_settings(resolution: int, cfg: "RenderConfig", stage_1: bool) -> tuple[int, int, float]:
    """``(render size, supersample, LOD bias)`` for renders a guidance model sees at ``resolution²``.

    The renderer produces ``size·supersample`` pixels, box-filters them to ``size``;
    the guidance resizes ``size`` to ``resolution``. Stage II (and stage I in
    ``direct`` mode without the bias) render ``resolution`` at ``cfg.supersample``.
    """
    if not stage_1:  # stage_2_resize: bilinear-antialias renders the supersampled size, the guidance resizes it
        if getattr(cfg, "stage_2_resize", "box") == "bilinear-antialias":
            return int(resolution) * int(cfg.supersample), 1, 0.0
        return int(resolution), int(cfg.supersample), 0.0
    if cfg.stage_1_mode == "downsample":
        return int(max(cfg.stage_1_render_size, resolution)), 1, 0.0
    pixels = int(resolution) * int(cfg.supersample)
    bias = cfg.lod_bias if cfg.lod_bias is not None else -math.log2(max(cfg.stage_1_render_size, pixels) / pixels)
    return int(resolution), int(cfg.supersample), float(bias)


def to_uint8(rgb_linear: torch.Tensor) -> "torch.Tensor":
    """``[..., 3]`` linear → uint8 sRGB (for PNG previews), clamped to [0, 1]."""
    return (linear_to_srgb(rgb_linear.detach().clamp(0.0, 1.0)) * 255.0 + 0.5).to(torch.uint8)
