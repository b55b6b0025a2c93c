"""Known-answer texture recovery: how close optimized maps come to a known texture.

With ``reference`` guidance (the closed-form diffusion model of known target
renders, DESIGN §7) SDS becomes a multi-view photometric fit, so a run must
recover the reference texture. This module scores a result:

- on the paper protocol's 20 evaluation views (:func:`protocol_views`: elevation 0°
  at four azimuths, 30° and 60° at every 45°, camera distance 1.4 × the extent) —
  closer and higher than most training views;
- under the light the caller passes — give it a *different* light than the one the
  maps were trained under (relighting): light baked into the albedo then shows up as
  an error, which a score under the training light cannot see;
- in texture space: albedo PSNR inside the UV islands, over all island texels and over
  the texels the scoring views actually see.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .config import RenderConfig
from .mesh import MeshData
from .optimize import ViewBatch
from .textures import PBRMaps, linear_to_srgb
from .camera import eval_cameras, orbit_cameras
from .render import Renderer
from .mesh.unwrap import rasterize_uv


def held_out_views(n: int = 8, radius: float = 4.4, fov_deg: float = 30.0) -> ViewBatch:
    """``n`` fixed views between the training samples' continuum: azimuth 22.5° + k·360°/n,
    elevation alternating +25° / −10°, unrotated light, white background."""
    k = torch.arange(n, dtype=torch.float32)
    azimuth = 22.5 + k * (360.0 / n)
    elevation = torch.where(k % 2 == 0, torch.tensor(25.0), torch.tensor(-10.0))
    cameras = orbit_cameras(azimuth, elevation, radius=radius, fov_deg=fov_deg)
    return ViewBatch(cameras, torch.zeros(n), torch.ones(n, 3))


def protocol_views(extent: float = 2.0) -> ViewBatch:
    """The 20 evaluation views of the paper's protocol (:func:`castex.camera.eval_cameras`) for a
    mesh of largest extent ``extent``: unrotated light, white background."""
    cameras = eval_cameras(extent=extent)
    n = len(cameras)
    return ViewBatch(cameras, torch.zeros(n), torch.ones(n, 3))


def visible_texels(renderer, views: ViewBatch, resolution: int, size: int) -> torch.Tensor:
    """``[size, size]`` bool: texels of a ``size²`` map that ``views`` see.

    Renders at ``2·resolution`` sampling mip level 0 only (a large negative LOD bias: coarse
    levels would hand every pixel's gradient to whole texture blocks), marks the texels whose
    bilinear taps get a non-zero kd gradient, and dilates by one texel (3×3) to close the
    gaps between pixel samples.
    """
    maps = PBRMaps.constant(size).to(renderer.device)
    maps.kd.requires_grad_(True)
    out = renderer.render(maps, views.cameras, 2 * resolution, light_rotation_deg=views.light_rotation_deg,
                          background=views.background, lod_bias=-1e9)
    out.rgb.sum().backward()
    hit = (maps.kd.grad.abs().sum(-1) > 0).float()[None, None]
    return (torch.nn.functional.max_pool2d(hit, 3, stride=1, padding=1)[0, 0] > 0).cpu()


def masked_psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    """PSNR in dB of ``a`` vs ``b`` (``[..., C]`` in [0, 1]) over the pixels where ``mask`` (``[...]``) is true."""
    mse = ((a - b) ** 2).mean(dim=-1)[mask].mean().item()
    return float("inf") if mse == 0 else 10.0 * float(np.log10(1.0 / mse))


def ssim(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean SSIM of ``[B, H, W, 3]`` images in [0, 1] (scikit-image, Gaussian window as Wang et al.)."""
    from skimage.metrics import structural_similarity

    scores = [structural_similarity(x.cpu().double().numpy(), y.cpu().double().numpy(), data_range=1.0,
                                    channel_axis=-1, gaussian_weights=True, sigma=1.5, use_sample_covariance=False)
              for x, y in zip(a, b)]
    return float(np.mean(scores))


@dataclass
class RecoveryScore:
    view_psnr: float  # dB, sRGB renders, inside the object mask, held-out views
    view_ssim: float  # full frame (white background) held-out views
    texture_psnr: float  # dB, sRGB albedo inside the UV islands
    resolution: int
    visible_texture_psnr: float = float("nan")  # dB, sRGB albedo on the island texels the views see

    def as_dict(self) -> dict[str, float]:
        return {"view_psnr_db": round(self.view_psnr, 3), "view_ssim": round(self.view_ssim, 5),
                "texture_psnr_db": round(self.texture_psnr, 3),
                "visible_texture_psnr_db": round(self.visible_texture_psnr, 3), "resolution": self.resolution}


@torch.no_grad()
def score_recovery(mesh: MeshData, light, render_cfg: RenderConfig, maps: PBRMaps, reference: PBRMaps,
                   resolution: int, views: ViewBatch | None = None, device: str | torch.device = "cpu") -> RecoveryScore:
    """Compare renders of ``maps`` and ``reference`` under ``light`` on ``views`` (default: the 20
    protocol views), and the albedo in texture space (all island texels / those the views see)."""
    return score_recoveries(mesh, light, render_cfg, [maps], reference, resolution, views, device)[0]


def score_recoveries(mesh: MeshData, light, render_cfg: RenderConfig, maps: list[PBRMaps], reference: PBRMaps,
                     resolution: int, views: ViewBatch | None = None,
                     device: str | torch.device = "cpu") -> list[RecoveryScore]:
    """:func:`score_recovery` of each of ``maps`` against one ``reference``: the reference's renders, its
    islands and the visible texels (a 2·resolution render with its backward of every view: the costly part)
    depend only on the mesh, light, views, resolution and map size, so they are computed once for all."""
    return score_recovery_grid(mesh, [light], render_cfg, [(m, reference) for m in maps], resolution, views,
                               device)[0]


@torch.no_grad()
def score_recovery_grid(mesh: MeshData, lights: list, render_cfg: RenderConfig,
                        pairs: list[tuple[PBRMaps, PBRMaps]], resolution: int, views: ViewBatch | None = None,
                        device: str | torch.device = "cpu") -> list[list[RecoveryScore]]:
    """``scores[i][j]`` = :func:`score_recovery` ``(mesh, lights[i], render_cfg, *pairs[j], resolution, views)``
    (``pairs[j]`` = (maps, reference)), with every render shared that can be: each distinct maps or reference
    object (by identity) is rendered once per light, and the visible texels are found once per map size.

    The visible texels are found under ``lights[0]`` and used for every light: a texel is marked where a
    view's mip-0 taps give its kd a non-zero gradient, and that gradient is (1 − metallic)·irradiance plus
    the specular term's, zero only where a light is black over a whole hemisphere, so any other light marks
    the same texels (tests/test_recovery.py checks the grid against :func:`score_recovery` one by one under
    two lights). With one light this is exactly :func:`score_recovery` of each pair."""
    views = (views or protocol_views()).to(torch.device(device))
    for m, reference in pairs:
        if m.size != reference.size:
            raise ValueError(f"maps {m.size} and reference {reference.size} differ in size")
    renderers = [Renderer(mesh, light, render_cfg, device) for light in lights]
    islands: dict[tuple[int, int], torch.Tensor] = {}
    seen: dict[tuple[int, int], torch.Tensor] = {}
    for _, reference in pairs:
        size = reference.size
        if size not in islands:
            islands[size] = torch.from_numpy(rasterize_uv(mesh.uvs, mesh.faces, size[0]) >= 0)
            with torch.enable_grad():
                seen[size] = visible_texels(renderers[0], views, resolution, size[0]) & islands[size]
    srgb_kd: dict[int, torch.Tensor] = {}
    for m in {id(x): x for pair in pairs for x in pair}.values():
        srgb_kd[id(m)] = linear_to_srgb(m.kd.cpu())

    def render(renderer: Renderer, renders: dict, m: PBRMaps) -> tuple[torch.Tensor, torch.Tensor]:
        """sRGB render [B, H, W, 3] (clamped) and object mask [B, H, W] of ``m``, once per renderer."""
        if id(m) not in renders:
            out = renderer.render(m.to(device), views.cameras, resolution, light_rotation_deg=views.light_rotation_deg,
                                  background=views.background)
            renders[id(m)] = (linear_to_srgb(out.rgb.clamp(0, 1)), out.alpha[..., 0] > 0.999)
        return renders[id(m)]

    scores = []
    for renderer in renderers:
        renders: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}  # id(maps) → its render under this light
        row = []
        for m, reference in pairs:
            target, mask = render(renderer, renders, reference)
            pred, _ = render(renderer, renders, m)
            pred_kd, ref_kd, size = srgb_kd[id(m)], srgb_kd[id(reference)], reference.size
            row.append(RecoveryScore(masked_psnr(pred, target, mask), ssim(pred, target),
                                     masked_psnr(pred_kd, ref_kd, islands[size]), resolution,
                                     masked_psnr(pred_kd, ref_kd, seen[size])))
        scores.append(row)
    return scores
