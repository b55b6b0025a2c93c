"""Issue #21 items 3–4: the input's node tree in the export, where it cannot stay shared, and names.

The identity round trip of the tree is in tests/test_roundtrip_corpus.py (nodes checks); here: the fallbacks
(re-unwrapped instances become separate meshes, named in one warning), the name rule, the node-frame mapping's
closed form, the npz carrying the per-face sources, and an OBJ without objects staying one node.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import gltf_corpus


def _export(src: Path, run: Path, uv_mode: str = "keep") -> dict:
    from castex.config import load_config
    from castex.stages import export, import_asset, load, preprocess, unwrap

    cfg = load_config("smoke")
    cfg = cfg.model_copy(update={"mesh": cfg.mesh.model_copy(update={"merge_close_vertices": False})})
    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    mesh = unwrap.run(preprocess.run(load.run(src, run)["mesh"], cfg.mesh, run)["mesh"],
                      cfg.unwrap.model_copy(update={"mode": uv_mode}), cfg.texture.size, run)["mesh"]
    imported = import_asset.run(mesh, cfg, run)
    written = export.run(mesh, imported["maps"], ecfg, run / "out", metadata={})
    return {"glb": Path(written["glb"]), "obj": Path(written["obj"]), "mesh": Path(mesh),
            "report": json.loads((run / "out" / "export.json").read_text())}


def _world_corners(path: Path) -> dict[str, np.ndarray]:
    import trimesh

    scene = trimesh.load(str(path), force="scene", process=False)
    out = {}
    for node in scene.graph.nodes_geometry:
        transform, geom = scene.graph[node]
        g = scene.geometry[geom]
        pos = np.asarray(g.vertices) @ np.asarray(transform)[:3, :3].T + np.asarray(transform)[:3, 3]
        out[str(node)] = pos[np.asarray(g.faces).reshape(-1)]
    return out


def test_reunwrapped_instances_become_separate_meshes_named_in_one_warning(tmp_path):
    """xatlas unwraps the two instances of one mesh apart (their UVs differ): the GLB keeps both nodes (names,
    TRS), gives each its own mesh (same name), says so once in export.json, and the surfaces stay in place."""
    import pygltflib
    from scipy.spatial import cKDTree

    src = gltf_corpus.instancing(tmp_path)
    out = _export(src, tmp_path / "run", uv_mode="xatlas")
    doc = pygltflib.GLTF2().load(str(out["glb"]))
    assert [(n.name, n.translation, n.scale) for n in doc.nodes] == [("Left", [-1.0, 0.0, 0.0], None),
                                                                      ("Right", [1.0, 0.0, 0.0], [0.5, 0.5, 0.5])]
    assert [m.name for m in doc.meshes] == ["SharedCube", "SharedCube"] and doc.nodes[0].mesh != doc.nodes[1].mesh
    notes = [w for w in out["report"]["warnings"] if w.startswith("node tree")]
    assert len(notes) == 1 and "'SharedCube' is no longer shared by node(s) 'Right'" in notes[0], notes
    before, after = _world_corners(src), _world_corners(out["glb"])
    assert sorted(after) == sorted(before)
    for name in before:  # xatlas may split vertices at new seams: compare the surfaces' corners
        dist, _ = cKDTree(before[name]).query(after[name])
        assert dist.max() < 1e-6, name


def test_kept_uvs_keep_the_instance_shared_and_the_npz_carries_the_sources(tmp_path):
    from castex.mesh import MeshData

    out = _export(gltf_corpus.instancing(tmp_path), tmp_path / "run")
    mesh = MeshData.load(out["mesh"])
    assert mesh.face_sources is not None and sorted(set(mesh.face_sources.tolist())) == [0, 1]
    sources = mesh.meta["scene_tree"]["sources"]
    assert sorted((s["node"], s["mesh"]) for s in sources) == [(0, 0), (1, 0)]
    import pygltflib

    doc = pygltflib.GLTF2().load(str(out["glb"]))
    assert len(doc.meshes) == 1 and doc.nodes[0].mesh == doc.nodes[1].mesh == 0
    assert not [w for w in out["report"]["warnings"] if w.startswith("node tree")]


def test_node_names_are_verbatim_unless_blender_would_refuse_them(tmp_path):
    """Spaces, dots and Unicode stay; a control character becomes ``_`` and a name over 63 bytes is cut, both
    named in the one node-tree warning."""
    import pygltflib

    d = gltf_corpus._Doc()
    m = d.material(name="M", pbrMetallicRoughness=gltf_corpus._pbr(metallicFactor=0.0))
    long = "Ä" * 40  # 80 UTF-8 bytes
    d.node("Wheel.001 ü", d.mesh(gltf_corpus.cube(), m, "bad\tmesh"))
    d.node(long, d.mesh(gltf_corpus.cube(), m, "ok"), translation=[3.0, 0.0, 0.0])
    src = d.save(tmp_path / "names.glb")
    out = _export(src, tmp_path / "run")
    doc = pygltflib.GLTF2().load(str(out["glb"]))
    assert doc.nodes[0].name == "Wheel.001 ü" and doc.meshes[doc.nodes[0].mesh].name == "bad_mesh"
    assert doc.meshes[doc.nodes[1].mesh].name == "ok"
    cut = doc.nodes[1].name
    assert cut != long and len(cut.encode()) <= 63 and cut.startswith("Ä" * 28)
    (note,) = [w for w in out["report"]["warnings"] if w.startswith("node tree")]
    assert "mesh name 'bad\\tmesh' exported as 'bad_mesh'" in note and f"node name {long!r}" in note
    # export.json names what was written: the GLB's nodes and meshes, the OBJ's `o` lines (not castex's templates)
    assert out["report"]["names"] == {"nodes": ["Wheel.001 ü", cut], "meshes": ["bad_mesh", "ok"],
                                      "objects": ["Wheel.001 ü", long]}
    assert [ln[2:] for ln in out["obj"].read_text().splitlines() if ln.startswith("o ")] == ["Wheel.001 ü", long]


@pytest.mark.parametrize("det_sign", [1.0, -1.0])
def test_to_node_frame_inverts_the_loaders_mapping(det_sign):
    """Closed form: the loader places a node's vertices by ``W`` and normals by ``A⁻ᵀ`` (then flips a mirrored
    node's winding); :func:`to_node_frame` returns the file's local positions and normals exactly (1e-12) and a
    tangent frame whose bitangent is the world one mapped by ``A⁻¹``."""
    from castex.export.nodes import to_node_frame

    rng = np.random.default_rng(3)
    a = rng.normal(size=(3, 3))
    if np.sign(np.linalg.det(a)) != det_sign:
        a[:, 0] *= -1
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = a, rng.normal(size=3)
    local_p = rng.normal(size=(50, 3))
    local_n = rng.normal(size=(50, 3))
    local_n /= np.linalg.norm(local_n, axis=1, keepdims=True)
    world_p = local_p @ a.T + world[:3, 3]
    world_n = local_n @ np.linalg.inv(a)
    world_n /= np.linalg.norm(world_n, axis=1, keepdims=True)
    t = np.cross(world_n, rng.normal(size=(50, 3)))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    w = np.where(rng.random(50) < 0.5, -1.0, 1.0)
    pos, nrm, tan = to_node_frame(world_p, world_n, np.concatenate([t, w[:, None]], 1), world)
    np.testing.assert_allclose(pos, local_p, atol=1e-12)
    np.testing.assert_allclose(nrm, local_n, atol=1e-12)
    assert np.abs(np.sum(tan[:, :3] * nrm, axis=1)).max() < 1e-12
    b_local = (w[:, None] * np.cross(world_n, t)) @ np.linalg.inv(a).T
    assert (np.sum(np.cross(nrm, tan[:, :3]) * b_local, axis=1) * tan[:, 3] > 0).all()


def test_an_obj_without_objects_stays_one_node_named_by_the_template(tmp_path):
    import pygltflib

    geo = gltf_corpus.cube()
    (tmp_path / "plain.mtl").write_text("newmtl Paint\nKd 0.5 0.5 0.5\nPr 0.5\nPm 0\n")
    lines = ["mtllib plain.mtl", "usemtl Paint"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in geo["positions"]]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in geo["uvs"]]
    lines += [f"f {a}/{a} {b}/{b} {c}/{c}" for a, b, c in geo["faces"] + 1]
    (tmp_path / "plain.obj").write_text("\n".join(lines) + "\n")
    out = _export(tmp_path / "plain.obj", tmp_path / "run")
    doc = pygltflib.GLTF2().load(str(out["glb"]))
    assert [n.name for n in doc.nodes] == ["plain"] and [m.name for m in doc.meshes] == ["SM_plain"]
    assert [ln for ln in out["obj"].read_text().splitlines() if ln.startswith("o ")] == ["o plain"]
    assert out["report"]["names"] == {"nodes": ["plain"], "meshes": ["SM_plain"], "objects": ["plain"]}


def _sheet_z(x: np.ndarray) -> np.ndarray:
    """The height of :func:`gltf_corpus.grid`'s sheet over ``x``."""
    return 0.1 * np.sin(np.pi * (x + 0.5))


@pytest.mark.parametrize("order", ["file", "shuffled"])
def test_decimating_a_two_node_surface_keeps_every_vertex_on_its_nodes_sheet(order):
    """Known answer: two copies of the curved 8×8 sheet (node 0 at z = 0.1 sin(π(x + ½)), node 1 the same + 2),
    with UVs and the file's normals, decimated 256 → 64 faces (the split, seam-keeping path): every vertex is on
    the sheet in the input's frame (measured 1.5e-16) and every face's node source holds the faces of its own
    sheet. MeshLab's optimal placement put the last interior vertex of each sheet 0.96 below it (z = -0.861, and
    node 1's at 1.139: the regression of the merged #21 branches), for the file's vertex order."""
    from castex.config import MeshConfig
    from castex.mesh import MeshData
    from castex.mesh.process import preprocess_mesh

    g = gltf_corpus.grid(8)
    n = len(g["positions"])
    pos = np.concatenate([g["positions"], g["positions"] + [0.0, 0.0, 2.0]])
    faces = np.concatenate([g["faces"], g["faces"] + n])
    uvs, normals = np.concatenate([g["uvs"]] * 2), np.concatenate([g["normals"]] * 2)
    sources = np.repeat([0, 1], len(g["faces"]))
    if order == "shuffled":  # the collapse order (and so the old code's failure) depends on the input's order
        rng = np.random.default_rng(7)
        vp, fp = rng.permutation(len(pos)), rng.permutation(len(faces))
        pos, uvs, normals, faces, sources = pos[vp], uvs[vp], normals[vp], np.argsort(vp)[faces[fp]], sources[fp]
    mesh = MeshData(positions=pos, faces=faces, uvs=uvs, normals=normals, face_sources=sources)
    out, rep = preprocess_mesh(mesh, MeshConfig(decimate_to=64, merge_close_vertices=False))
    assert out.num_faces == rep["steps"]["decimate"]["faces_after"] and 48 <= out.num_faces <= 64
    world = out.original_positions()
    for s in (0, 1):
        corner = world[out.faces[out.face_sources == s]].reshape(-1, 3)
        assert len(corner) and np.abs(corner[:, 2] - 2.0 * s - _sheet_z(corner[:, 0])).max() < 1e-9, s


def test_decimated_instances_keep_their_nodes_and_come_apart_with_the_warning(tmp_path):
    """Decimation keeps no face map: each new face takes the node of the nearest old face, so both nodes keep
    their part of the surface (sheet A at z ∈ [0, 0.1], B moved +2 in z), no longer one shared mesh (warned)."""
    import pygltflib

    from castex.config import load_config
    from castex.stages import export, import_asset, load, preprocess, unwrap

    d = gltf_corpus._Doc()
    m = d.material(name="M", pbrMetallicRoughness=gltf_corpus._pbr(metallicFactor=0.0))
    sheet = d.mesh(gltf_corpus.grid(8), m, "Sheet")
    d.node("A", sheet)
    d.node("B", sheet, translation=[0.0, 0.0, 2.0])
    src = d.save(tmp_path / "dec.glb")
    cfg = load_config("smoke")
    cfg = cfg.model_copy(update={"mesh": cfg.mesh.model_copy(update={"merge_close_vertices": False,
                                                                      "decimate_to": 64})})
    run = tmp_path / "run"
    mesh = unwrap.run(preprocess.run(load.run(src, run)["mesh"], cfg.mesh, run)["mesh"],
                      cfg.unwrap.model_copy(update={"mode": "auto"}), cfg.texture.size, run)["mesh"]
    written = export.run(mesh, import_asset.run(mesh, cfg, run)["maps"],
                         cfg.export.model_copy(update={"contact_sheet": False, "turntable": False}), run / "out",
                         metadata={})
    doc = pygltflib.GLTF2().load(str(written["glb"]))
    assert [(n.name, n.translation) for n in doc.nodes] == [("A", None), ("B", [0.0, 0.0, 2.0])]
    assert [x.name for x in doc.meshes] == ["Sheet", "Sheet"]
    corners = _world_corners(written["glb"])
    assert sum(len(c) for c in corners.values()) // 3 <= 64 + 8  # decimated (256 faces in)
    for name, z0 in (("A", 0.0), ("B", 2.0)):
        # every corner on its own node's sheet z = z0 + 0.1 sin(π(x + ½)): the decimation keeps input vertices
        # (measured 1.5e-16 before the GLB's float32; was 0.96 off with MeshLab's optimal placement)
        c = corners[name]
        assert len(c) and np.abs(c[:, 2] - z0 - _sheet_z(c[:, 0])).max() < 1e-6, name
    notes = [w for w in json.loads((run / "out" / "export.json").read_text())["warnings"] if w.startswith("node")]
    assert len(notes) == 1 and "no longer shared by node(s) 'B'" in notes[0]
