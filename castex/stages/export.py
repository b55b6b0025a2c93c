"""Export stage: UV mesh + PBR maps → asset.glb, asset.obj/.mtl, textures/, previews/.

Files in: ``mesh/uv.npz`` (:class:`~castex.mesh.MeshData` in the normalized frame,
with UVs, normals, tangents, ``to_original`` and, with several material slots,
``face_materials``) and a maps file (``stage_2/maps.pt``, ``stage_1/maps.pt`` or an
optimizer checkpoint; with ``M`` slots the strip ``[S, M·S, C]`` of
:mod:`castex.materials`). Files out, under ``out_dir``::

    asset.glb                         glTF 2.0 binary, one material per slot, textures embedded (8-bit)
    asset.obj, asset.mtl              OBJ + MTL with PBR keys, referencing textures/
    textures/T_<id>[_<slot>]_<Map>.png  the export profile's files per slot (+ .exr with cfg.exr)
    previews/contact_sheet.png, previews/turntable.gif
    export.json                       the stage report, written last

``<id>`` is the asset id (a DAG param: the batch manifest's id, else the mesh file's
stem), sanitized by :func:`castex.names.safe_identifier`; names come from
``cfg.names`` templates.

All or nothing: everything is written into a hidden staging folder inside
``out_dir`` and moved into place only when every file is done, ``asset.glb``
last and ``export.json`` after it — a failure at any point leaves no new
``asset.glb`` (and no staging folder) behind.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import __version__, plugins
from ..config import ExportConfig
from ..errors import InputError
from ..export.context import ExportContext
from ..export import gutter as gutter_mod
from ..export import maps as maps_mod
from ..export import previews
from ..export.profiles import get_profile
from ..materials import join_material_maps, split_material_maps, strip_mesh
from ..mesh import MeshData
from ..names import AssetNames
from ..textures import MAP_NAMES, PBRMaps
from . import finish_stage, start_stage

REPORT_NAME = "export.json"
FORMAT_ORDER = ("maps", "obj", "glb")
STAGING_PREFIX = ".export-staging-"
log = logging.getLogger(__name__)


def load_maps_file(path: str | Path) -> PBRMaps:
    """A :class:`PBRMaps` from ``maps.pt`` (``PBRMaps.save``) or an optimizer checkpoint
    (``checkpoints/step_*.safetensors`` or its ``.json`` record)."""
    path = Path(path)
    if not path.is_file():
        raise InputError("maps file not found", path=path, hint="pass stage_2/maps.pt, stage_1/maps.pt or a checkpoint step_*.safetensors")
    if path.suffix == ".json":  # a checkpoint's record names its tensors file
        path = path.with_suffix(".safetensors")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            data = load_file(str(path))
            data = {k.removeprefix("maps."): v for k, v in data.items()}
        else:
            data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch / safetensors raise many types for a bad file
        raise InputError(f"not a readable maps file ({type(exc).__name__}: {exc})", path=path) from exc
    if isinstance(data, dict) and isinstance(data.get("maps"), dict):
        data = data["maps"]
    if not isinstance(data, dict) or any(n not in data for n in MAP_NAMES):
        raise InputError(f"not a castex maps file: expected tensors {', '.join(MAP_NAMES)}", path=path,
                         hint="a maps.pt written by stage_1/stage_2 or a checkpoint step_*.safetensors")
    try:
        maps = PBRMaps(**{n: data[n].float() for n in MAP_NAMES},
                       encoded={k[len("encoded."):]: v for k, v in data.items() if k.startswith("encoded.")}
                       if all(data[n].dtype == torch.float32 for n in MAP_NAMES) else {})
    except (ValueError, AttributeError) as exc:
        raise InputError(f"maps have inconsistent shapes: {exc}", path=path) from exc
    bad = [n for n, t in maps.tensors().items() if not torch.isfinite(t).all()]
    if bad:
        raise InputError(f"the {', '.join(bad)} map(s) hold NaN or infinite values", path=path,
                         hint="the optimization diverged: export an earlier checkpoint (…/checkpoints/step_*.safetensors)")
    return maps


def _load_mesh(path: Path) -> MeshData:
    if not Path(path).is_file():
        raise InputError("UV mesh not found", path=path, hint="run the unwrap stage first (it writes mesh/uv.npz)")
    mesh = MeshData.load(path)
    if mesh.uvs is None:
        raise InputError("the mesh has no UVs", path=path, hint="export needs the unwrap stage's mesh/uv.npz")
    return mesh


def prepare_maps(maps: PBRMaps, mesh: MeshData, cfg: ExportConfig) -> tuple[PBRMaps, dict[str, Any]]:
    """Split the strip into its texture sets, resample each to ``cfg.size`` (if set) and gutter-pad each
    with its own slot's island mask; return the padded strip ``[S, M·S, C]`` and what was done."""
    count = mesh.num_materials
    h, w = maps.size
    if w != h * count:
        raise InputError(f"the maps are {h}x{w} texels but the mesh has {count} material slot(s): expected "
                         f"{count} square texture sets side by side ({h}x{h * count})",
                         hint="export the maps with the UV mesh they were trained on (RUN/mesh/uv.npz)")
    size = maps_mod.parse_size(cfg.size)
    slots = np.zeros(mesh.num_faces, dtype=np.int64) if mesh.face_materials is None else mesh.face_materials
    padded, fractions = [], []
    for m, tile in enumerate(split_material_maps(maps, count)):
        if size is not None:
            tile = maps_mod.resample_maps(tile, size)
        s = tile.size[0]
        gutter = cfg.gutter_texels if cfg.gutter_texels is not None else gutter_mod.default_gutter(s)
        mask = gutter_mod.island_mask(mesh.uvs, mesh.faces[slots == m], s)  # only this slot's islands
        padded.append(gutter_mod.pad_maps(tile, mask, gutter) if gutter > 0 else tile.clone())
        fractions.append(float(mask.mean()))
    info = {"size": padded[0].size[0], "gutter_texels": int(gutter), "island_fraction": float(np.mean(fractions))}
    if count > 1:
        info["island_fraction_per_material"] = fractions
    return join_material_maps(padded), info


def _publish(staging: Path, out_dir: Path, last: list[str]) -> None:
    """Move every file of ``staging`` to the same place under ``out_dir``; names in ``last`` go last, in order."""
    files = [p for p in sorted(staging.rglob("*")) if p.is_file()]
    rel = [p.relative_to(staging).as_posix() for p in files]
    order = [r for r in rel if r not in last] + [r for r in last if r in rel]
    for r in order:
        dst = out_dir / r
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging / r, dst)


def run(uv_mesh: Path, maps: Path, cfg: ExportConfig, out_dir: Path, *, metadata: dict,
        asset_id: str | None = None) -> dict:
    """Export ``maps`` on ``uv_mesh`` into ``out_dir``; return ``{name: path}`` of every file written.

    ``metadata`` (prompt, seed, ...) goes into the GLB's ``asset.extras`` with
    ``generator``, ``castex_version`` and ``asset_id`` added. ``asset_id`` names
    everything (:mod:`castex.names`); None: ``metadata["name"]``, else the stem
    of the mesh file the UV mesh was loaded from, else ``asset``. Names returned:
    ``glb``, ``obj``, ``mtl``, the profile's map keys (``albedo``, ``normal``, and
    ``orm``/``roughness``/``metallic``/``metallic_smoothness``/``mask`` as the profile
    writes them; ``<key>_<slot>`` with several material slots; ``*_exr``),
    ``contact_sheet``, ``turntable``, ``report`` (export.json).
    """
    uv_mesh, maps, out_dir = Path(uv_mesh), Path(maps), Path(out_dir)
    report_path = out_dir / REPORT_NAME
    started = start_stage(report_path)
    profile = get_profile(cfg.profile)  # an unknown profile fails before any work
    mesh = _load_mesh(uv_mesh)
    names = AssetNames.build(_asset_id(asset_id, metadata, mesh), _slot_names(mesh),
                             cfg.names.model_dump(), kept=_kept_names(mesh))
    for note in names.warnings:
        log.warning("%s", note)
    pbr = load_maps_file(maps)
    padded, info = prepare_maps(pbr, mesh, cfg)
    formats = set(cfg.formats)
    extras = {"generator": f"castex {__version__}", "castex_version": __version__, **(metadata or {}),
              "asset_id": names.asset_id}
    timings: dict[str, float] = {}

    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(f"{STAGING_PREFIX}*"):  # left by a killed export; never published
        shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=out_dir))
    keyed: dict[str, str] = {}
    try:
        ctx = ExportContext(mesh=mesh, maps=padded, cfg=cfg, out_dir=staging, names=names, profile=profile,
                            metadata=extras)
        # maps first: OBJ refers to the files and GLB embeds them when they are 8-bit
        for fmt in sorted(formats, key=lambda f: (FORMAT_ORDER.index(f) if f in FORMAT_ORDER else 99, f)):
            t = time.perf_counter()
            written = plugins.get("exporter", fmt)(ctx) or {}
            keyed.update({k: Path(p).relative_to(staging).as_posix() for k, p in written.items()})
            timings[fmt] = time.perf_counter() - t
        keyed.update({k: p.relative_to(staging).as_posix() for k, p in ctx.files_written.items()})
        if cfg.contact_sheet or cfg.turntable:
            t = time.perf_counter()
            # the renderer samples the strip: every face its own slot's set (castex.materials)
            written = previews.write_previews(strip_mesh(mesh), padded, cfg, staging / "previews")
            keyed.update({k: Path(p).relative_to(staging).as_posix() for k, p in written.items()})
            timings["previews"] = time.perf_counter() - t

        for note in ctx.warnings:
            log.warning("%s", note)
        rel = {p.relative_to(staging).as_posix() for p in staging.rglob("*") if p.is_file()}
        _publish(staging, out_dir, last=["asset.glb"])
    finally:
        shutil.rmtree(staging, ignore_errors=True)

    outputs = _output_names(out_dir, rel, keyed)
    timings["total"] = time.perf_counter() - started
    materials = [{"slot": slot, "name": names.material(i),
                  "maps": {f.key: keyed.get(names.key(f.key, i)) for f in profile.files}}
                 for i, slot in enumerate(names.slots)]
    finish_stage(report_path, "export", {"uv_mesh": uv_mesh, "maps": maps}, outputs, started,
                 {"metadata": extras, **info, "vertices": mesh.num_vertices, "faces": mesh.num_faces,
                  "asset_id": names.asset_id, "profile": profile.name, "normal_convention": profile.normal_convention,
                  "names": dict(ctx.written_names), "materials": materials,
                  "warnings": [*names.warnings, *ctx.warnings], "timings_s": timings}, config=cfg)
    return {**outputs, "report": report_path}


def _asset_id(asset_id: str | None, metadata: dict | None, mesh: MeshData) -> str:
    """The id names derive from: the DAG param, else ``metadata["name"]``, else the mesh file's stem."""
    if asset_id:
        return str(asset_id)
    if (metadata or {}).get("name"):
        return str(metadata["name"])
    source = mesh.meta.get("source")  # castex.mesh.load records the file the mesh came from
    return Path(str(source)).stem if source else "asset"


def _slot_names(mesh: MeshData) -> list[str | None]:
    """One raw name per material slot (``meta["material_names"]``; missing ones None)."""
    given = list(mesh.meta.get("material_names") or [])
    return [given[i] if i < len(given) else None for i in range(mesh.num_materials)]


def _kept_names(mesh: MeshData) -> list[str | None]:
    """Per slot, the material name the input file gave (one of ``meta["file_material_names"]``), else None."""
    from_file = set(mesh.meta.get("file_material_names") or [])
    return [n if n in from_file else None for n in _slot_names(mesh)]


def _output_names(out_dir: Path, rel: set[str], keyed: dict[str, str]) -> dict[str, Path]:
    """``{name: path}`` for the published files: the exporters' own keys, other files by their relative path."""
    out = {k: out_dir / r for k, r in keyed.items() if r in rel}
    named = set(keyed.values())
    out.update({r: out_dir / r for r in sorted(rel) if r not in named})
    return out


__all__ = ["run", "load_maps_file", "prepare_maps", "REPORT_NAME"]


def node(inputs: dict[str, Path], cfg, out_dir: Path, params: dict) -> dict[str, Path]:
    """DAG entry point (castex.stages.dag): the GLB's extras carry the prompt, seed and preset; ``asset_id`` names it."""
    metadata = {"prompt": params.get("prompt"), "seed": cfg.seed, "preset": cfg.preset}
    return run(inputs["uv_mesh"], inputs["maps"], cfg.export, out_dir, metadata=metadata,
               asset_id=params.get("asset_id"))
