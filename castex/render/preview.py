"""Look at results: texture maps from files or the mesh's own material, rendered to PNGs.

Used by ``castex render``; the export stage's previews use :class:`castex.render.Renderer`
directly.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..errors import InputError
from ..mesh import MeshData
from ..textures import PBRMaps, maps_from_images
from .encoding import to_uint8
from ..materials import join_material_maps
from ..images import read_image, write_image

DEFAULT_KD = 0.8
DEFAULT_ROUGHNESS = 0.5
DEFAULT_METALLIC = 0.0


def maps_from_material(mesh: MeshData) -> PBRMaps:
    """The mesh's own material (``MeshData.textures``): base colour (sRGB), glTF metallicRoughness
    (roughness G, metallic B), tangent-space normal map; the preview defaults for what is missing.
    The same import as refine's (:func:`castex.textures.maps_from_images`). Several materials:
    each one's maps at the largest set's size, side by side (:mod:`castex.materials`; render
    with :func:`castex.materials.strip_mesh`)."""
    if mesh.num_materials > 1:
        sets = mesh.texture_sets()
        side = max([max(im.shape[:2]) for images in sets for im in images.values()] or [8])
        return join_material_maps([_maps_from_images(images, side) for images in sets])
    return _maps_from_images(mesh.textures)


def _maps_from_images(tex: dict, size: int | None = None) -> PBRMaps:
    if not any(tex.get(k) is not None for k in ("base_color", "metallic_roughness", "normal")):
        return PBRMaps.constant(size or 8, kd=DEFAULT_KD, roughness=DEFAULT_ROUGHNESS, metallic=DEFAULT_METALLIC)
    return maps_from_images(tex.get("base_color"), tex.get("metallic_roughness"), tex.get("normal"), size=size,
                            kd=DEFAULT_KD, roughness=DEFAULT_ROUGHNESS, metallic=DEFAULT_METALLIC)[0]


def maps_from_path(path: Path) -> PBRMaps:
    """A ``maps.pt`` (:meth:`PBRMaps.save`) or a folder of ``albedo/roughness/metallic/normal`` images
    (or castex's own ``T_<id>_BaseColor/_Roughness/_Metallic/_Normal/_ORM`` files: a run's ``textures/``)."""
    path = Path(path)
    if path.is_file() and path.suffix == ".pt":
        try:
            return PBRMaps.load(path)
        except Exception as exc:
            raise InputError(f"not a castex maps file ({exc})", path=path) from exc
    if not path.is_dir():
        raise InputError("textures must be a maps.pt file or a folder of map images", path=path,
                         hint="e.g. RUN/textures/ (T_<id>_BaseColor.png, ...) or a folder with albedo.png, "
                              "roughness.png, metallic.png, normal.png")

    files = sorted(p for p in path.iterdir() if p.is_file()
                   and p.suffix.lower() in (".png", ".exr", ".jpg", ".jpeg", ".tif", ".tiff"))

    def find(*stems: str) -> Path | None:
        """``<stem>.<ext>``, or castex's named files ``T_<id>_<Stem>.<ext>`` (castex/names.py); PNG before EXR."""
        for stem in stems:
            hits = [p for p in files if p.stem.lower() == stem or p.stem.lower().endswith("_" + stem)]
            if len({p.stem for p in hits}) > 1:
                raise InputError(f"the textures folder holds several {stem} maps ({', '.join(p.name for p in hits)})",
                                 path=path, hint="one texture set per folder, or pass the run's maps.pt")
            if hits:
                return min(hits, key=lambda p: p.suffix.lower() != ".png")
        return None

    albedo = find("albedo", "basecolor", "base_color", "basemap", "diffuse", "kd")
    if albedo is None:
        raise InputError("no albedo map found in the textures folder", path=path,
                         hint="expected albedo.png or T_<id>_BaseColor.png (or base_color/diffuse/kd .png/.exr)")
    rough_p, metal_p, normal_p = find("roughness"), find("metallic"), find("normal")
    orm_p = find("orm") if rough_p is None or metal_p is None else None  # the unreal profile packs them
    read = lambda p: read_image(p) if p is not None else None  # noqa: E731
    orm = read(orm_p)
    # an EXR (float) albedo is linear, as castex writes it; PNG/JPEG/TIFF albedo is sRGB
    return maps_from_images(read_image(albedo), orm if rough_p is None and metal_p is None else None, read(normal_p),
                            kd=DEFAULT_KD, roughness=DEFAULT_ROUGHNESS, metallic=DEFAULT_METALLIC,
                            roughness_image=read(rough_p) if rough_p is not None else (None if orm is None else orm[..., 1:2]),
                            metallic_image=read(metal_p) if metal_p is not None else (None if orm is None else orm[..., 2:3]))[0]


def write_png(path: Path, rgb_linear: torch.Tensor) -> Path:
    """``[H, W, 3]`` linear → sRGB PNG (same encoding as the guidance input), atomically."""
    return write_image(Path(path), to_uint8(rgb_linear).cpu().numpy(), color=True)
