"""Brute-force ray/triangle visibility in torch: the reference the fast backends are checked against.

Every pixel ray is intersected with every triangle (Möller–Trumbore, float64),
in chunks; the nearest hit in front of the camera wins. O(pixels × triangles):
for tests and tiny meshes only.
"""

from __future__ import annotations

import torch

from ..camera import Cameras
from .gbuffer import GBuffer, pixel_rays


class TorchRasterizer:
    """Brute-force reference rasterizer (any device, slow)."""

    def __init__(self, positions, faces, device="cpu"):
        self.device = torch.device(device)
        pos = torch.as_tensor(positions, dtype=torch.float64, device=self.device)
        self.faces = torch.as_tensor(faces, dtype=torch.long, device=self.device)
        self.tri = pos[self.faces]  # [F, 3, 3]

    @classmethod
    def available(cls) -> bool:
        return True

    @torch.no_grad()
    def rasterize(self, cameras: Cameras, height: int, width: int, max_pairs: int = 1 << 22) -> GBuffer:
        origins, dirs = pixel_rays(cameras.to(self.device), height, width)  # [B, 3], [B, H, W, 3]
        b = len(cameras)
        o = origins[:, None, None, :].expand(b, height, width, 3).reshape(-1, 3).to(torch.float64)
        d = dirs.reshape(-1, 3).to(torch.float64)
        a, e1, e2 = self.tri[:, 0], self.tri[:, 1] - self.tri[:, 0], self.tri[:, 2] - self.tri[:, 0]
        n_rays, n_tri = d.shape[0], a.shape[0]
        best_t = torch.full((n_rays,), float("inf"), dtype=torch.float64, device=self.device)
        best_id = torch.full((n_rays,), -1, dtype=torch.long, device=self.device)
        best_uv = torch.zeros((n_rays, 2), dtype=torch.float64, device=self.device)
        step = max(1, max_pairs // max(n_tri, 1))
        for s in range(0, n_rays, step):
            dd, oo = d[s:s + step, None, :], o[s:s + step, None, :]  # [n, 1, 3]
            pvec = torch.linalg.cross(dd.expand(-1, n_tri, 3), e2[None].expand(dd.shape[0], -1, 3))
            det = (e1[None] * pvec).sum(-1)
            inv = 1.0 / torch.where(det.abs() < 1e-14, torch.full_like(det, 1e-14), det)
            tvec = oo - a[None]
            u = (tvec * pvec).sum(-1) * inv
            qvec = torch.linalg.cross(tvec, e1[None].expand_as(tvec))
            v = (dd * qvec).sum(-1) * inv
            t = (e2[None] * qvec).sum(-1) * inv
            hit = (det.abs() >= 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
            t = torch.where(hit, t, torch.full_like(t, float("inf")))
            tmin, idx = t.min(dim=1)
            found = torch.isfinite(tmin)
            best_t[s:s + step] = tmin
            best_id[s:s + step] = torch.where(found, idx, torch.full_like(idx, -1))
            rows = torch.arange(idx.shape[0], device=self.device)
            best_uv[s:s + step] = torch.stack([u[rows, idx], v[rows, idx]], -1)
        bary = torch.stack([1 - best_uv[:, 0] - best_uv[:, 1], best_uv[:, 0], best_uv[:, 1]], -1)
        bary = torch.where((best_id >= 0)[:, None], bary, torch.zeros_like(bary))
        return GBuffer(best_id.view(b, height, width), bary.view(b, height, width, 3).to(torch.float32),
                       best_t.view(b, height, width).to(torch.float32))
