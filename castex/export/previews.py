"""Contact sheet and turntable: renders of the textured asset with castex's own renderer.

- ``previews/contact_sheet.png``: the 20 evaluation views (:func:`castex.camera.eval_cameras`,
  DESIGN §4) in a 5 × 4 grid, composited on white, each ``preview_resolution``²;
- ``previews/turntable.gif``: ``turntable_frames`` views all around at
  ``turntable_elevation_deg`` (same camera distance and field of view as the
  evaluation views), looping, ``turntable_fps`` frames per second (imageio).

Lighting: the built-in studio light at :data:`castex.data.VIEW_LIGHT_SCALE`, as ``castex render`` lights by default.
Images are encoded like every castex preview (:func:`castex.render.encoding.to_uint8`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..config import ExportConfig, RenderConfig
from ..data import VIEW_LIGHT_SCALE
from ..device import resolve_device
from ..io import atomic_path
from ..mesh import MeshData
from ..textures import PBRMaps
from ..render.encoding import to_uint8
from ..camera import eval_cameras, orbit_cameras
from ..images import write_image
from ..render import EnvLight, Renderer

GRID_COLUMNS = 5
WHITE = (1.0, 1.0, 1.0)




def render_views(renderer, maps: PBRMaps, cameras, resolution: int, batch: int = 5) -> np.ndarray:
    """``[B, H, W, 3]`` uint8 sRGB renders on white, ``batch`` views at a time (bounded memory)."""
    out = []
    dev_maps = maps.to(renderer.device)
    with torch.no_grad():
        for i in range(0, len(cameras), batch):
            cams = cameras[i:i + batch].to(renderer.device)
            res = renderer.render(dev_maps, cams, resolution, background=torch.tensor(WHITE))
            out.append(to_uint8(res.rgb).cpu().numpy())
    return np.concatenate(out, axis=0)


def grid(images: np.ndarray, columns: int = GRID_COLUMNS, pad: int = 2) -> np.ndarray:
    """``[B, H, W, 3]`` uint8 → one ``[rows·(H+pad)+pad, cols·(W+pad)+pad, 3]`` sheet on white."""
    b, h, w, c = images.shape
    rows = -(-b // columns)
    sheet = np.full((rows * (h + pad) + pad, columns * (w + pad) + pad, c), 255, dtype=np.uint8)
    for i, img in enumerate(images):
        r, k = divmod(i, columns)
        y, x = pad + r * (h + pad), pad + k * (w + pad)
        sheet[y:y + h, x:x + w] = img
    return sheet


def turntable_cameras(frames: int, elevation_deg: float, extent: float = 2.0):
    """``frames`` cameras evenly around +Y, at the evaluation views' distance and field of view."""
    ev = eval_cameras(extent)
    radius = float(ev.eye[0].norm())
    azimuth = torch.arange(frames, dtype=torch.float64) * (360.0 / frames)
    return orbit_cameras(azimuth, torch.full((frames,), float(elevation_deg)), radius, float(ev.fov_deg[0]))


def write_previews(mesh: MeshData, maps: PBRMaps, cfg: ExportConfig, out_dir: Path) -> dict[str, Path]:
    """Render and write the contact sheet and/or turntable (per ``cfg``) into ``out_dir``; return their paths."""
    import imageio.v3 as iio

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    device = resolve_device(cfg.preview_device)
    rcfg = RenderConfig(device=str(device), supersample=cfg.preview_supersample)
    renderer = Renderer(mesh, EnvLight.default(scale=VIEW_LIGHT_SCALE), rcfg, device)
    res = int(cfg.preview_resolution)
    written: dict[str, Path] = {}
    if cfg.contact_sheet:
        sheet = grid(render_views(renderer, maps, eval_cameras(2.0), res))
        written["contact_sheet"] = write_image(out_dir / "contact_sheet.png", sheet, color=True)
    if cfg.turntable:
        frames = render_views(renderer, maps, turntable_cameras(cfg.turntable_frames, cfg.turntable_elevation_deg), res)
        path = out_dir / "turntable.gif"
        with atomic_path(path) as tmp:
            iio.imwrite(tmp, frames, extension=".gif", duration=1000.0 / cfg.turntable_fps, loop=0)
        written["turntable"] = path
    return written
