"""Embree (via embreex) visibility on the CPU: one primary ray per pixel.

Rays are ``eye + t·d`` with ``d`` scaled so its camera-space z is −1, so Embree's
``tfar`` is the camera-space depth directly. Barycentrics: Embree's (u, v) weight
vertices 1 and 2, so ours are (1 − u − v, u, v).
"""

from __future__ import annotations

import numpy as np
import torch

from ..camera import Cameras
from .gbuffer import GBuffer, pixel_rays
from .rasterizer import module_available


class EmbreeRasterizer:
    """CPU visibility with Intel Embree (pip embreex); results are moved to ``device``."""

    def __init__(self, positions, faces, device="cpu"):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.device = torch.device(device)
        pos = np.asarray(torch.as_tensor(positions).detach().cpu().numpy(), dtype=np.float64)
        fac = np.asarray(torch.as_tensor(faces).detach().cpu().numpy(), dtype=np.int64)
        self.scene = rtcore_scene.EmbreeScene()
        # triangle soup [F, 3, 3]: prim ids are then face indices
        self._mesh = TriangleMesh(self.scene, np.ascontiguousarray(pos[fac], dtype=np.float32))

    @classmethod
    def available(cls) -> bool:
        return module_available("embreex")

    @torch.no_grad()
    def rasterize(self, cameras: Cameras, height: int, width: int) -> GBuffer:
        origins, dirs = pixel_rays(cameras.to("cpu"), height, width)  # [B, 3], [B, H, W, 3]
        b = len(cameras)
        o = origins[:, None, None, :].expand(b, height, width, 3).reshape(-1, 3).numpy().astype(np.float32)
        d = dirs.reshape(-1, 3).numpy().astype(np.float32)
        res = self.scene.run(np.ascontiguousarray(o), np.ascontiguousarray(d), output=1)
        tri = torch.from_numpy(res["primID"].astype(np.int64))
        u = torch.from_numpy(res["u"].astype(np.float32))
        v = torch.from_numpy(res["v"].astype(np.float32))
        hit = tri >= 0
        bary = torch.stack([1 - u - v, u, v], -1) * hit[:, None]
        depth = torch.where(hit, torch.from_numpy(res["tfar"].astype(np.float32)), torch.tensor(float("inf")))
        tri = torch.where(hit, tri, torch.full_like(tri, -1))
        gb = GBuffer(tri.view(b, height, width), bary.view(b, height, width, 3), depth.view(b, height, width))
        return gb.to(self.device)
