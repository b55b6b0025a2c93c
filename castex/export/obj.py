"""Wavefront OBJ + MTL with the PBR extension keys, for tools that want OBJ.

Written by hand: trimesh's OBJ exporter writes only ``map_Kd`` and would merge or
reorder vertices; we need the exact vertex order and the PBR keys.

Per-vertex attributes (a UV seam is two vertices), so every face corner is
``f i/i/i`` — position, UV and normal share one index and the OBJ has exactly the
mesh's vertices in its order (what :mod:`castex.mesh.load` reads back). Positions
and normals are in the artist's frame (see :func:`castex.export.glb.export_geometry`).

One ``o <node name>``; with several material slots the faces are grouped by slot
(slot 0 first, each group in the mesh's face order, as the GLB's primitives), one
``usemtl`` per group: readers that number slots by first use (Blender) then get the
slots in castex's order. The MTL has one ``newmtl`` per slot.

MTL keys (the de-facto "PBR extension" of the MTL format, read by Blender,
trimesh and others): ``map_Kd`` base colour (sRGB), ``map_Pr`` roughness,
``map_Pm`` metallic, ``norm`` tangent-space normal map (also written as
``map_Bump -bm 1``, the key older readers know) — each where the export profile
writes that file (profiles that pack roughness/metallic give the MTL base colour and
normal only; :attr:`castex.export.profiles.ExportProfile.mtl`). Texture paths are
relative to the MTL file. MTL has no colour-space key: Blender's OBJ importer
(checked with 5.0) loads every texture as sRGB, including the data maps; see
docs/export.md.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from .. import __version__
from ..io import write_text_atomic
from .glb import input_material
from ..materials import export_sources
from .nodes import obj_objects


def obj_text(geometry: dict[str, np.ndarray], mtl_name: str, materials: list[str], *, object_name: str,
             face_materials: np.ndarray | None = None, objects: list[tuple[str, np.ndarray]] | None = None) -> str:
    """OBJ file text for ``geometry`` (positions/normals/uvs ``[V, *]``, faces ``[F, 3]``).

    ``materials``: the material name of each slot; ``face_materials`` ``[F]`` each face's slot (None: slot 0).
    ``objects``: the input's objects, ``(name, face indices)`` each (:func:`castex.export.nodes.obj_objects`),
    written as one ``o`` each after the shared ``v``/``vt``/``vn`` lines; None: one ``o object_name``.
    """
    out = io.StringIO()
    out.write(f"# castex {__version__}\n")
    out.write(f"mtllib {mtl_name}\n")
    if objects is not None:
        _objects_text(out, geometry, materials, face_materials, objects)
        return out.getvalue()
    out.write(f"o {object_name}\n")
    # %.9g keeps float64 positions to ~1e-9 relative, far under the 1e-5 the tests hold
    np.savetxt(out, geometry["positions"], fmt="v %.9g %.9g %.9g")
    np.savetxt(out, geometry["uvs"], fmt="vt %.9g %.9g")
    np.savetxt(out, geometry["normals"], fmt="vn %.7g %.7g %.7g")
    f = geometry["faces"].astype(np.int64) + 1
    corners = np.repeat(f, 3, axis=1)  # i/i/i per corner
    slots = np.zeros(len(f), dtype=np.int64) if face_materials is None else np.asarray(face_materials, dtype=np.int64)
    for m, name in enumerate(materials):
        group = corners[slots == m]
        if len(group):  # a slot without faces gets no usemtl (its newmtl stays in the MTL)
            out.write(f"usemtl {name}\n")
            np.savetxt(out, group, fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    return out.getvalue()


def _objects_text(out: io.StringIO, geometry: dict[str, np.ndarray], materials: list[str],
                  face_materials: np.ndarray | None, objects: list[tuple[str, np.ndarray]]) -> None:
    """The vertex lines once, then per object ``o name`` and its faces by material (global 1-based indices)."""
    np.savetxt(out, geometry["positions"], fmt="v %.9g %.9g %.9g")
    np.savetxt(out, geometry["uvs"], fmt="vt %.9g %.9g")
    np.savetxt(out, geometry["normals"], fmt="vn %.7g %.7g %.7g")
    corners = np.repeat(geometry["faces"].astype(np.int64) + 1, 3, axis=1)  # i/i/i per corner
    f = len(corners)
    slots = np.zeros(f, dtype=np.int64) if face_materials is None else np.asarray(face_materials, dtype=np.int64)
    for name, sel in objects:
        out.write(f"o {name}\n")
        for m, material in enumerate(materials):
            group = corners[sel[slots[sel] == m]]
            if len(group):
                out.write(f"usemtl {material}\n")
                np.savetxt(out, group, fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")


def mtl_text(materials: list[tuple]) -> str:
    """MTL text; ``materials``: ``(name, {MTL key: texture path relative to the MTL})`` per slot, optionally with
    a third item ``{"Kd": [3], "Ks": [3], "Pr": x, "Pm": x, "d": x}``: the input material's constants (default
    ``Kd 1 1 1``, ``Ks 0 0 0``, ``Pr 1``, ``Pm 1``, ``d 1``: the maps alone)."""
    lines = [f"# castex {__version__}: PBR materials (map_Pr roughness, map_Pm metallic, norm normal)"]
    for name, keys, *rest in materials:
        c = {"Kd": [1.0, 1.0, 1.0], "Ks": [0.0, 0.0, 0.0], "d": 1.0, "Pr": 1.0, "Pm": 1.0, **(rest[0] if rest else {})}
        lines += [f"newmtl {name}", "Ka 0 0 0", "Kd {:.6g} {:.6g} {:.6g}".format(*c["Kd"]),
                  "Ks {:.6g} {:.6g} {:.6g}".format(*c["Ks"]), f"d {c['d']:.6g}", "illum 2", f"Pr {c['Pr']:.6g}",
                  f"Pm {c['Pm']:.6g}"]
        for key, path in keys.items():
            lines.append(f"{key} {path}")
            if key == "norm":
                lines.append(f"map_Bump -bm 1 {path}")
        lines.append("")
    return "\n".join(lines)


def write_obj(obj_path: str | Path, geometry: dict[str, np.ndarray], materials: list[tuple[str, dict[str, str]]],
              *, object_name: str, face_materials: np.ndarray | None = None,
              objects: list[tuple[str, np.ndarray]] | None = None) -> dict[str, Path]:
    """Write ``obj_path`` and the ``.mtl`` beside it atomically; return ``{"obj": ..., "mtl": ...}``."""
    obj_path = Path(obj_path)
    mtl_path = obj_path.with_suffix(".mtl")
    write_text_atomic(mtl_path, mtl_text(materials))
    write_text_atomic(obj_path, obj_text(geometry, mtl_path.name, [m[0] for m in materials],
                                         object_name=object_name, face_materials=face_materials,
                                         objects=objects))
    return {"obj": obj_path, "mtl": mtl_path}


def export_obj(ctx) -> dict[str, Path]:
    """Exporter ``obj``: ``asset.obj`` + ``asset.mtl`` referencing the profile's files in ``textures/`` (written if missing)."""
    files = ctx.map_files()
    materials = []
    # an untrained map the input gave as a constant (Kd, Pr, Pm or a glTF factor) stays a constant; the
    # others reference castex's files (which hold texture × factor), with the constant 1
    skip = {"map_Kd": "kd", "map_Pr": "roughness", "map_Pm": "metallic", "norm": "normal"}
    for slot, maps in enumerate(ctx.sets):
        params, images = input_material(ctx.mesh, slot)
        src = export_sources(maps, images, params)
        constants = {}
        if params is not None:
            bcf = params.get("base_color_factor") or [1.0, 1.0, 1.0, 1.0]
            constants = {"d": bcf[3], "Ks": params.get("specular", [0.0, 0.0, 0.0])}
            if src["kd"] == "factor":
                constants["Kd"] = bcf[:3]
            for name, key in (("roughness", "Pr"), ("metallic", "Pm")):
                if src[name] == "factor":
                    constants[key] = params[f"{name}_factor"]
        keys = {}
        for key, file_key in ctx.profile.mtl:
            if src.get(skip.get(key, ""), "map") in ("factor", "none"):
                continue
            exr = ctx.profile.mtl_data_exr and not ctx.profile.file(file_key).color
            path = files[ctx.names.key(file_key, slot) + ("_exr" if exr else "")]
            keys[key] = path.relative_to(ctx.out_dir).as_posix()
        materials.append((ctx.names.material(slot), keys, constants))
    objects = obj_objects(ctx.mesh, len(ctx.geometry["faces"]))  # the input's o/g objects
    ctx.written_names["objects"] = [ctx.names.node] if objects is None else [name for name, _ in objects]
    return write_obj(Path(ctx.out_dir) / "asset.obj", ctx.geometry, materials, object_name=ctx.names.node,
                     face_materials=ctx.mesh.face_materials, objects=objects)
