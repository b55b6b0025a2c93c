"""How renders are encoded for diffusion models — the one place that says it.

The renderer produces linear radiance ``[B, H, W, 3]``. Guidance models see it
clamped to [0, 1], sRGB-encoded (IEC 61966-2-1 piecewise curve) and
channels-first ``[B, 3, H, W]`` in [0, 1]; each guidance plugin maps [0, 1] to
its model's own range (e.g. [-1, 1]) itself. PNG previews use the same encoding.
"""

from __future__ import annotations

import torch


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """sRGB transfer curve (x >= 0 expected; differentiable, gradient finite at 0)."""
    x = x.clamp_min(0.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1.0 / 2.4) - 0.055)


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Inverse sRGB transfer curve."""
    x = x.clamp_min(0.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x.clamp_min(0.04045) + 0.055) / 1.055) ** 2.4)


def to_guidance(rgb_linear: torch.Tensor) -> torch.Tensor:
    """``[B, H, W, 3]`` linear radiance → ``[B, 3, H, W]`` sRGB in [0, 1]."""
    return linear_to_srgb(rgb_linear.clamp(0.0, 1.0)).permute(0, 3, 1, 2)


def to_uint8(rgb_linear: torch.Tensor) -> "torch.Tensor":
    """``[..., 3]`` linear → uint8 sRGB (for PNG previews), same encoding as guidance."""
    return (linear_to_srgb(rgb_linear.detach().clamp(0.0, 1.0)) * 255.0 + 0.5).to(torch.uint8)
