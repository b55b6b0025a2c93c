"""Refine's first stage for a textured asset: the mesh's own material maps → stage II's maps.

The asset's base colour (sRGB), metallic-roughness (glTF: G roughness, B metallic;
MTL ``map_Pr`` / ``map_Pm``) and tangent-space normal map (OpenGL, +Y up) travel in
the UV mesh (:attr:`castex.mesh.MeshData.textures`, decoded by
:func:`castex.images.read_image` at the file's precision). They become stage II's
initial maps *and* its frozen-condition maps; ``stage_2.train_maps`` chooses which
are optimized, the others stay exactly as imported: maps taken at their own size
from 8/16-bit files carry the file pixels (:attr:`castex.textures.PBRMaps.encoded`)
so the export writes them back bit-identical. A map the asset lacks takes its
DESIGN §4 initial value (``texture.init_*``; a warning says which). Size: the base
colour's (maps of another size are resized to it) unless ``texture.resize_inputs``
(then ``texture.size``).

Needs the input UVs (``unwrap.mode=keep``). Several material slots: one texture set
per slot, each from that material's own images, side by side in one strip
(:mod:`castex.materials`) at one size — the largest set's unless
``texture.resize_inputs`` — so sets of another size are resized (and lose their
exact file pixels); a slot with no images at all starts from the initial values.
``--merge-materials`` is refused: several materials' own textures do not fit one
atlas.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch

from ..config import CastexConfig
from ..errors import InputError
from ..io import write_json_atomic
from ..materials import apply_factors, join_material_maps
from ..mesh import MeshData
from ..mesh.attributes import bake_vertex_colors
from ..textures import MAP_NAMES, PBRMaps, maps_from_images

log = logging.getLogger(__name__)

USER_MAP_NAMES = {"albedo": "kd", "roughness": "roughness", "metallic": "metallic", "normal": "normal"}


def check_asset(mesh: MeshData, source: str | Path, merge_materials: bool = False) -> None:
    """Refuse what refine-from-an-asset cannot use: no UVs, no textures, merged materials."""
    if mesh.uvs is None:
        raise InputError("has no UVs, so its textures cannot be laid onto it", path=source,
                         hint="refine needs the asset with the UVs its textures were made for (and unwrap.mode=keep)")
    names = mesh.meta.get("material_names") or []
    if merge_materials and len(names) > 1:
        raise InputError(f"has {len(names)} materials ({', '.join(map(str, names))}), each with its own textures and "
                         "UVs: --merge-materials cannot lay them onto one atlas", path=source,
                         hint="drop --merge-materials (refine keeps one texture set per material)")
    params = mesh.meta.get("material_params") or []
    if not any(mesh.texture_sets()) and not any(p.get("declared") for p in params):
        raise InputError("has no textures (no base colour, metallic-roughness or normal map was loaded)", path=source,
                         hint="pass --diffuse IMAGE for a bare diffuse map, or `castex texture` to texture it from scratch")


def _own_size(images: dict) -> tuple[int, int]:
    """The size :func:`maps_from_images` would keep: the base colour's, else the largest image's."""
    if images.get("base_color") is not None:
        return tuple(images["base_color"].shape[:2])
    return max((tuple(im.shape[:2]) for k, im in images.items() if k in _MAP_IMAGES), key=lambda hw: hw[0] * hw[1])


_MAP_IMAGES = ("base_color", "metallic_roughness", "normal")  # emissive / occlusion images travel untouched


def asset_maps(mesh: MeshData, cfg: CastexConfig, source: str | Path) -> tuple[PBRMaps, list[str]]:
    """The asset's maps (see module docstring; a strip for several materials) and the names of the maps it lacks
    (``"kd"``; with several materials ``"kd (material <name>)"``)."""
    check_asset(mesh, source, cfg.unwrap.merge_materials)
    t = cfg.texture
    sets = mesh.texture_sets()
    size = t.size if t.resize_inputs else None
    sets = [{k: v for k, v in images.items() if k in _MAP_IMAGES} for images in sets]
    if size is None and len(sets) > 1 and any(sets):
        size = max((_own_size(images) for images in sets if images), key=lambda hw: hw[0] * hw[1])
    if size is None and not any(sets):  # factors only: the maps start at texture.size
        size = t.size
    built: list[PBRMaps] = []
    missing: list[str] = []
    names = mesh.meta.get("material_names") or [str(m) for m in range(len(sets))]
    params = mesh.meta.get("material_params") or [None] * len(sets)
    for m, images in enumerate(sets):
        if images:
            maps, lacks = maps_from_images(images.get("base_color"), images.get("metallic_roughness"),
                                           images.get("normal"), kd=t.init_kd, roughness=t.init_roughness,
                                           metallic=t.init_metallic, size=size)
        else:
            maps, lacks = PBRMaps.constant(size, kd=t.init_kd, roughness=t.init_roughness,
                                           metallic=t.init_metallic), list(MAP_NAMES)
        # the material's factors: × its textures, or alone where it has none (castex.materials.apply_factors)
        maps, constants = apply_factors(maps, images, params[m] if m < len(params) else None)
        maps = _times_vertex_colors(maps, mesh, m if len(sets) > 1 else None)
        declared = m < len(params) and bool((params[m] or {}).get("declared")) and \
            str(mesh.meta.get("format")) in ("glb", "gltf")
        # a glTF material without a normal map means a flat normal: nothing is missing
        lacks = [n for n in lacks if n not in constants and not (declared and n == "normal")]
        built.append(maps)
        missing += lacks if len(sets) == 1 else [f"{n} (material {names[m]})" for n in lacks]
    if len(built) == 1:
        return built[0], missing
    return join_material_maps(built), missing


def _times_vertex_colors(maps: PBRMaps, mesh: MeshData, slot: int | None) -> PBRMaps:
    """kd × the mesh's COLOR_0 (glTF multiplies base colour by it) laid into texture space on the trained UVs
    (:func:`castex.mesh.attributes.bake_vertex_colors`), for material ``slot`` (None: the whole mesh). So the
    initial albedo of a material with vertex colours and no base colour texture *is* its vertex colours (× the
    factor), and training starts from what a viewer shows. :attr:`PBRMaps.encoded` keeps the import without the
    colours: an untrained albedo is still recognized and goes out as it came (factor/texture + COLOR_0); a trained
    one absorbs the colours (the export writes COLOR_0's RGB as 1 there, see :func:`castex.export.glb.build_glb`)."""
    if mesh.colors is None or mesh.uvs is None:
        return maps
    faces = mesh.faces if slot is None else mesh.faces[mesh.face_materials == slot]
    if not len(faces):
        return maps
    h, w = maps.size
    baked = bake_vertex_colors(mesh.uvs, faces, mesh.colors[:, :3], h)
    if w != h:
        baked = baked[:, np.minimum((np.arange(w) * h) // w, h - 1)]
    out = maps.clone()
    out.kd.mul_(torch.from_numpy(baked).to(out.kd.dtype))
    return PBRMaps(**out.tensors(), encoded=dict(maps.encoded))


def _write(maps: PBRMaps, missing: list[str], mesh: MeshData, stage_dir: Path, report: Path, extra: dict) -> dict:
    defaults = {"kd": "texture.init_kd", "roughness": "texture.init_roughness", "metallic": "texture.init_metallic",
                "normal": "flat"}
    warnings = []
    if missing:
        kinds = sorted({m.split(" ")[0] for m in missing}, key=MAP_NAMES.index)
        warnings.append(f"the asset has no {', '.join(missing)} map(s): they start from the DESIGN §4 initial values "
                        f"({', '.join(f'{k}: {defaults[k]}' for k in kinds)})")
    for w in warnings:
        log.warning("%s: %s", mesh.meta.get("source"), w)
    # what the file's materials hold besides images, and what castex cannot represent (one load warning)
    ignored = [w for w in mesh.meta.get("warnings", []) if w.startswith("material features castex cannot represent")]
    maps_path = maps.save(stage_dir / "maps.pt")
    h, w = maps.size
    write_json_atomic(report, {**extra, "source": mesh.meta.get("source"), "texture_size": [w, h],
                               "source_sizes": mesh.meta.get("texture_sizes", {}),
                               "imported": [n for n in MAP_NAMES if not any(m.split(" ")[0] == n for m in missing)], "defaulted": missing,
                               "exact_file_pixels": sorted(maps.encoded), "warnings": warnings + ignored,
                               "material_params": mesh.meta.get("material_params", []), "maps": str(maps_path)})
    return {"maps": str(maps_path), "report": str(report)}


def run(uv_mesh: Path, cfg: CastexConfig, out_dir: Path) -> dict[str, str]:
    stage_dir = Path(out_dir) / "import_asset"
    report = stage_dir / "import_asset.json"
    report.unlink(missing_ok=True)
    mesh = MeshData.load(uv_mesh)
    maps, missing = asset_maps(mesh, cfg, mesh.meta.get("source") or uv_mesh)
    return _write(maps, missing, mesh, stage_dir, report, {"stage": "import_asset"})


def node(inputs: dict[str, Path], cfg: CastexConfig, out_dir: Path, params: dict) -> dict[str, str]:
    """DAG entry point (castex.stages.dag)."""
    return run(inputs["uv_mesh"], cfg, out_dir)


def material_node(inputs: dict[str, Path], cfg: CastexConfig, out_dir: Path, params: dict) -> dict[str, str]:
    """``stage_1.impl=material``: the mesh's own maps as the stage-I maps (no optimization).

    The same import as the ``import_asset`` stage, for re-exporting an artist's
    material through the pipeline (or refining it with stage II). Needs the
    input UVs (``unwrap.mode=keep``).
    """
    mesh = MeshData.load(inputs["uv_mesh"])
    if mesh.uvs is not None and not any(mesh.texture_sets()):
        raise InputError("the mesh has no textures (or unwrap replaced its UVs)", path=inputs["uv_mesh"],
                         hint="stage_1.impl=material needs a textured mesh and unwrap.mode=keep")
    maps, missing = asset_maps(mesh, cfg, mesh.meta.get("source") or inputs["uv_mesh"])
    stage_dir = Path(out_dir) / "stage_1"
    return _write(maps, missing, mesh, stage_dir, stage_dir / "stage_1.json", {"stage": "stage_1", "impl": "material"})
