"""``castex render``'s work: a mesh through the pipeline's own load → preprocess → unwrap and prepare_light
stages (in a hidden work folder), then castex's renderer, one PNG per view and ``views.json``.

Imported by :func:`castex.commands.render` once the job is validated (this module loads torch).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import torch
import typer

from .camera import eval_cameras, sample_training_cameras
from .config import MeshConfig, RenderConfig, UnwrapConfig
from .device import resolve_device
from .errors import ConfigError
from .io import write_json_atomic
from .log import progress_bar
from .materials import strip_mesh
from .mesh import MeshData
from .render import Renderer
from .render.light import EnvLight
from .render.preview import maps_from_material, maps_from_path, write_png
from .stages import load, prepare_light, preprocess, unwrap


def render_views(mesh: Path, out: Path, textures: Optional[Path], envmap: Optional[Path], views: str, resolution: int,
                 scale: float, background: tuple[float, float, float], supersample: int, seed: int, device: str,
                 rasterizer: str) -> None:
    """Render ``mesh`` with ``textures`` (or its own material) under ``envmap`` (or the studio light) to ``out``."""
    try:
        cfg = RenderConfig(device=device, rasterizer=rasterizer, supersample=supersample, envmap_scale=scale,
                           envmap=str(envmap) if envmap else None)
    except ValueError as exc:  # pydantic's ValidationError is a ValueError
        raise ConfigError(f"invalid render option: {exc}") from None
    # the pipeline's own stages (files in a hidden work folder): load → preprocess → unwrap, prepare_light
    work = out / ".castex-render"
    loaded = load.run(mesh, work)["mesh"]
    has_uvs = MeshData.load(loaded).uvs is not None
    if not has_uvs and textures is not None:
        raise ConfigError("the mesh has no UVs, so --textures cannot be mapped onto it", path=mesh,
                          hint="render the textured asset castex exported (asset.glb / asset.obj) instead")
    normalized = preprocess.run(loaded, MeshConfig(), work)["mesh"]
    uv_mesh = unwrap.run(normalized, UnwrapConfig(mode="keep" if has_uvs else "xatlas"), 1024, work)["mesh"]
    mesh_data = MeshData.load(uv_mesh)
    maps = maps_from_path(textures) if textures is not None else maps_from_material(mesh_data)
    if views == "eval":
        cams = eval_cameras(extent=2.0)
    else:
        try:
            n = int(views)
        except ValueError:
            raise ConfigError(f"--views {views!r} is neither 'eval' nor a number") from None
        if n < 1:
            raise ConfigError("--views must be at least 1")
        cams = sample_training_cameras(n, cfg, torch.Generator().manual_seed(seed))
    dev = resolve_device(device)
    light = EnvLight.load(prepare_light.run(None, cfg, work)["light"], device=dev)
    renderer = Renderer(strip_mesh(mesh_data), light, cfg, dev)  # one texture set per material, side by side
    maps = maps.to(dev)
    bg = torch.tensor(background, dtype=torch.float32)
    written = []
    with torch.no_grad(), progress_bar(len(cams), "render", unit="view") as bar:
        for i in range(len(cams)):
            out_i = renderer.render(maps, cams[i], resolution, background=bg)
            written.append(write_png(out / f"view_{i:03d}.png", out_i.rgb[0]))
            bar.update(1)
    write_json_atomic(out / "views.json", {
        "mesh": str(mesh), "textures": str(textures) if textures else "mesh material",
        "envmap": str(envmap) if envmap else "builtin:studio", "resolution": resolution,
        "rasterizer": renderer.backend_name, "device": str(dev),
        "views": [{"file": p.name, "azimuth_deg": float(cams.azimuth_deg[i]), "elevation_deg": float(cams.elevation_deg[i]),
                   "eye": cams.eye[i].tolist(), "fov_deg": float(cams.fov_deg[i])} for i, p in enumerate(written)],
    })
    typer.echo(f"wrote {len(written)} renders to {out}")
