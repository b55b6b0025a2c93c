"""Refine's first stage for a bare map: another tool's diffuse image → starting PBR maps.

kd comes from the image through castex's one reader (:func:`castex.images.read_image`,
OpenImageIO, the file's precision): 8/16-bit files are sRGB-encoded and decoded with
float math; float files (EXR, float TIFF) are *linear* by convention and taken as
they are. The map keeps the image's size unless ``texture.resize_inputs`` (then
``texture.size``, resized in float). The other maps take their DESIGN §4 initial
values. Stage II then refines these, conditioned on renders of them (paper Table 3).
A textured asset (its own base colour, metallic-roughness and normal maps) goes
through :mod:`castex.stages.import_asset` instead.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..config import CastexConfig
from ..errors import InputError
from ..io import write_json_atomic
from ..textures import PBRMaps, maps_from_images
from ..images import read_image


def load_diffuse(path: Path, size: int | None = None) -> tuple[torch.Tensor, tuple[int, int]]:
    """``[S, S, 3]`` linear albedo from an image file (``S`` = ``size``, or the file's own size when None)
    and the file's ``(width, height)``."""
    maps, original = _diffuse_maps(Path(path), size)
    return maps.kd, original


def _diffuse_maps(path: Path, size: int | None, **init) -> tuple[PBRMaps, tuple[int, int]]:
    if not path.is_file():
        raise InputError("diffuse map not found", path=path, hint="pass --diffuse with an existing PNG/JPEG/TIFF/EXR")
    pixels = read_image(path)
    maps, _ = maps_from_images(pixels, size=size, **init)
    return maps, (int(pixels.shape[1]), int(pixels.shape[0]))


def starting_maps(kd: torch.Tensor, cfg: CastexConfig) -> PBRMaps:
    """Maps with albedo ``kd`` and DESIGN §4's initial roughness / metallic / normal."""
    t = cfg.texture
    maps = PBRMaps.constant(tuple(kd.shape[:2]), kd=t.init_kd, roughness=t.init_roughness, metallic=t.init_metallic)
    maps.kd.copy_(kd)
    return maps


def run(diffuse: Path, cfg: CastexConfig, out_dir: Path) -> dict[str, str]:
    t = cfg.texture
    stage_dir = Path(out_dir) / "import_diffuse"
    report = stage_dir / "import_diffuse.json"
    report.unlink(missing_ok=True)
    maps, original = _diffuse_maps(Path(diffuse), t.size if t.resize_inputs else None,
                                   kd=t.init_kd, roughness=t.init_roughness, metallic=t.init_metallic)
    maps_path = maps.save(stage_dir / "maps.pt")
    h, w = maps.size
    write_json_atomic(report, {"diffuse": str(diffuse), "original_size": list(original),
                               "texture_size": [w, h], "resized": list(original) != [w, h],
                               "exact_file_pixels": sorted(maps.encoded), "maps": str(maps_path)})
    return {"maps": str(maps_path), "report": str(report)}


def node(inputs: dict[str, Path], cfg: CastexConfig, out_dir: Path, params: dict) -> dict[str, str]:
    """DAG entry point (castex.stages.dag)."""
    return run(inputs["diffuse"], cfg, out_dir)
