"""Apply a finished castex run to the objects it was made from, in place (bpy only, no castex import).

What changes: each material slot of the textured objects gets a new material — a
Principled BSDF fed by four image textures (base colour sRGB; roughness, metallic
and the OpenGL tangent-space normal map Non-Color, through a Normal Map node) on
the object's own UV map. What does not: the object's transform, modifiers, mesh
(vertices, UVs) and every other object. The previous material stays as a
datablock with a fake user (named in the new material's ``castex_backup``), so
nothing is lost and the old look is one click away.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy

NEEDED = ("albedo", "roughness", "metallic", "normal")
COLOUR_SPACE = {"albedo": "sRGB", "roughness": "Non-Color", "metallic": "Non-Color", "normal": "Non-Color"}


class ApplyError(Exception):
    pass


def run_materials(run_dir: Path) -> list[dict]:
    """export.json's texture sets: ``[{"slot": source material name, "name": castex's name, "maps": {key: path}}]``
    with absolute paths (the run folder's files only)."""
    doc = json.loads((run_dir / "export.json").read_text(encoding="utf-8"))
    out = []
    for entry in doc.get("materials") or []:
        maps = {}
        for key, rel in entry.get("maps", {}).items():
            path = (run_dir / rel).resolve()
            if run_dir.resolve() not in path.parents or not path.is_file():
                raise ApplyError(f"error: {run_dir / 'export.json'}: map {rel!r} is not a file in the run folder; "
                                 "rerun castex")
            maps[key] = path
        out.append({"slot": entry.get("slot"), "name": entry.get("name") or "castex", "maps": maps})
    if not out:
        raise ApplyError(f"error: {run_dir / 'export.json'}: no texture sets listed; rerun castex")
    return out


def missing_maps(sets: list[dict]) -> list[str]:
    return sorted({k for s in sets for k in NEEDED if k not in s["maps"]})


def _image(path: Path, colour_space: str, pack: bool) -> bpy.types.Image:
    image = bpy.data.images.load(str(path), check_existing=False)
    image.colorspace_settings.name = colour_space
    image.name = path.stem
    if pack:
        image.pack()  # the .blend keeps the maps even when the job cache is cleared
    return image


def build_material(tex: dict, uv_map: str | None, pack: bool, backup: str | None, run_dir: Path,
                   prompt: str) -> bpy.types.Material:
    """A Principled BSDF material from one texture set (``tex["maps"]``: albedo/roughness/metallic/normal)."""
    mat = bpy.data.materials.new(tex["name"])
    mat.use_nodes = True
    nodes, links = mat.node_tree.nodes, mat.node_tree.links
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    out.location = (400, 0)
    bsdf = nodes.new("ShaderNodeBsdfPrincipled")
    bsdf.location = (100, 0)
    links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    uv = None
    if uv_map:
        uv = nodes.new("ShaderNodeUVMap")
        uv.uv_map = uv_map
        uv.location = (-900, 0)
    for i, key in enumerate(NEEDED):
        node = nodes.new("ShaderNodeTexImage")
        node.name = node.label = f"castex {key}"
        node.image = _image(tex["maps"][key], COLOUR_SPACE[key], pack)
        node.location = (-600, 300 - 300 * i)
        if uv is not None:
            links.new(uv.outputs["UV"], node.inputs["Vector"])
        if key == "albedo":
            links.new(node.outputs["Color"], bsdf.inputs["Base Color"])
        elif key == "roughness":
            links.new(node.outputs["Color"], bsdf.inputs["Roughness"])
        elif key == "metallic":
            links.new(node.outputs["Color"], bsdf.inputs["Metallic"])
        else:
            normal = nodes.new("ShaderNodeNormalMap")  # castex's maps are OpenGL tangent space, like Blender's
            normal.space = "TANGENT"
            if uv_map:
                normal.uv_map = uv_map
            normal.location = (-250, -600)
            links.new(node.outputs["Color"], normal.inputs["Color"])
            links.new(normal.outputs["Normal"], bsdf.inputs["Normal"])
    mat["castex_backup"] = backup or ""
    mat["castex_run"] = str(run_dir)
    mat["castex_prompt"] = prompt
    return mat


def _uv_name(obj: bpy.types.Object) -> str | None:
    layers = obj.data.uv_layers
    active = next((uv for uv in layers if uv.active_render), None) or layers.active
    return active.name if active else None


def apply_run(objects: list[bpy.types.Object], run_dir: Path, prompt: str, pack: bool = True) -> list[str]:
    """Give every slot of ``objects`` its new castex material (module docstring); → the new materials' names.

    Texture sets are matched to slots by the source material's name (export.json's ``slot``: the
    name Blender's glTF exporter wrote); a lone set serves an object without materials.
    """
    sets = run_materials(run_dir)
    missing = missing_maps(sets)
    if missing:
        raise ApplyError(f"error: {run_dir}: the run has no {', '.join(missing)} map files; "
                         "use the gltf or blender export profile")
    by_slot = {s["slot"]: s for s in sets}
    plan = []  # (object, slot index or None to append, texture set, old material) — checked before any change
    for obj in objects:
        slots = list(obj.material_slots)
        if not slots or all(s.material is None for s in slots):
            if len(sets) != 1:
                raise ApplyError(f"error: {obj.name}: has no material but castex made {len(sets)} texture sets")
            plan += [(obj, i, sets[0], None) for i in range(len(slots))] or [(obj, None, sets[0], None)]
            continue
        for i, slot in enumerate(slots):
            if slot.material is None:
                continue
            tex = by_slot.get(slot.material.name) or (sets[0] if len(sets) == 1 else None)
            if tex is None:
                raise ApplyError(f"error: {obj.name}: no castex texture set for material {slot.material.name!r} "
                                 f"(the run has {', '.join(sorted(map(str, by_slot)))}); rerun castex")
            plan.append((obj, i, tex, slot.material))
    made: dict[tuple[str, str | None, str | None], bpy.types.Material] = {}
    for obj, index, tex, old in plan:
        uv_map = _uv_name(obj)
        key = (tex["name"], old.name if old else None, uv_map)
        if key not in made:
            made[key] = build_material(tex, uv_map, pack, old.name if old else None, run_dir, prompt)
        new = made[key]
        if old is not None:
            old.use_fake_user = True  # the backup: kept in the .blend though no slot uses it any more
        if index is None:
            obj.data.materials.append(new)
            continue
        slot = obj.material_slots[index]
        if slot.link == "DATA" and obj.data.users > 1:
            slot.link = "OBJECT"  # the mesh is shared with other objects: change this object only
        slot.material = new
    return [m.name for m in made.values()]
