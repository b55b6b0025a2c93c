"""Loading meshes: known answers from an independent parse of the files, hand-written
glTF/PLY/OBJ files with known content, and one clear error per kind of bad input."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from castex.errors import InputError
from castex.mesh.inspect import inspect_mesh
from castex.mesh.load import load_mesh, obj_without_uv_token


def parse_obj_independently(path: Path):
    """A minimal OBJ reader for triangle files: v, vt and per-corner (v, vt) indices."""
    v, vt, corners = [], [], []
    for line in path.read_text().splitlines():
        s = line.split()
        if not s:
            continue
        if s[0] == "v":
            v.append([float(x) for x in s[1:4]])
        elif s[0] == "vt":
            vt.append([float(x) for x in s[1:3]])
        elif s[0] == "f":
            corners.append([[int(i) - 1 for i in c.split("/")[:2]] for c in s[1:]])
    return np.array(v), np.array(vt), np.array(corners)  # corners [F, 3, 2]


@pytest.fixture(scope="session")
def spot(spot_obj):
    return load_mesh(spot_obj)


# --------------------------------------------------------------------------- real assets
def test_spot_vertices_are_the_files_distinct_v_vt_pairs(spot, spot_obj):
    v, vt, corners = parse_obj_independently(spot_obj)
    pairs = {tuple(c) for c in corners.reshape(-1, 2).tolist()}
    assert len(v) == 2930 and len(vt) == 3225
    assert spot.num_vertices == len(pairs) == 3225
    assert spot.num_faces == len(corners) == 5856
    # every face corner has exactly the file's position and texture coordinate
    np.testing.assert_array_equal(spot.positions[spot.faces], v[corners[..., 0]])
    np.testing.assert_array_equal(spot.uvs[spot.faces], vt[corners[..., 1]])
    # the file's positions appear in file order (seam copies next to each other)
    src = np.array([np.nonzero((v == p).all(axis=1))[0][0] for p in spot.positions])
    assert (np.diff(src) >= 0).all() and len(np.unique(src)) == 2930
    assert spot.meta["file_counts"]["v"] == 2930 and spot.meta["file_counts"]["vt"] == 3225


def test_spot_texture_and_material(spot, spot_obj):
    expected = np.asarray(Image.open(spot_obj.parent / "spot_texture.png").convert("RGB"))
    assert spot.textures["base_color"].shape == (1024, 1024, 3)
    np.testing.assert_array_equal(spot.textures["base_color"], expected)
    assert spot.meta["material_names"] == ["initialShadingGroup"]
    assert spot.meta["warnings"] == []


def test_blub_has_no_uvs(blub_obj):
    m = load_mesh(blub_obj)
    assert m.uvs is None and m.num_vertices == 7106 and m.num_faces == 14208
    assert m.meta["uv_faces"] == 0


def test_inspect_reports_topology(spot_obj, bob_obj, blub_obj):
    spot, bob, blub = (inspect_mesh(p) for p in (spot_obj, bob_obj, blub_obj))
    # closed surfaces: χ = 2 − 2g; bob is a torus-like duck (genus 1)
    assert (spot["genus"], spot["euler_characteristic"], spot["watertight"]) == (0, 2, True)
    assert (bob["genus"], bob["euler_characteristic"], bob["watertight"]) == (1, 0, True)
    assert (blub["genus"], blub["components"]) == (0, 1)
    # welded vertex counts are the files' v counts; E = 3F/2 for closed triangle meshes
    assert spot["welded_vertices"] == 2930 and spot["edges"] == 5856 * 3 // 2
    assert bob["welded_vertices"] == 5344
    assert spot["uv"]["present"] and spot["uv"]["overlap"] == 0.0
    assert not blub["uv"]["present"]
    assert spot["textures"]["base_color"] == {"file": "spot_texture.png", "size": [1024, 1024]}
    assert bob["textures"]["base_color"]["size"] == [2048, 2048]
    json.dumps(spot)  # JSON-able


# --------------------------------------------------------------------------- hand-written files
def test_obj_quads_and_ngons_are_triangulated(tmp_path):
    p = tmp_path / "poly.obj"
    # a unit quad (area 1) and a regular pentagon of circumradius 1 at z = 1
    ang = np.pi / 2 + 2 * np.pi * np.arange(5) / 5
    pent = "\n".join(f"v {np.cos(a):.9f} {np.sin(a):.9f} 1" for a in ang)
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n" + pent + "\nf 1 2 3 4\nf 5 6 7 8 9\n")
    m = load_mesh(p)
    assert m.num_faces == 2 + 3
    tri = m.positions[m.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    assert area.sum() == pytest.approx(1.0 + 2.5 * np.sin(2 * np.pi / 5), rel=1e-6)
    assert m.meta["file_counts"]["f_non_triangle"] == 2


def _png(path: Path, rgb) -> np.ndarray:
    img = np.zeros((4, 8, 3), np.uint8) + np.array(rgb, np.uint8)
    img[0, 0] = (1, 2, 3)
    Image.fromarray(img).save(path)
    return img


def test_gltf_scene_node_transforms_uv_flip_and_textures(tmp_path):
    """One triangle primitive instanced by two nodes (translated; scaled + mirrored)."""
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv_gltf = np.array([[0.1, 0.2], [0.9, 0.2], [0.1, 0.7]], np.float32)  # top-left origin
    idx = np.array([0, 1, 2], np.uint16)
    blob = pos.tobytes() + uv_gltf.tobytes() + idx.tobytes() + b"\x00\x00"
    base = _png(tmp_path / "base.png", (200, 100, 50))
    mr = _png(tmp_path / "mr.png", (255, 128, 64))
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0, 1]}],
        "nodes": [
            {"mesh": 0, "translation": [10, 0, 0]},
            {"mesh": 0, "scale": [-2, 2, 2]},  # det < 0: mirrored in x
        ],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "indices": 2, "material": 0}]}],
        "materials": [{"name": "paint", "pbrMetallicRoughness": {"baseColorTexture": {"index": 0},
                                                                 "metallicRoughnessTexture": {"index": 1}}}],
        "textures": [{"source": 0}, {"source": 1}],
        "images": [{"uri": "base.png"}, {"uri": "mr.png"}],
        "buffers": [{"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
                     + base64.b64encode(blob).decode()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                        {"buffer": 0, "byteOffset": 36, "byteLength": 24},
                        {"buffer": 0, "byteOffset": 60, "byteLength": 6}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"},
            {"bufferView": 2, "componentType": 5123, "count": 3, "type": "SCALAR"},
        ],
    }
    path = tmp_path / "scene.gltf"
    path.write_text(json.dumps(doc))
    m = load_mesh(path)
    assert m.num_faces == 2 and m.num_vertices == 6
    expect = sorted(map(tuple, np.concatenate([pos + [10, 0, 0], pos * [-2, 2, 2]]).round(6).tolist()))
    assert sorted(map(tuple, m.positions.round(6).tolist())) == expect
    # OBJ convention: v = 1 - v_gltf
    obj_uv = np.stack([uv_gltf[:, 0], 1 - uv_gltf[:, 1]], axis=1).astype(np.float64)
    for f in m.faces:
        got = {tuple(np.round(m.uvs[i], 5).tolist()) for i in f}
        assert got == {tuple(np.round(u, 5).tolist()) for u in obj_uv}
    # the triangle faces +z; mirrored in x its front must still face +z (the mirror image
    # of a +z normal under x -> -x), which needs the winding flipped
    tri = m.positions[m.faces]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert (normals[:, 2] > 0).all()
    np.testing.assert_array_equal(m.textures["base_color"], base)
    np.testing.assert_array_equal(m.textures["metallic_roughness"], mr)


def test_ply_with_quads(tmp_path):
    p = tmp_path / "q.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
                 "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 "0 0 0\n2 0 0\n2 1 0\n0 1 0\n4 0 1 2 3\n")
    m = load_mesh(p)
    assert m.num_faces == 2 and m.num_vertices == 4
    np.testing.assert_array_equal(m.positions, [[0, 0, 0], [2, 0, 0], [2, 1, 0], [0, 1, 0]])


def _square_obj(tmp_path: Path, mtl_body: str | None, name: str = "sq") -> Path:
    obj = tmp_path / f"{name}.obj"
    head = f"mtllib {name}.mtl\n" if mtl_body is not None else ""
    obj.write_text(head + "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "usemtl m\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    if mtl_body is not None:
        (tmp_path / f"{name}.mtl").write_text(mtl_body)
    return obj


def test_mtl_pbr_maps_are_packed(tmp_path):
    Image.fromarray(np.full((4, 4), 77, np.uint8)).save(tmp_path / "rough.png")
    Image.fromarray(np.full((4, 4), 200, np.uint8)).save(tmp_path / "metal.png")
    nrm = np.zeros((4, 4, 3), np.uint8) + np.array([128, 128, 255], np.uint8)
    nrm[0, 0] = (200, 60, 230)
    Image.fromarray(nrm).save(tmp_path / "n.png")
    kd = _png(tmp_path / "kd.png", (10, 20, 30))
    obj = _square_obj(tmp_path, "newmtl m\nmap_Kd -s 1 1 1 kd.png\nmap_Pr rough.png\nmap_Pm metal.png\nnorm n.png\n")
    m = load_mesh(obj)
    np.testing.assert_array_equal(m.textures["base_color"], kd)
    mr = m.textures["metallic_roughness"]
    assert mr.shape == (4, 4, 3)
    assert (mr[..., 0] == 255).all() and (mr[..., 1] == 77).all() and (mr[..., 2] == 200).all()  # glTF: G=rough, B=metal
    np.testing.assert_array_equal(m.textures["normal"], nrm)
    assert m.meta["warnings"] == []


def test_broken_mtl_references_warn_and_continue(tmp_path):
    obj = _square_obj(tmp_path, "newmtl m\nmap_Kd missing.png\n")
    m = load_mesh(obj)
    assert m.textures == {} and m.num_faces == 2 and m.uvs is not None
    assert any("missing.png" in w and "not found" in w for w in m.meta["warnings"])
    (tmp_path / "bad.png").write_text("not an image")
    obj2 = _square_obj(tmp_path, "newmtl m\nmap_Kd bad.png\n", name="sq2")
    assert any("bad.png" in w and "not a readable image" in w for w in load_mesh(obj2).meta["warnings"])
    obj3 = tmp_path / "nomtl.obj"
    obj3.write_text("mtllib gone.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    m3 = load_mesh(obj3)
    assert m3.num_faces == 1 and any("gone.mtl" in w for w in m3.meta["warnings"])


def test_several_materials_are_recorded(tmp_path):
    obj = tmp_path / "two.obj"
    (tmp_path / "two.mtl").write_text("newmtl a\nKd 1 0 0\nnewmtl b\nKd 0 1 0\n")
    obj.write_text("mtllib two.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "usemtl a\nf 1/1 2/2 3/3\nusemtl b\nf 1/1 3/3 4/4\n")
    m = load_mesh(obj)
    assert m.num_faces == 2
    assert sorted(m.meta["material_names"]) == ["a", "b"]
    assert sorted(r["count"] for r in m.meta["material_ranges"]) == [1, 1]
    assert m.meta["material_names"] == ["a", "b"]  # the OBJ's first-use order
    # each face's material: the triangle with corner (1, 0) is material a
    a_face = int(np.nonzero((m.uvs[m.faces] == [1, 0]).all(axis=2).any(axis=1))[0][0])
    assert m.face_materials.tolist() == [0 if i == a_face else 1 for i in range(2)]
    assert not any("not carried over" in w for w in m.meta["warnings"])


# --------------------------------------------------------------------------- bad input
def _raises(path: Path, *words: str) -> InputError:
    with pytest.raises(InputError) as info:
        load_mesh(path)
    msg = str(info.value)
    assert str(path) in msg, msg
    for w in words:
        assert w in msg, msg
    return info.value


def test_missing_file(tmp_path):
    _raises(tmp_path / "nope.obj", "does not exist")


def test_unknown_extension(tmp_path):
    p = tmp_path / "mesh.fbx"
    p.write_bytes(b"Kaydara FBX Binary")
    _raises(p, "unsupported mesh format", ".fbx")


def test_not_a_mesh(tmp_path):
    p = tmp_path / "essay.obj"
    p.write_text("This is a text file about cows.\nIt has no geometry at all.\n")
    _raises(p, "no triangle mesh")
    glb = tmp_path / "junk.glb"
    glb.write_bytes(b"\x00\x01garbage" * 50)
    _raises(glb, "could not read")


def test_truncated_glb(tmp_path):
    import trimesh

    good = tmp_path / "box.glb"
    trimesh.creation.box().export(good)
    data = good.read_bytes()
    bad = tmp_path / "cut.glb"
    bad.write_bytes(data[: len(data) // 2])
    _raises(bad, "could not read")
    assert load_mesh(good).num_faces == 12  # the intact file loads


def test_truncated_obj(tmp_path, spot_obj):
    lines = spot_obj.read_text().splitlines()
    # keep the first 1000 vertices but every face: faces now index missing vertices
    cut = [ln for ln in lines if not ln.startswith("v ")] + [ln for ln in lines if ln.startswith("v ")][:1000]
    p = tmp_path / "cut.obj"
    p.write_text("\n".join(cut))
    _raises(p, "could not read", "out of bounds")
    # cut in the middle of the face list, mid-line: the last line is broken
    half = tmp_path / "half.obj"
    text = spot_obj.read_text()
    half.write_text(text[: text.index("\nf ") + 5] + "/")
    _raises(half, "face lines but none could be read")


def test_point_cloud(tmp_path):
    p = tmp_path / "points.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "end_header\n0 0 0\n1 0 0\n0 1 0\n")
    _raises(p, "point cloud")
    obj = tmp_path / "points.obj"
    obj.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    _raises(obj, "point cloud")


def test_nan_coordinates(tmp_path):
    p = tmp_path / "nan.obj"
    p.write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 1 1 inf\nf 1 2 3\nf 1 3 4\n")
    _raises(p, "2 of 4 vertices", "NaN/inf")


def test_all_degenerate(tmp_path):
    p = tmp_path / "flat.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nv 3 0 0\nf 1 2 3\nf 2 3 4\n")  # collinear
    _raises(p, "all 2 triangles are degenerate")


def test_directory_is_not_a_mesh(tmp_path):
    d = tmp_path / "folder.obj"
    d.mkdir()
    _raises(d, "not a file")


def test_glb_multi_mesh_scene(tmp_path):
    import trimesh

    scene = trimesh.Scene()
    box = trimesh.creation.box(extents=(1, 1, 1))
    ico = trimesh.creation.icosphere(subdivisions=1, radius=0.5)
    t1 = trimesh.transformations.translation_matrix([5, 0, 0])
    t2 = trimesh.transformations.rotation_matrix(np.pi / 2, [0, 0, 1]) @ trimesh.transformations.translation_matrix([0, 3, 0])
    scene.add_geometry(box, node_name="box", transform=t1)
    scene.add_geometry(ico, node_name="ball", transform=t2)
    path = tmp_path / "two.glb"
    scene.export(path)
    m = load_mesh(path)
    assert m.num_faces == 12 + 80 and m.meta["format"] == "glb"
    # the rotation takes (0, 3, 0) to (-3, 0, 0): the ball is centred there, the box at x = 5
    lo, hi = m.positions.min(0), m.positions.max(0)
    np.testing.assert_allclose([lo[0], hi[0]], [-3.5, 5.5], atol=1e-6)
    np.testing.assert_allclose([lo[1], hi[1]], [-0.5, 0.5], atol=1e-6)


def test_ply_with_texture_coordinates(tmp_path):
    p = tmp_path / "uv.ply"
    p.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                 "property float s\nproperty float t\nelement face 1\nproperty list uchar int vertex_indices\n"
                 "end_header\n0 0 0 0.25 0.5\n1 0 0 0.75 0.5\n0 1 0 0.25 1\n3 0 1 2\n")
    m = load_mesh(p)
    np.testing.assert_allclose(m.uvs, [[0.25, 0.5], [0.75, 0.5], [0.25, 1.0]])


def test_gltf_missing_image_warns_and_continues(tmp_path):
    pos = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0.1, 0.2], [0.9, 0.2], [0.1, 0.7]], np.float32)
    blob = pos.tobytes() + uv.tobytes()
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "TEXCOORD_0": 1}, "material": 0}]}],
        "materials": [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}],
        "textures": [{"source": 0}], "images": [{"uri": "gone.png"}],
        "buffers": [{"byteLength": len(blob),
                     "uri": "data:application/octet-stream;base64," + base64.b64encode(blob).decode()}],
        "bufferViews": [{"buffer": 0, "byteOffset": 0, "byteLength": 36},
                        {"buffer": 0, "byteOffset": 36, "byteLength": 24}],
        "accessors": [{"bufferView": 0, "componentType": 5126, "count": 3, "type": "VEC3",
                       "min": [0, 0, 0], "max": [1, 1, 0]},
                      {"bufferView": 1, "componentType": 5126, "count": 3, "type": "VEC2"}],
    }
    path = tmp_path / "gone.gltf"
    path.write_text(json.dumps(doc))
    m = load_mesh(path)
    assert m.num_faces == 1 and m.uvs is not None and m.textures == {}
    assert any("gone.png" in w and "could not be loaded" in w for w in m.meta["warnings"])


def test_glb_round_trip_of_spot(spot, spot_obj, tmp_path):
    """trimesh writes glTF's top-left UVs; reading back must give the OBJ-convention UVs again."""
    import trimesh

    path = tmp_path / "spot.glb"
    trimesh.load(spot_obj, process=False).export(path)
    g = load_mesh(path)
    assert g.num_vertices == spot.num_vertices and g.num_faces == spot.num_faces
    np.testing.assert_allclose(g.uvs, spot.uvs, atol=1e-6)  # float32 in the file
    np.testing.assert_allclose(g.positions, spot.positions, atol=1e-6)
    np.testing.assert_array_equal(g.textures["base_color"][..., :3], spot.textures["base_color"])


def test_an_obj_without_the_bytes_vt_has_no_uvs_for_any_loader(tmp_path, spot_obj):
    """obj_without_uv_token, which lets `--uv keep` be refused before trimesh loads: True exactly when the bytes
    `vt` occur nowhere (also across its 1 MiB read chunks), and then trimesh finds no UVs; spot has them."""
    chunk = 1 << 20
    cases = {"no vt": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", True),
             "vt line": (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1 2 3\n", False),
             "vt across two chunks": (b"#" * (chunk - 1) + b"vt\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", False),
             "vt in the second chunk": (b"#" * chunk + b"\n# vt\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", False),
             "v then x at the boundary": (b"#" * (chunk - 1) + b"vx\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", True)}
    for name, (data, expected) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.obj"
        path.write_bytes(data)
        assert obj_without_uv_token(path) is expected, name
        if expected:
            assert load_mesh(path).uvs is None, name
    assert obj_without_uv_token(spot_obj) is False and load_mesh(spot_obj).uvs is not None
