"""Multi-material export and library-safe names (issue #16 parts 1 and 2).

The mesh: spot (its own UVs) split into 3 material slots by the x coordinate of each
face's centroid, vertices on a slot border duplicated per slot (UVs are per
vertex), and one texture set per slot side by side (castex.materials). Known
answers: the face → slot assignment we made, read back by the Khronos validator,
the GLB's own primitives, Blender's glTF and OBJ importers (bpy), and the texture
sets written here.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from castex.config import ExportConfig
from castex.errors import ConfigError
from castex.export import glb as glb_mod
from castex.names import AssetNames, check_template, safe_identifier
from castex.materials import join_material_maps
from castex.mesh import MeshData
from castex.mesh.unwrap import rasterize_uv
from castex.stages import export as export_stage
from castex.textures import PBRMaps

from conftest import make_test_maps
from test_export_glb import glb_images, q8, srgb_encode

SLOTS = ["body", "head", "tail"]


def split_by_material(mesh: MeshData, face_materials: np.ndarray, names: list[str]) -> MeshData:
    """``mesh`` in slots ``names``, each vertex used by faces of several slots copied once per slot."""
    from castex.mesh.unwrap import split_vertices_by_material

    slotted = MeshData(mesh.positions, mesh.faces, uvs=mesh.uvs, normals=mesh.normals, tangents=mesh.tangents,
                       to_original=mesh.to_original, meta={**mesh.meta, "material_names": list(names)},
                       face_materials=face_materials)
    return split_vertices_by_material(slotted)[0]


@pytest.fixture(scope="session")
def three_materials(export_runs, tmp_path_factory) -> dict:
    """Spot in 3 slots (x thirds), 3 different 128² sets; exported as ``spot_parts`` with the glTF profile."""
    uv = MeshData.load(export_runs["spot"]["uv_mesh"])
    centroid_x = uv.positions[uv.faces].mean(axis=1)[:, 0]
    face_materials = np.digitize(centroid_x, np.quantile(centroid_x, [1 / 3, 2 / 3]))
    mesh = split_by_material(uv, face_materials, SLOTS)
    work = tmp_path_factory.mktemp("export-3mat")
    mesh.save(work / "uv.npz")
    base = make_test_maps(128)  # (its seed shifts a period: permute channels / mirror for distinct sets)
    sets = [PBRMaps(base.kd[..., [m, (m + 1) % 3, (m + 2) % 3]].contiguous(), base.roughness.flip(1 - m % 2).contiguous(),
                    base.metallic.flip(m % 2).contiguous(), base.normal) for m in range(3)]
    join_material_maps(sets).save(work / "maps.pt")
    cfg = ExportConfig(contact_sheet=True, turntable=False, preview_resolution=64)
    out = export_stage.run(work / "uv.npz", work / "maps.pt", cfg, work / "out", metadata={"prompt": "a cow"},
                           asset_id="spot parts")
    return {"mesh": mesh, "sets": sets, "outputs": out, "dir": work / "out", "work": work}


def test_three_material_glb_validates(three_materials, gltf_validate):
    (rep,) = gltf_validate(three_materials["outputs"]["glb"])
    assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, json.dumps(rep["messages"], indent=1)[:3000]


def test_glb_has_one_primitive_and_material_per_slot(three_materials):
    mesh, path = three_materials["mesh"], three_materials["outputs"]["glb"]
    doc = glb_mod.read_glb_json(path)
    assert [n["name"] for n in doc["nodes"]] == ["spot_parts"] and doc["meshes"][0]["name"] == "SM_spot_parts"
    assert [m["name"] for m in doc["materials"]] == [f"M_spot_parts_{s}" for s in SLOTS]
    prims = doc["meshes"][0]["primitives"]
    assert [p["material"] for p in prims] == [0, 1, 2]
    raw = path.read_bytes()
    bin0 = 20 + int.from_bytes(raw[12:16], "little") + 8
    for m, prim in enumerate(prims):
        acc = doc["accessors"][prim["indices"]]
        view = doc["bufferViews"][acc["bufferView"]]
        idx = np.frombuffer(raw, np.uint32, acc["count"], bin0 + view["byteOffset"]).reshape(-1, 3)
        np.testing.assert_array_equal(idx, mesh.faces[mesh.face_materials == m])  # the slot's faces, in order
        # each material has its own three images, named after the asset and the slot
        mat = doc["materials"][m]
        tex = [mat["pbrMetallicRoughness"]["baseColorTexture"]["index"],
               mat["pbrMetallicRoughness"]["metallicRoughnessTexture"]["index"], mat["normalTexture"]["index"]]
        assert [doc["images"][doc["textures"][t]["source"]]["name"] for t in tex] == [
            f"T_spot_parts_{SLOTS[m]}_{k}" for k in ("BaseColor", "ORM", "Normal")]
    assert len(doc["images"]) == 9 and doc["asset"]["extras"]["asset_id"] == "spot_parts"


def test_each_slot_gets_its_own_texture_set(three_materials):
    """Inside each slot's islands, its images are its own set (sRGB base colour, ORM) — not another slot's."""
    mesh = three_materials["mesh"]
    imgs = glb_images(three_materials["outputs"]["glb"])
    for m, (slot, maps) in enumerate(zip(SLOTS, three_materials["sets"])):
        inside = rasterize_uv(mesh.uvs, mesh.faces[mesh.face_materials == m], 128) >= 0
        assert inside.mean() > 0.05
        kd = maps.kd.numpy().astype(np.float64)
        got = imgs[f"T_spot_parts_{slot}_BaseColor"].astype(np.int64)
        assert np.abs(got[inside] - q8(srgb_encode(kd))[inside]).max() <= 1
        other = three_materials["sets"][(m + 1) % 3].kd.numpy().astype(np.float64)
        assert np.abs(got[inside] - q8(srgb_encode(other))[inside]).mean() > 10
        orm = imgs[f"T_spot_parts_{slot}_ORM"].astype(np.int64)
        assert np.abs(orm[..., 1][inside] - q8(maps.roughness.numpy()[..., 0])[inside]).max() <= 1
    files = three_materials["outputs"]
    for m, slot in enumerate(SLOTS):
        assert files[f"albedo_{m}"].name == f"T_spot_parts_{slot}_BaseColor.png"
        assert files[f"orm_{m}"].name == f"T_spot_parts_{slot}_ORM.png"
    report = json.loads((three_materials["dir"] / "export.json").read_text())
    assert [m["name"] for m in report["materials"]] == [f"M_spot_parts_{s}" for s in SLOTS]
    assert len(report["island_fraction_per_material"]) == 3


def test_gutter_uses_each_slots_own_islands(three_materials):
    """Texels of set 0 just outside slot 0's islands take the nearest slot-0 texel, even where slot 1's islands are."""
    from scipy import ndimage

    mesh = three_materials["mesh"]
    imgs = glb_images(three_materials["outputs"]["glb"])
    m0 = rasterize_uv(mesh.uvs, mesh.faces[mesh.face_materials == 0], 128) >= 0
    m1 = rasterize_uv(mesh.uvs, mesh.faces[mesh.face_materials == 1], 128) >= 0
    dist, (rows, cols) = ndimage.distance_transform_edt(~m0, return_indices=True)
    near = m1 & ~m0 & (dist <= 2)  # the default gutter at 128² is 2 texels
    assert near.sum() > 20
    source = q8(srgb_encode(three_materials["sets"][0].kd.numpy().astype(np.float64)))
    want = source[rows, cols]  # nearest inside texel of slot 0
    got = imgs["T_spot_parts_body_BaseColor"].astype(np.int64)
    assert np.abs(got[near] - want[near]).max() <= 1
    assert (np.abs(source[near] - want[near]).max(axis=-1) > 2).mean() > 0.2  # padding changed them


def test_obj_has_usemtl_per_slot(three_materials):
    obj = three_materials["outputs"]["obj"].read_text()
    mtl = three_materials["outputs"]["mtl"].read_text()
    assert "o spot_parts" in obj.splitlines()
    assert [ln.split()[1] for ln in mtl.splitlines() if ln.startswith("newmtl")] == [f"M_spot_parts_{s}" for s in SLOTS]
    # faces grouped by slot in slot order, each group in the mesh's face order
    mesh = three_materials["mesh"]
    slots, faces, current = [], [], None
    for ln in obj.splitlines():
        if ln.startswith("usemtl "):
            current = SLOTS.index(ln.split()[1].removeprefix("M_spot_parts_"))
        elif ln.startswith("f "):
            slots.append(current)
            faces.append([int(c.split("/")[0]) - 1 for c in ln.split()[1:]])
    order = np.argsort(mesh.face_materials, kind="stable")
    np.testing.assert_array_equal(slots, mesh.face_materials[order])
    np.testing.assert_array_equal(faces, mesh.faces[order])
    assert "map_Kd textures/T_spot_parts_head_BaseColor.png" in mtl


def test_previews_render_the_strip(three_materials, tmp_path):
    """Slots painted pure red / green / blue: in the side views spot's ends (x thirds) render as two of those
    colours, each end a single one — every face samples its own slot's set (castex.materials.strip_mesh)."""
    from PIL import Image

    def const(rgb):
        f = lambda v: torch.tensor(v, dtype=torch.float32).reshape(1, 1, -1).expand(32, 32, -1).clone()  # noqa: E731
        return PBRMaps(f(rgb), f([0.8]), f([0.0]), f([0.0, 0.0, 1.0]))

    join_material_maps([const([0.9, 0.02, 0.02]), const([0.02, 0.9, 0.02]), const([0.02, 0.02, 0.9])]).save(
        tmp_path / "rgb.pt")
    res = 64
    out = export_stage.run(three_materials["work"] / "uv.npz", tmp_path / "rgb.pt",
                           ExportConfig(formats=["glb"], contact_sheet=True, turntable=False, preview_resolution=res),
                           tmp_path / "out", metadata={}, asset_id="p")
    sheet = np.asarray(Image.open(out["contact_sheet"]).convert("RGB")).astype(np.int64)
    pad, pure_ends, seen = 2, 0, np.zeros(3)
    for i in range(20):
        r, c = divmod(i, 5)
        tile = sheet[pad + r * (res + pad):][:res, pad + c * (res + pad):][:, :res]
        obj = tile.max(-1) - tile.min(-1) > 30  # saturated: the object, not the white background
        dom = tile.argmax(-1)
        seen += np.bincount(dom[obj], minlength=3)
        cols = np.flatnonzero(obj.any(0))
        third = (cols.max() - cols.min()) // 3
        left = dom[:, cols.min():cols.min() + third][obj[:, cols.min():cols.min() + third]]
        right = dom[:, cols.max() - third + 1:cols.max() + 1][obj[:, cols.max() - third + 1:cols.max() + 1]]
        fl, fr = np.bincount(left, minlength=3) / len(left), np.bincount(right, minlength=3) / len(right)
        if fl.max() > 0.95 and fr.max() > 0.95 and fl.argmax() != fr.argmax() and 1 not in (fl.argmax(), fr.argmax()):
            pure_ends += 1  # the two ends are red and blue (slots 0 and 2), the middle slot is green
    assert pure_ends >= 2, pure_ends  # measured: 4 of the 20 views (the side views)
    assert (seen / seen.sum()).min() > 0.1


def test_wrong_strip_width_is_a_clear_error(three_materials, tmp_path):
    make_test_maps(64).save(tmp_path / "one.pt")  # one square set for a 3-slot mesh
    from castex.errors import InputError

    with pytest.raises(InputError, match="3 material slot"):
        export_stage.run(three_materials["work"] / "uv.npz", tmp_path / "one.pt", ExportConfig(), tmp_path / "o",
                         metadata={})
    assert not (tmp_path / "o" / "asset.glb").exists()


# ----------------------------------------------------------------- names
@pytest.mark.parametrize("raw, safe", [
    ("spot", "spot"), ("Café chair (v2)", "Cafe_chair_v2"), ("  --a--b..c  ", "a_b_c"), ("3chair", "A3chair"),
    ("名前", "asset"), ("", "asset"), ("SM_Ok_123", "SM_Ok_123"),
])
def test_safe_identifier(raw, safe):
    assert safe_identifier(raw) == safe


def test_long_ids_are_cut_with_a_hash_and_stay_distinct():
    a = safe_identifier("a_very_long_asset_name_from_some_library_version_one")
    b = safe_identifier("a_very_long_asset_name_from_some_library_version_two")
    assert len(a) == len(b) == 32 and a != b and a[:25] == b[:25]
    templates = ExportConfig().names.model_dump()
    names = AssetNames.build("x" * 80, ["y" * 40, "y" * 41], templates)
    assert len(names.texture(1, "BaseColor")) <= 63 and names.slots[0] != names.slots[1]


def test_slot_names_missing_or_colliding():
    names = AssetNames.build("chair", ["a b", "a-b", None], ExportConfig().names.model_dump())
    assert names.slots == ("a_b", "a_b_1", "mat2")
    assert names.material(2) == "M_chair_mat2" and names.texture(0, "ORM") == "T_chair_a_b_ORM"
    single = AssetNames.build("chair", ["whatever"], ExportConfig().names.model_dump())
    assert single.material(0) == "M_chair" and single.texture(0, "Normal") == "T_chair_Normal"
    assert single.key("albedo", 0) == "albedo" and names.key("albedo", 2) == "albedo_2"


def test_templates_are_checked():
    with pytest.raises(ConfigError, match="lacks"):
        check_template("texture", "T_{id}")  # every map would get one file name
    with pytest.raises(ConfigError, match="unknown field"):
        check_template("mesh", "SM_{name}")
    with pytest.raises(Exception, match="export.names.material_slot"):
        ExportConfig(names={"material_slot": "M_{id}"})
    cfg = ExportConfig(names={"texture": "{id}_{map}_tex"})
    assert AssetNames.build("rock", [None], cfg.names.model_dump()).texture(0, "ORM") == "rock_ORM_tex"
    with pytest.raises(ConfigError, match="63 bytes"):
        AssetNames.build("rock", [None], ExportConfig(names={"node": "{id}" + "_x" * 40}).names.model_dump())


def test_old_normal_convention_field_says_what_to_use():
    with pytest.raises(Exception, match="export.profile=unreal"):
        ExportConfig(normal_convention="directx")


# ----------------------------------------------------------------- Blender
BLENDER_IMPORT = r'''
import bpy, json, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
for path in sys.argv[1:]:
    if path.endswith(".glb"):
        bpy.ops.import_scene.gltf(filepath=path)
    else:
        bpy.ops.wm.obj_import(filepath=path)
out = {"objects": [], "meshes": sorted(m.name for m in bpy.data.meshes),
       "materials": sorted(m.name for m in bpy.data.materials),
       "images": {i.name: i.colorspace_settings.name for i in bpy.data.images}}
for ob in bpy.data.objects:
    if ob.type != "MESH":
        continue
    me = ob.data
    mw = ob.matrix_world
    out["objects"].append({"name": ob.name, "mesh": me.name, "slots": [s.material.name for s in ob.material_slots],
                           "centroids": [list(mw @ p.center) for p in me.polygons],
                           "face_slots": [p.material_index for p in me.polygons]})
print("CASTEX_RESULT " + json.dumps(out))
'''


def run_blender(bpy_python: Path, tmp_path: Path, *files: Path) -> dict:
    from castex.eval.blender import _clean_env  # Blender's Python must not see our NumPy 2

    script = tmp_path / "import.py"
    script.write_text(BLENDER_IMPORT)
    proc = subprocess.run([str(bpy_python), str(script), *map(str, files)], capture_output=True, text=True,
                          timeout=300, env=_clean_env())
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CASTEX_RESULT ")]
    assert proc.returncode == 0 and line, f"Blender failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return json.loads(line[0].split(" ", 1)[1])


def _blender_face_slots(mesh: MeshData, obj: dict) -> np.ndarray:
    """Our slot of each Blender face, matched by centroid (Blender is Z-up: glTF/OBJ (x, y, z) → (x, −z, y))."""
    from scipy.spatial import cKDTree

    ours = mesh.original_positions()[mesh.faces].mean(axis=1)
    ours = np.stack([ours[:, 0], -ours[:, 2], ours[:, 1]], axis=1)
    dist, idx = cKDTree(ours).query(np.asarray(obj["centroids"]))
    assert dist.max() < 1e-4 * np.ptp(ours, axis=0).max()
    return mesh.face_materials[idx]


@pytest.mark.parametrize("fmt", ["glb", "obj"])
def test_blender_imports_three_slots_with_the_same_faces(three_materials, bpy_python, tmp_path, fmt):
    res = run_blender(bpy_python, tmp_path, three_materials["outputs"][fmt])
    (obj,) = res["objects"]
    assert obj["slots"] == [f"M_spot_parts_{s}" for s in SLOTS]
    assert len(obj["face_slots"]) == three_materials["mesh"].num_faces
    np.testing.assert_array_equal(np.asarray(obj["face_slots"]), _blender_face_slots(three_materials["mesh"], obj))
    assert obj["name"] == "spot_parts"
    if fmt == "glb":
        assert obj["mesh"] == "SM_spot_parts"


def test_three_assets_in_one_blender_scene_keep_their_names(export_runs, three_materials, bpy_python, tmp_path):
    """spot, blub and spot_parts imported together: no object, mesh, material or image renamed ``.001``."""
    glbs = [export_runs["spot"]["outputs"]["glb"], export_runs["blub"]["outputs"]["glb"],
            three_materials["outputs"]["glb"]]
    res = run_blender(bpy_python, tmp_path, *glbs)
    names = [o["name"] for o in res["objects"]] + res["meshes"] + res["materials"] + list(res["images"])
    assert not [n for n in names if "." in n], names
    assert sorted(o["name"] for o in res["objects"]) == ["blub", "spot", "spot_parts"]
    assert {"SM_spot", "SM_blub", "SM_spot_parts"} <= set(res["meshes"])
    # spot keeps its OBJ's material name (#21); blub's OBJ names none: the template names it
    assert {"initialShadingGroup", "M_blub", *(f"M_spot_parts_{s}" for s in SLOTS)} == set(res["materials"])
    assert len(res["images"]) == 3 + 3 + 9 and "T_blub_ORM" in res["images"]


def test_report_page_shows_every_slots_maps(three_materials):
    """report.html lists the texture files from export.json (names depend on id, profile and slots)."""
    import re

    from castex.export.report import write_report

    page = write_report(three_materials["dir"]).read_text()
    refs = set(re.findall(r'(?:src|href)="([^"]+)"', page))
    for slot in SLOTS:
        for part in ("BaseColor", "ORM", "Normal", "Roughness", "Metallic"):
            assert f"textures/T_spot_parts_{slot}_{part}.png" in refs, (slot, part)
