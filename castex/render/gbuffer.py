"""The per-pixel visibility record all backends produce, and the primary rays they trace."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from ..camera import Cameras


@dataclass
class GBuffer:
    """Visibility of ``B`` views at ``H × W``: no gradient, computed once per camera.

    tri_id ``[B, H, W]`` int64 (−1 background); bary ``[B, H, W, 3]`` perspective-correct
    weights of the triangle's 3 vertices; depth ``[B, H, W]`` camera-space distance
    along the view axis (inf on background). ``cache`` holds derived per-pixel geometry
    the renderer computes the first time it shades this G-buffer: a G-buffer belongs
    to the cameras it was rasterized for.
    """

    tri_id: torch.Tensor
    bary: torch.Tensor
    depth: torch.Tensor
    cache: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.tri_id.shape)  # type: ignore[return-value]

    @property
    def mask(self) -> torch.Tensor:
        """``[B, H, W]`` bool, True where a triangle is seen."""
        return self.tri_id >= 0

    def to(self, device: torch.device | str) -> "GBuffer":
        return GBuffer(self.tri_id.to(device), self.bary.to(device), self.depth.to(device))


def pixel_rays(cameras: Cameras, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Primary rays through pixel centres: origins ``[B, 3]`` and directions ``[B, H, W, 3]``.

    Directions are not unit: their camera-space z is −1, so a hit distance along them
    is the camera-space depth. Row 0 is the top of the image.
    """
    dev = cameras.device
    tan_y = torch.tan(torch.deg2rad(cameras.fov_deg.to(torch.float64)) / 2)  # [B]
    tan_x = tan_y * (width / height)
    xs = (torch.arange(width, dtype=torch.float64, device=dev) + 0.5) / width * 2 - 1
    ys = 1 - (torch.arange(height, dtype=torch.float64, device=dev) + 0.5) / height * 2
    cx = xs[None, None, :] * tan_x[:, None, None]  # [B, 1, W]
    cy = ys[None, :, None] * tan_y[:, None, None]  # [B, H, 1]
    cam = torch.stack(torch.broadcast_tensors(cx, cy, -torch.ones_like(cx)), -1)  # [B, H, W, 3]
    rot = cameras.cam_to_world[:, :3, :3].to(torch.float64)  # columns: camera axes in world
    dirs = torch.einsum("bij,bhwj->bhwi", rot, cam)
    return cameras.eye.to(torch.float64), dirs


def pixel_steps(cameras: Cameras, height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space change of a :func:`pixel_rays` direction per pixel step right / down: ``[B, 3]`` each."""
    tan_y = torch.tan(torch.deg2rad(cameras.fov_deg.to(torch.float64)) / 2)
    tan_x = tan_y * (width / height)
    rot = cameras.cam_to_world[:, :3, :3].to(torch.float64)
    ddx = rot[:, :, 0] * (2 * tan_x / width)[:, None]
    ddy = -rot[:, :, 1] * (2 * tan_y / height)[:, None]
    return ddx, ddy


def ray_triangle_bary(o: torch.Tensor, d: torch.Tensor, tri: torch.Tensor) -> torch.Tensor:
    """Barycentrics ``[P, 3]`` of rays ``o + t·d`` (``[P, 3]``) on the planes of triangles ``[P, 3, 3]``.

    Möller–Trumbore without the inside test (points off the triangle get weights
    outside [0, 1]): used to differentiate barycentrics across a pixel.
    """
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    pvec = torch.linalg.cross(d, e2)
    det = (e1 * pvec).sum(-1)
    det = torch.where(det.abs() < 1e-20, torch.full_like(det, 1e-20), det)
    tvec = o - a
    u = (tvec * pvec).sum(-1) / det
    qvec = torch.linalg.cross(tvec, e1)
    v = (d * qvec).sum(-1) / det
    return torch.stack([1 - u - v, u, v], -1)


