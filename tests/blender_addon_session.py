"""One headless bpy session for tests/test_blender_addon.py (run by Blender's own Python, not pytest).

``python blender_addon_session.py JOB.json``: installs and enables castex's extension from the
built zip, then runs the job's ``actions`` in order and writes what it saw to ``job["report"]``
(JSON). Scenes are built here; every state the tests compare is read back from Blender
(world matrices, vertex counts, UV coordinates, materials, image colour spaces).
No castex import: castex runs only as the ``castex`` executable the job names.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time
import traceback
from pathlib import Path

import bpy  # first: it puts Blender's own modules (addon_utils) on sys.path

import addon_utils  # noqa: E402

ADDON = "bl_ext.user_default.castex_blender"


def install(zip_path: str) -> dict:
    out = {}
    res = bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True)
    out["install"] = sorted(res)
    out["enabled_after_install"] = ADDON in bpy.context.preferences.addons
    out["registered"] = _registered()
    addon_utils.disable(ADDON, default_set=True)
    out["after_disable"] = _registered()
    addon_utils.enable(ADDON, default_set=True)
    out["after_enable"] = _registered()
    return out


def _registered() -> dict:
    return {"operator": hasattr(bpy.types, "CASTEX_OT_texture_selected") and "texture_selected" in dir(bpy.ops.castex),
            "panel": hasattr(bpy.types, "CASTEX_PT_panel"), "scene_props": hasattr(bpy.types.Scene, "castex"),
            "enabled": ADDON in bpy.context.preferences.addons}


def _material(name: str, rgb: tuple[float, float, float]) -> bpy.types.Material:
    mat = bpy.data.materials.new(name)
    mat.node_tree.nodes["Principled BSDF"].inputs["Base Color"].default_value = (*rgb, 1.0)
    return mat


def build_scene(kind: str) -> list[str]:
    """A fresh scene; → the names of the objects to select. ``cube``: the default cube, moved, rotated
    and scaled, with a Bevel modifier; ``two_material``: a cube whose faces use two materials. Both
    scenes hold an unselected bystander sphere with its own material."""
    # an empty scene (read_factory_settings would also reset the preferences and disable the add-on)
    for collection in (bpy.data.objects, bpy.data.meshes, bpy.data.materials, bpy.data.images, bpy.data.cameras,
                       bpy.data.lights, bpy.data.worlds):
        for block in list(collection):
            collection.remove(block)
    bpy.ops.mesh.primitive_uv_sphere_add(segments=12, ring_count=6, location=(4, 0, 0))
    bystander = bpy.context.active_object
    bystander.name = "Bystander"
    bystander.data.materials.append(_material("BystanderMat", (0.2, 0.8, 0.2)))
    bpy.ops.mesh.primitive_cube_add(size=2)
    obj = bpy.context.active_object
    obj.name = "Target"
    obj.location, obj.rotation_euler, obj.scale = (0.5, -1.0, 0.25), (0.3, 0.2, 0.9), (1.0, 1.5, 0.75)
    if kind == "cube":
        obj.data.materials.append(_material("Material", (0.8, 0.8, 0.8)))
        mod = obj.modifiers.new("Bevel", "BEVEL")
        mod.width = 0.1
    else:
        obj.data.materials.append(_material("Red", (0.8, 0.1, 0.1)))
        obj.data.materials.append(_material("Blue", (0.1, 0.1, 0.8)))
        for poly in obj.data.polygons:
            poly.material_index = 0 if poly.index < 3 else 1
    for o in bpy.context.view_layer.objects:
        o.select_set(o is obj)
    bpy.context.view_layer.objects.active = obj
    bpy.context.view_layer.update()  # matrix_world follows location/rotation/scale only after an update
    return [obj.name]


def snapshot() -> dict:
    """Everything the tests compare, per object (sorted by name)."""
    out = {}
    for obj in sorted((o for o in bpy.data.objects if o.type == "MESH"), key=lambda o: o.name):
        mesh = obj.data
        uv = [tuple(round(c, 6) for c in d.uv) for layer in mesh.uv_layers for d in layer.data]
        slots = []
        for slot in obj.material_slots:
            mat = slot.material
            info = {"name": mat.name if mat else None, "link": slot.link}
            if mat is not None and mat.node_tree is not None:
                nodes = mat.node_tree.nodes
                info["images"] = sorted((n.name, n.image.colorspace_settings.name, n.image.size[0], n.image.packed_file is not None)
                                        for n in nodes if n.type == "TEX_IMAGE" and n.image)
                info["principled"] = sum(n.type == "BSDF_PRINCIPLED" for n in nodes)
                info["normal_map"] = sum(n.type == "NORMAL_MAP" for n in nodes)
                backup = mat.get("castex_backup")
                info["backup"] = backup
                if backup:
                    b = bpy.data.materials.get(backup)
                    info["backup_exists"] = b is not None and b.use_fake_user
                # the base colour a renderer would see: the texture's mean (sRGB-decoded by Blender)
                tex = nodes.get("castex albedo")
                if tex is not None and tex.image:
                    px = list(tex.image.pixels)
                    info["albedo_mean"] = [sum(px[c::4]) / (len(px) // 4) for c in range(3)]
            slots.append(info)
        out[obj.name] = {
            "matrix_world": [round(v, 6) for row in obj.matrix_world for v in row],
            "vertices": len(mesh.vertices), "polygons": len(mesh.polygons),
            "uv_sha": hashlib.sha256(json.dumps(uv).encode()).hexdigest(), "uv_layers": [u.name for u in mesh.uv_layers],
            "material_indices": [p.material_index for p in mesh.polygons],
            "modifiers": [(m.name, m.type) for m in obj.modifiers], "slots": slots,
        }
    out["_materials"] = sorted(m.name for m in bpy.data.materials)
    return out


def run(action: dict) -> dict:
    from importlib import import_module

    addon = import_module(ADDON)
    prefs = bpy.context.preferences.addons[ADDON].preferences
    prefs.castex_path = action.get("castex", "")
    prefs.cache_dir = action["cache"]
    prefs.run_via = action.get("run_via", "EXECUTABLE")
    if "prefect_api_url" in action:
        prefs.prefect_api_url = action["prefect_api_url"]
    if action["scene"] == "keep":  # press again on the scene as the last action left it
        selected = [o.name for o in bpy.context.selected_objects]
    elif action["scene"] == "restore":  # put every backup material back in its slot (the undo a user would do)
        selected = [o.name for o in bpy.context.selected_objects]
        for name in selected:
            for slot in bpy.data.objects[name].material_slots:
                if slot.material is not None and slot.material.get("castex_backup"):
                    slot.material = bpy.data.materials[slot.material["castex_backup"]]
    else:
        selected = build_scene(action["scene"])
    s = bpy.context.scene.castex
    out = {"preset_items": [i[0] for i in addon._preset_items(s, bpy.context)],
           "profile_items": [i[0] for i in addon._profile_items(s, bpy.context)]}
    s.prompt = action["prompt"]
    if out["preset_items"] and out["preset_items"][0]:
        s.preset = action.get("preset", "smoke")
        s.export_profile = action.get("export_profile", "gltf")
    s.seed = action.get("seed", 0)
    s.texture_size = action.get("texture_size", 0)
    s.overrides = " ".join(action.get("overrides", []))
    out["selected"] = selected
    out["before"] = snapshot()
    t0 = time.monotonic()
    try:
        out["result"] = sorted(bpy.ops.castex.texture_selected(synchronous=True,
                                                               test_cancel_at_step=action.get("cancel_at", 0)))
    except RuntimeError as exc:  # how an ERROR report reaches a script calling the operator
        out["result"] = ["RuntimeError"]
        out["report"] = str(exc)
    out["seconds"] = time.monotonic() - t0
    out["last"] = {k: v for k, v in addon.LAST.items()}
    out["after"] = snapshot()
    if action.get("render"):
        out["render"] = render(action["render"], selected[0])
    return out


def render(path: str, target: str) -> str:
    """A small Cycles render of the textured object (README's screenshot)."""
    scene = bpy.context.scene
    obj = bpy.data.objects[target]
    bpy.ops.object.camera_add(location=(5.5, -5.5, 4.0))
    cam = bpy.context.active_object
    direction = obj.location - cam.location
    cam.rotation_euler = direction.to_track_quat("-Z", "Y").to_euler()
    scene.camera = cam
    bpy.ops.object.light_add(type="SUN", location=(3, -2, 6))
    bpy.context.active_object.data.energy = 3.0
    world = bpy.data.worlds.new("castex-test")
    world.use_nodes = True
    world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.6
    scene.world = world
    scene.render.engine = "CYCLES"
    scene.cycles.samples = 8
    scene.cycles.device = "CPU"
    scene.render.resolution_x, scene.render.resolution_y = 480, 360
    scene.render.filepath = path
    bpy.ops.render.render(write_still=True)
    for o in bpy.context.view_layer.objects:  # camera_add/light_add selected themselves: back to the target
        o.select_set(o is obj)
    bpy.context.view_layer.objects.active = obj
    return path


def main() -> None:
    job = json.loads(Path(sys.argv[-1]).read_text())
    report: dict = {"blender": bpy.app.version_string}
    try:
        report["install"] = install(job["zip"])
        report["actions"] = []
        for action in job["actions"]:
            report["actions"].append(run(action))
            Path(job["report"]).write_text(json.dumps(report, indent=1))
    except Exception:
        report["crash"] = traceback.format_exc()
    Path(job["report"]).write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
