"""The differentiable PBR renderer: fixed visibility + PyTorch split-sum shading.

``Renderer(mesh, light, cfg, device)`` rasterizes views once (no gradient, cached
in a :class:`GBuffer` you pass back) and shades them from the texture maps
(differentiable w.r.t. the maps): interpolate UV / normal / tangent / position,
sample the maps with mipmapped trilinear filtering (LOD from screen-space UV
derivatives), tangent-space normal mapping, metallic-roughness split-sum shading,
background compositing and supersampling (render at ``resolution · cfg.supersample``,
box-filter down). Output is linear radiance; :mod:`castex.render.encoding` says how
it is encoded for guidance models.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..camera import Cameras
from ..config import RenderConfig
from ..errors import InputError
from ..mesh import MeshData
from ..textures import PBRMaps
from .gbuffer import GBuffer, pixel_rays, pixel_steps, ray_triangle_bary
from .light import EnvLight
from .rasterizer import make_rasterizer
from .shading import perturb_normal, shade
from .texture_sampling import make_taps, sample_maps, uv_lod
from ..mesh.process import vertex_normals
from ..mesh.unwrap import compute_tangents

__all__ = ["GBuffer", "RenderOutput", "Renderer", "EnvLight", "prepare_mesh_attributes"]


@dataclass
class RenderOutput:
    """rgb ``[B, H, W, 3]`` linear radiance composited over the background; alpha ``[B, H, W, 1]`` coverage."""

    rgb: torch.Tensor
    alpha: torch.Tensor


def prepare_mesh_attributes(mesh: MeshData) -> MeshData:
    """The mesh with normals and tangents filled in where missing (UVs are required)."""
    if mesh.uvs is None:
        raise InputError("the mesh has no UVs, so textures cannot be mapped onto it",
                         path=mesh.meta.get("source"), hint="run the unwrap stage (xatlas) first")
    normals = mesh.normals if mesh.normals is not None else vertex_normals(mesh.positions, mesh.faces)
    tangents = mesh.tangents
    if tangents is None:
        tangents = compute_tangents(mesh.positions, mesh.faces, mesh.uvs, normals)
    return MeshData(mesh.positions, mesh.faces, mesh.uvs, normals, tangents, mesh.to_original,
                    mesh.textures, mesh.meta, face_materials=mesh.face_materials,
                    material_textures=mesh.material_textures)


class Renderer:
    """Renders a fixed mesh under an :class:`EnvLight` from PBR maps (differentiable w.r.t. the maps)."""

    def __init__(self, mesh: MeshData, light: EnvLight, cfg: RenderConfig, device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.cfg = cfg
        self.mesh = prepare_mesh_attributes(mesh)
        self.light = light.to(self.device)
        f32 = dict(dtype=torch.float32, device=self.device)
        faces = torch.as_tensor(self.mesh.faces, dtype=torch.long, device=self.device)
        self.faces = faces
        self.positions = torch.as_tensor(self.mesh.positions, **f32)
        self._face_pos64 = torch.as_tensor(self.mesh.positions, dtype=torch.float64, device=self.device)[faces]
        self._face_uv = torch.as_tensor(self.mesh.uvs, **f32)[faces]  # [F, 3, 2]
        self._face_n = torch.as_tensor(self.mesh.normals, **f32)[faces]  # [F, 3, 3]
        self._face_t = torch.as_tensor(self.mesh.tangents, **f32)[faces]  # [F, 3, 4]
        self.backend_name, self.backend = make_rasterizer(cfg.rasterizer, self.positions, faces, self.device)

    # --- visibility (no gradient) ------------------------------------------------
    @torch.no_grad()
    def rasterize(self, cameras: Cameras, resolution: int, supersample: int | None = None) -> GBuffer:
        """G-buffer at ``resolution · supersample`` (default ``cfg.supersample``; pass it back to :meth:`render`).

        Also computes (once, no gradient) the per-pixel geometry shading needs: interpolated
        UVs and their screen-space derivatives, normals, tangents, view directions.
        """
        size = int(resolution) * (self.cfg.supersample if supersample is None else int(supersample))
        gb = self.backend.rasterize(cameras.to(self.device), size, size).to(self.device)
        self._geometry(gb, cameras)
        return gb

    @torch.no_grad()
    def _geometry(self, gb: GBuffer, cameras: Cameras) -> dict[str, torch.Tensor]:
        """Per-hit-pixel interpolated geometry (cached in the G-buffer)."""
        if "geom" in gb.cache:
            return gb.cache["geom"]
        b, h, w = gb.shape
        flat_tri = gb.tri_id.reshape(-1)
        idx = torch.nonzero(flat_tri >= 0).squeeze(1)
        view = idx // (h * w)
        tri = flat_tri[idx]
        bary = gb.bary.reshape(-1, 3)[idx].to(torch.float32)
        cams = cameras.to(self.device)
        origins, dirs = pixel_rays(cams, h, w)
        ddx, ddy = pixel_steps(cams, h, w)
        o, d = origins[view], dirs.reshape(-1, 3)[idx]
        tpos = self._face_pos64[tri]
        b0 = ray_triangle_bary(o, d, tpos)
        bdx = (ray_triangle_bary(o, d + ddx[view], tpos) - b0).to(torch.float32)
        bdy = (ray_triangle_bary(o, d + ddy[view], tpos) - b0).to(torch.float32)

        def interp(attr: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
            return (attr[tri] * weights.unsqueeze(-1)).sum(1)

        uv = interp(self._face_uv, bary)
        n = F.normalize(interp(self._face_n, bary), dim=-1, eps=1e-12)
        t4 = interp(self._face_t, bary)
        t = t4[:, :3] - n * (t4[:, :3] * n).sum(-1, keepdim=True)
        t = F.normalize(t, dim=-1, eps=1e-12)
        sign = torch.where(t4[:, 3] < 0, -1.0, 1.0)
        pos = (tpos * bary.to(torch.float64).unsqueeze(-1)).sum(1)
        v = F.normalize((o - pos), dim=-1).to(torch.float32)
        geom = {"idx": idx, "view": view, "uv": uv, "uv_dx": interp(self._face_uv, bdx),
                "uv_dy": interp(self._face_uv, bdy), "n": n, "t": t, "sign": sign, "v": v}
        gb.cache["geom"] = geom
        return geom

    # --- shading (differentiable w.r.t. the maps) -------------------------------------
    def render(
        self,
        maps: PBRMaps,
        cameras: Cameras,
        resolution: int,
        *,
        light_rotation_deg: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
        gbuffer: GBuffer | None = None,
        specular: bool = True,
        supersample: int | None = None,
        lod_bias: float = 0.0,
    ) -> RenderOutput:
        """Render ``maps`` from ``cameras`` at ``resolution²``.

        light_rotation_deg ``[B]`` turns the environment about +Y per view;
        background ``[B, 3]`` or ``[3]`` linear colour (default black); gbuffer: the
        result of :meth:`rasterize` for the same cameras and resolution; supersample overrides
        ``cfg.supersample``; lod_bias is added to every texture lookup's mip level (see
        :func:`castex.render.encoding.guidance_render_settings`).
        """
        ss = self.cfg.supersample if supersample is None else int(supersample)
        size = int(resolution) * ss
        gb = gbuffer if gbuffer is not None else self.rasterize(cameras, resolution, ss)
        b = len(cameras)
        if gb.shape != (b, size, size):
            raise ValueError(f"gbuffer is {gb.shape}, expected {(b, size, size)} "
                             f"(resolution {resolution} × supersample {ss}, {b} cameras)")
        g = self._geometry(gb, cameras)
        shaded = self.shade_points(maps, g, light_rotation_deg, specular, num_views=b, lod_bias=lod_bias)  # [P, 3]

        mask = gb.tri_id >= 0
        img = torch.zeros((b * size * size, 3), dtype=shaded.dtype, device=self.device)
        img = img.index_put((g["idx"],), shaded)
        alpha = mask.reshape(b, size, size, 1).to(shaded.dtype)
        if background is None:
            bg = torch.zeros((b, 3), dtype=shaded.dtype, device=self.device)
        else:
            bg = torch.as_tensor(background, dtype=shaded.dtype, device=self.device).reshape(-1, 3).expand(b, 3)
        rgb = img.view(b, size, size, 3) + (1.0 - alpha) * bg[:, None, None, :]
        if ss > 1:
            rgb = F.avg_pool2d(rgb.permute(0, 3, 1, 2), ss).permute(0, 2, 3, 1)
            alpha = F.avg_pool2d(alpha.permute(0, 3, 1, 2), ss).permute(0, 2, 3, 1)
        return RenderOutput(rgb, alpha)

    def shade_points(self, maps: PBRMaps, g: dict[str, torch.Tensor], light_rotation_deg: torch.Tensor | None,
                     specular: bool = True, num_views: int = 1, lod_bias: float = 0.0) -> torch.Tensor:
        """Sample the maps and shade the hit points of a cached geometry → ``[P, 3]``.

        ``cfg.diffuse_only`` shades kd·irradiance alone (see :func:`castex.render.shading.shade`)."""
        size = maps.size
        taps = make_taps(g["uv"], self.mip_levels(g, size, lod_bias), size)
        values = sample_maps([maps.kd, maps.roughness, maps.metallic, maps.normal], taps)  # [P, 8]
        kd, rough, metal = values[:, 0:3], values[:, 3:4], values[:, 4:5]
        n_ts = F.normalize(values[:, 5:8], dim=-1, eps=1e-12)
        n = perturb_normal(g["n"], g["t"], g["sign"], n_ts)
        rot = None
        if light_rotation_deg is not None:
            ang = torch.deg2rad(torch.as_tensor(light_rotation_deg, dtype=torch.float32, device=self.device))
            ang = ang.reshape(-1).expand(num_views)
            rot = (torch.cos(ang)[g["view"]], torch.sin(ang)[g["view"]])
        return shade(kd, rough, metal, n, g["v"], self.light, rot, specular, diffuse_only=self.cfg.diffuse_only)

    @staticmethod
    def mip_levels(g: dict[str, torch.Tensor], size: tuple[int, int], lod_bias: float = 0.0) -> torch.Tensor:
        """Mip level ``[P]`` each hit point of a cached geometry samples a ``size`` map at (bias included)."""
        lod = uv_lod(g["uv_dx"], g["uv_dy"], size)
        return (lod + lod_bias).clamp_min(0.0) if lod_bias else lod
