"""nvdiffrast visibility on CUDA (optional: ``pip install -e ".[cuda]"``, i.e. ``diffrp-nvdiffrast``).

nvdiffrast is not on PyPI; ``diffrp-nvdiffrast`` packages it (import name ``nvdiffrast``)
as Python + CUDA sources that torch JIT-compiles on the first context (ninja + nvcc).

nvdiffrast rasterizes clip-space triangles; its output row 0 is the bottom of the
image (OpenGL), so rows are flipped to our top-first convention. Its (u, v) weight
vertices 0 and 1 (w = 1 − u − v weights vertex 2) and ``tri_id + 1`` is stored in
the last channel (0 = background). Depth is recomputed as camera-space distance
along −Z from the barycentrics so all backends report the same quantity.
"""

from __future__ import annotations

import torch

from ..camera import Cameras
from ..errors import ConfigError
from .gbuffer import GBuffer
from .rasterizer import module_available


class NvdiffrastRasterizer:
    """CUDA visibility with nvdiffrast's hardware-style rasterizer."""

    def __init__(self, positions, faces, device="cuda"):
        import nvdiffrast.torch as dr  # optional dependency: imported only here

        self.device = torch.device(device)
        if self.device.type != "cuda":
            raise ValueError("nvdiffrast needs a CUDA device")
        self._dr = dr
        try:  # the first context JIT-builds nvdiffrast's CUDA plugin
            self.ctx = dr.RasterizeCudaContext(device=self.device)
        except (RuntimeError, OSError, ImportError) as exc:
            first = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:200]
            raise ConfigError(f"rasterizer 'nvdiffrast' could not build or load its CUDA plugin: {first}",
                              hint="it needs ninja and the CUDA toolkit's nvcc matching torch's CUDA; "
                                   "or use render.rasterizer=embree") from None
        self.pos = torch.as_tensor(positions, dtype=torch.float32, device=self.device)
        self.faces = torch.as_tensor(faces, dtype=torch.int32, device=self.device).contiguous()

    @classmethod
    def available(cls) -> bool:
        return module_available("nvdiffrast") and torch.cuda.is_available()

    @torch.no_grad()
    def rasterize(self, cameras: Cameras, height: int, width: int) -> GBuffer:
        cams = cameras.to(self.device)
        homo = torch.cat([self.pos, torch.ones_like(self.pos[:, :1])], -1)  # [V, 4]
        cam_space = homo[None] @ cams.world_to_cam.transpose(1, 2)  # [B, V, 4]
        clip = (cam_space @ cams.projection().transpose(1, 2)).contiguous()
        rast, _ = self._dr.rasterize(self.ctx, clip, self.faces, (height, width))
        rast = rast.flip(1)
        tri = rast[..., 3].round().long() - 1
        u, v = rast[..., 0], rast[..., 1]
        hit = tri >= 0
        bary = torch.stack([u, v, 1 - u - v], -1) * hit[..., None]
        # depth = −z_cam interpolated with the (perspective-correct) barycentrics
        safe = tri.clamp_min(0)
        zc = -cam_space[..., 2]  # [B, V]
        fz = torch.gather(zc, 1, self.faces.long()[safe.view(len(cams), -1)].view(len(cams), -1)).view(
            len(cams), height, width, 3)
        depth = torch.where(hit, (fz * bary).sum(-1), torch.full_like(u, float("inf")))
        return GBuffer(tri, bary, depth)
