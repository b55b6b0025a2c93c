"""Issue #21 item 5: the identity round trip as the known answer.

Every asset of the corpus (tests/gltf_corpus.py: built here with pygltflib / by hand) goes through
load → preprocess (merging off) → unwrap (keep) → import_asset → export with nothing trained, and must come
back the same: vertex count, world-space positions / normals / UVs within 1e-6 (up to vertex order), material
parameters (factors, flags, texture transform), image pixels; the Khronos validator reports 0 errors and 0
warnings; Blender 5 imports input and output with the same world-space positions and normals (1e-5).

The checks are split by what they need, so each turns green on its own: ``material`` (this branch),
``geometry`` (normals/smoothing groups), ``nodes`` (node tree and names, issue #21 items 3–4). A case whose
check still fails is ``xfail(strict=True)`` with the feature it needs: it turns red the day it passes.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

import gltf_corpus

CASES = list(gltf_corpus.CASES)
GLB_CASES = [c for c in CASES if not c.startswith("obj_")]
NEEDS = {  # (check, case) -> the feature the case still needs
}

MATERIAL_FIELDS = ("base_color_factor", "metallic_factor", "roughness_factor", "emissive_factor", "alpha_mode",
                   "double_sided", "normal_scale", "occlusion_strength", "textures")


def _marked(check: str, cases: list[str]) -> list:
    return [pytest.param(c, marks=pytest.mark.xfail(strict=True, reason=NEEDS[(check, c)])) if (check, c) in NEEDS
            else c for c in cases]


@pytest.fixture(scope="module")
def corpus(tmp_path_factory) -> dict[str, dict]:
    """Every case built and exported once: ``{case: {"input", "run", "glb", "obj", "imported"}}``."""
    from castex.config import load_config
    from castex.stages import export, import_asset, load, preprocess, unwrap

    cfg = load_config("smoke")
    cfg = cfg.model_copy(update={"mesh": cfg.mesh.model_copy(update={"merge_close_vertices": False})})
    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    root = tmp_path_factory.mktemp("corpus")
    out = {}
    for case, build in gltf_corpus.CASES.items():
        src = root / "in" / case
        src.mkdir(parents=True)
        path = build(src)
        run = root / "runs" / case
        mesh = unwrap.run(preprocess.run(load.run(path, run)["mesh"], cfg.mesh, run)["mesh"],
                          cfg.unwrap.model_copy(update={"mode": "keep"}), cfg.texture.size, run)["mesh"]
        imported = import_asset.run(mesh, cfg, run)
        written = export.run(mesh, imported["maps"], ecfg, run / "out", metadata={})
        out[case] = {"input": path, "run": run, "glb": Path(written["glb"]), "obj": Path(written["obj"]),
                     "report": json.loads(Path(imported["report"]).read_text())}
    return out


def _loaded(path: Path):
    from castex.mesh.load import load_mesh

    return load_mesh(path)


def _outputs(case: str, entry: dict) -> list[Path]:
    """The outputs an input must equal: the GLB always; the OBJ too for an OBJ input."""
    return [entry["glb"], entry["obj"]] if case.startswith("obj_") else [entry["glb"]]


def _material(params: dict) -> dict:
    out = {k: params.get(k) for k in MATERIAL_FIELDS}
    out["textures"] = sorted(set(out["textures"] or []) - {"normal"} if params.get("declared") else [])
    if params.get("alpha_mode") == "MASK":
        out["alpha_cutoff"] = params["alpha_cutoff"]
    t = params.get("texture_transform")
    out["texture_transform"] = None if t is None else {k: np.round(np.asarray(v, dtype=np.float64), 6).tolist()
                                                       for k, v in t.items()}
    return out


@pytest.mark.parametrize("case", _marked("material", CASES))
def test_identity_keeps_material_parameters_and_pixels(corpus, case):
    entry = corpus[case]
    before = _loaded(entry["input"])
    lost = [w for w in before.meta["warnings"] if "cannot represent" in w]
    assert lost == [], lost  # castex read everything the input's material holds
    for path in _outputs(case, entry):
        after = _loaded(path)
        ours, theirs = before.meta["material_params"], after.meta["material_params"]
        assert len(ours) == len(theirs)
        for a, b in zip(ours, theirs):
            if path.suffix == ".obj":  # MTL has no flags, transform, emissive map: the factors must match
                a, b = ([*_material(x)["base_color_factor"], _material(x)["metallic_factor"], _material(x)["roughness_factor"]]
                        for x in (a, b))  # flat: pytest ≥ 9.2's approx refuses a dict holding a list
                assert a == pytest.approx(b, abs=1e-6), path
            else:
                assert _material(b) == _material(a), path
        for slot, image in before.textures.items():
            np.testing.assert_array_equal(after.textures[slot], image, err_msg=f"{path}: {slot}")
        assert sorted(after.textures) == sorted(before.textures), path


def _gltf_attributes(path: Path) -> dict[str, np.ndarray]:
    """``{attribute name: [N, C]}`` of the one primitive's accessors, read by pygltflib (an independent reader)
    and put in vertex order of the positions (rows sorted by position, then by every other attribute)."""
    import pygltflib

    doc = pygltflib.GLTF2().load(str(path))
    blob = doc.binary_blob()
    (prim,) = doc.meshes[0].primitives
    out = {}
    for name, index in vars(prim.attributes).items():
        if index is None:
            continue
        acc = doc.accessors[index]
        view = doc.bufferViews[acc.bufferView]
        width = {"VEC2": 2, "VEC3": 3, "VEC4": 4}[acc.type]
        assert acc.componentType == 5126, (name, acc.componentType)
        out[name] = np.frombuffer(blob, dtype="<f4", count=acc.count * width,
                                  offset=(view.byteOffset or 0) + (acc.byteOffset or 0)).reshape(-1, width)
    return out


@pytest.mark.parametrize("case", ["second_uv", "vertex_colours", "transform_texcoord"])
def test_identity_keeps_every_uv_set_colour_and_texcoord(corpus, case):
    """TEXCOORD_0, TEXCOORD_1 and COLOR_0 come back as the input stored them (float32 exact, as vertex rows), and
    each textureInfo names the set it named (texCoord 1 for the second-UV case; for transform_texcoord the
    textureInfo names none and its KHR_texture_transform names 1, in both)."""
    import pygltflib

    a, b = (_gltf_attributes(p) for p in (corpus[case]["input"], corpus[case]["glb"]))
    kept = sorted(k for k in a if k != "TANGENT")
    assert sorted(k for k in b if k != "TANGENT") == kept
    rows = [np.concatenate([x[k] for k in kept], axis=1) for x in (a, b)]
    rows = [r[np.lexsort(r.T[::-1])] for r in rows]
    np.testing.assert_allclose(rows[1], rows[0], rtol=0, atol=1e-6)
    docs = [pygltflib.GLTF2().load(str(corpus[case][k])) for k in ("input", "glb")]
    tex = [(d.materials[0].pbrMetallicRoughness.baseColorTexture or pygltflib.TextureInfo()).texCoord or 0
           for d in docs]
    assert tex[1] == tex[0] == (1 if case == "second_uv" else 0)
    if case == "transform_texcoord":
        ext = [d.materials[0].pbrMetallicRoughness.baseColorTexture.extensions["KHR_texture_transform"] for d in docs]
        assert ext[1] == ext[0] and ext[0]["texCoord"] == 1
    if case == "vertex_colours":  # the material has no base-colour texture and stays so (factor only)
        assert docs[1].materials[0].pbrMetallicRoughness.baseColorTexture is None


def _corners(mesh) -> np.ndarray:
    """``[V, 8]`` positions, normals, UVs of every vertex (world space)."""
    return np.concatenate([mesh.positions, mesh.normals, mesh.uvs], axis=1)


@pytest.mark.parametrize("case", _marked("geometry", CASES))
def test_identity_keeps_vertices_normals_and_uvs(corpus, case):
    from scipy.spatial import cKDTree

    entry = corpus[case]
    before = _loaded(entry["input"])
    if case == "obj_smoothing_kd":  # `s off` and no vn: every corner's normal is its face's (the cube's sides)
        expected = gltf_corpus.cube()["normals"]
    else:
        expected = before.normals
    for path in _outputs(case, entry):
        after = _loaded(path)
        assert after.num_vertices == before.num_vertices and after.num_faces == before.num_faces, path
        ref = np.concatenate([before.positions, expected, before.uvs], axis=1)
        dist, _ = cKDTree(ref).query(_corners(after))
        assert dist.max() < 1e-6, f"{path}: a vertex is {dist.max():.2e} from the input's"


def _gltf_tree(doc) -> list[tuple]:
    """Per node: name, children's names, TRS and matrix as stored, its mesh's name, which node first uses that mesh
    (instancing: two nodes sharing a mesh name the same first user), its primitives' material names."""
    first_user: dict[int, str] = {}
    for n in doc.nodes:
        if n.mesh is not None:
            first_user.setdefault(n.mesh, n.name)
    out = []
    for n in doc.nodes:
        mesh = None
        if n.mesh is not None:
            m = doc.meshes[n.mesh]
            mesh = (m.name, first_user[n.mesh], [None if p.material is None else doc.materials[p.material].name
                                                  for p in m.primitives])
        out.append((n.name, [doc.nodes[c].name for c in n.children], n.translation, n.rotation, n.scale, n.matrix,
                    mesh))
    return out


def _node_surfaces(path: Path) -> dict[str, np.ndarray]:
    """World-space ``[3 F, 6]`` corner positions + normals per node name (trimesh places every node)."""
    import trimesh

    scene = trimesh.load(str(path), force="scene", process=False)
    out: dict[str, list] = {}
    for node in scene.graph.nodes_geometry:
        transform, geom = scene.graph[node]
        g = scene.geometry[geom]
        a = np.asarray(transform)[:3, :3]
        pos = np.asarray(g.vertices) @ a.T + np.asarray(transform)[:3, 3]
        nrm = np.asarray(g.vertex_normals) @ np.linalg.inv(a)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        parent = scene.graph.transforms.parents.get(node)
        if len(scene.geometry) and parent not in (None, scene.graph.base_frame) and str(node).startswith(
                f"{parent}_") and parent not in scene.graph.nodes_geometry:
            node = parent  # a mesh of several primitives: trimesh's frame per primitive under the node
        corners = np.asarray(g.faces).reshape(-1)  # the surface: unreferenced vertices are not part of it
        out.setdefault(str(node), []).append(np.concatenate([pos[corners], nrm[corners]], axis=1))
    return {k: np.concatenate(v) for k, v in out.items()}


def _same_surfaces(before: dict[str, np.ndarray], after: dict[str, np.ndarray], tol: float, what) -> None:
    from scipy.spatial import cKDTree

    assert sorted(after) == sorted(before), what
    for name, ref in before.items():
        got = after[name]
        assert len(got) == len(ref), (what, name)
        for x, y in ((got, ref), (ref, got)):
            dist, _ = cKDTree(y).query(x)
            assert dist.max() < tol, f"{what}: node {name!r} is {dist.max():.2e} from the input's"


@pytest.mark.parametrize("case", _marked("nodes", GLB_CASES))
def test_identity_keeps_the_node_tree_and_names(corpus, case):
    """Issue #21 items 3–4: the GLB has the input's nodes (names, hierarchy, TRS / matrix verbatim), its meshes
    (names, sharing, one primitive per input primitive with its material's name) and, node by node, the same
    world-space positions and normals (1e-6, up to vertex order); no node-tree warning."""
    import pygltflib

    a, b = (pygltflib.GLTF2().load(str(p)) for p in (corpus[case]["input"], corpus[case]["glb"]))
    assert _gltf_tree(b) == _gltf_tree(a)
    assert [s.nodes for s in b.scenes] == [s.nodes for s in a.scenes]
    assert [m.name for m in b.materials] == [m.name for m in a.materials]
    assert len(b.meshes) == len(a.meshes)  # instancing: a shared mesh is written once
    _same_surfaces(_node_surfaces(corpus[case]["input"]), _node_surfaces(corpus[case]["glb"]), 1e-6, case)
    export_report = json.loads((corpus[case]["glb"].parent / "export.json").read_text())
    assert not [w for w in export_report.get("warnings", []) if w.startswith("node tree")], export_report["warnings"]


def test_obj_objects_come_back_as_nodes_and_o_lines(corpus):
    """An OBJ's ``o`` objects: one root node + mesh each in the GLB, named as the objects, in the file's order,
    with their own faces (world positions within 1e-6); the exported OBJ has the same ``o`` lines."""
    import pygltflib
    import trimesh

    entry = corpus["obj_groups"]
    doc = pygltflib.GLTF2().load(str(entry["glb"]))
    assert [(n.name, doc.meshes[n.mesh].name, n.children) for n in doc.nodes] == [("Lid", "Lid", []),
                                                                                   ("Base Box", "Base Box", [])]
    assert doc.scenes[0].nodes == [0, 1]
    assert [[doc.materials[p.material].name for p in doc.meshes[n.mesh].primitives] for n in doc.nodes] == [
        ["Metal"], ["Wood"]]
    lines = [ln for ln in entry["obj"].read_text().splitlines() if ln.startswith("o ")]
    assert lines == ["o Lid", "o Base Box"]
    glb = _node_surfaces(entry["glb"])
    boxes = {"Lid": 0.0, "Base Box": 2.0}  # the second object is the cube moved by +2 in x
    for name, dx in boxes.items():
        centre = glb[name][:, :3].mean(axis=0)
        assert np.abs(centre - [dx, 0.0, 0.0]).max() < 1e-6, (name, centre)
    split = trimesh.load(str(entry["obj"]), force="scene", process=False, split_object=True, group_material=False)
    assert sorted(len(g.faces) for g in split.geometry.values()) == [12, 12]


def test_the_corpus_outputs_pass_the_khronos_validator(corpus, gltf_validate):
    reports = gltf_validate(*[e["glb"] for e in corpus.values()])
    for case, report in zip(corpus, reports):
        assert (report["numErrors"], report["numWarnings"]) == (0, 0), (case, report["messages"])


def test_what_cannot_be_kept_is_named_once_in_the_report(corpus):
    """One warning per asset, in import_asset.json too; kept features raise none."""
    warned = {case: [w for w in e["report"]["warnings"] if "cannot represent" in w] for case, e in corpus.items()}
    assert all(not w for w in warned.values()), warned  # TEXCOORD_1 and COLOR_0 are kept (#21)
    factors = corpus["factors_only"]["report"]
    assert factors["defaulted"] == [] and factors["material_params"][0]["metallic_factor"] == 0.0


def test_the_factor_only_asset_exports_its_factors_and_no_texture(corpus):
    """The acceptance asset of item 2 (an Objaverse sneaker's material) as the GLB's JSON says it, read by
    pygltflib; the map files hold the same constants (±1/255)."""
    import pygltflib

    from castex.images import read_image

    doc = pygltflib.GLTF2().load(str(corpus["factors_only"]["glb"]))
    (mat,) = doc.materials
    pbr = mat.pbrMetallicRoughness
    assert (pbr.metallicFactor, pbr.roughnessFactor, pbr.baseColorFactor) == (0.0, 0.5, [0.8, 0.3, 0.1, 1.0])
    assert pbr.baseColorTexture is None and pbr.metallicRoughnessTexture is None and not doc.images
    textures = corpus["factors_only"]["glb"].parent / "textures"
    for name, value in (("Metallic", 0.0), ("Roughness", 0.5)):
        (file,) = textures.glob(f"*_{name}.png")
        assert np.abs(read_image(file) / 255.0 - value).max() <= 1 / 255 + 1e-9


# ----------------------------------------------------------------- Blender: one process for the whole corpus
BLENDER_SCRIPT = r'''
import bpy, json, sys
out = {}
for path in sys.argv[1:]:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    if path.endswith(".glb"):
        bpy.ops.import_scene.gltf(filepath=path)
    else:
        bpy.ops.wm.obj_import(filepath=path)
    dg = bpy.context.evaluated_depsgraph_get()
    obs = []
    for ob in bpy.data.objects:
        entry = {"name": ob.name, "type": ob.type, "parent": ob.parent.name if ob.parent else None}
        if ob.type == "MESH":
            me = ob.data
            mw = ob.matrix_world
            nm = mw.to_3x3().inverted_safe().transposed()
            entry["slots"] = [s.material.name if s.material else None for s in ob.material_slots]
            entry["positions"] = [list(mw @ v.co) for v in me.vertices]
            entry["corner_normals"] = [list((nm @ n.vector).normalized()) for n in me.corner_normals]
            entry["corner_positions"] = [list(mw @ me.vertices[l.vertex_index].co) for l in me.loops]
        obs.append(entry)
    out[path] = obs
print("CASTEX_RESULT " + json.dumps(out))
'''


@pytest.fixture(scope="module")
def blender(corpus, bpy_python, tmp_path_factory) -> dict:
    from castex.eval.blender import _clean_env  # Blender's Python must not see our NumPy 2

    script = tmp_path_factory.mktemp("blender") / "corpus.py"
    script.write_text(BLENDER_SCRIPT)
    files = [p for case, e in corpus.items() for p in [e["input"], *_outputs(case, e)]]
    proc = subprocess.run([str(bpy_python), str(script), *map(str, files)], capture_output=True, text=True,
                          timeout=600, env=_clean_env())
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CASTEX_RESULT ")]
    assert proc.returncode == 0 and line, f"Blender failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return json.loads(line[0].split(" ", 1)[1])


def _blender_corners(objects: list[dict]) -> np.ndarray:
    return np.concatenate([np.concatenate([np.asarray(o["corner_positions"]), np.asarray(o["corner_normals"])], 1)
                           for o in objects if o["type"] == "MESH"])


@pytest.mark.parametrize("case", _marked("geometry", CASES))
def test_blender_sees_the_same_world_space_positions_and_normals(corpus, blender, case):
    from scipy.spatial import cKDTree

    entry = corpus[case]
    before = _blender_corners(blender[str(entry["input"])])
    if case == "obj_smoothing_kd":  # what the file means (s off: flat), not what any importer guesses
        geo = gltf_corpus.cube()
        before = np.concatenate([geo["positions"][geo["faces"]].reshape(-1, 3),
                                 geo["normals"][geo["faces"]].reshape(-1, 3)], axis=1)
        before = np.stack([before[:, 0], -before[:, 2], before[:, 1], before[:, 3], -before[:, 5], before[:, 4]], 1)
    for path in _outputs(case, entry):
        after = _blender_corners(blender[str(path)])
        assert len(after) == len(before), path
        for x, y in ((after, before), (before, after)):
            dist, _ = cKDTree(y).query(x)
            assert dist.max() < 1e-5, f"{path}: {dist.max():.2e}"


@pytest.mark.parametrize("case", _marked("nodes", CASES))
def test_blender_sees_the_same_objects_hierarchy_and_slots(corpus, blender, case):
    """Blender 5 imports input and output(s) as the same objects (name, type, parent's name, material slot names)
    and, object by object, the same world-space corner positions and normals (1e-5, up to corner order)."""
    from scipy.spatial import cKDTree

    def tree(objects):
        return sorted((o["name"], o["type"], o["parent"], tuple(o.get("slots", ()))) for o in objects)

    def corners(objects):
        return {o["name"]: np.concatenate([np.asarray(o["corner_positions"]), np.asarray(o["corner_normals"])], 1)
                for o in objects if o["type"] == "MESH"}

    entry = corpus[case]
    before = blender[str(entry["input"])]
    for path in _outputs(case, entry):
        after = blender[str(path)]
        assert tree(after) == tree(before), path
        # `s off` without vn: Blender guesses the normals (the geometry test holds the file's meaning)
        width = 3 if case == "obj_smoothing_kd" else 6
        ref, got = corners(before), corners(after)
        for name in ref:
            assert len(got[name]) == len(ref[name]), (path, name)
            for x, y in ((got[name], ref[name]), (ref[name], got[name])):
                dist, _ = cKDTree(y[:, :width]).query(x[:, :width])
                assert dist.max() < 1e-5, f"{path}: object {name!r} is {dist.max():.2e} from the input's"


# ----------------------------------------------------------------- item 6: refine trains only what it is asked
QUICK = ["--preset", "smoke", "--set", "export.turntable=false", "--set", "export.contact_sheet=false",
         "--set", "mesh.merge_close_vertices=false", "--set", "eval.enabled=false",
         "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64", "--set", "qa.resolution=64"]


@pytest.mark.slow
def test_refine_factor_only_training_albedo_keeps_metallic_0_and_roughness_half(tmp_path):
    """Issue #21 acceptance: a factor-only GLB (metallicFactor 0, roughnessFactor 0.5) refined with --train albedo
    exports metallic 0 and roughness 0.5 everywhere (±1/255): in the GLB (its factors, no texture) and in the map
    files; the albedo is trained (a texture, factor 1); geometry as in the identity round trip."""
    import pygltflib
    from scipy.spatial import cKDTree

    from castex.images import read_image
    from cli_helpers import castex_cli

    src = gltf_corpus.factors_only(tmp_path)
    proc = castex_cli("refine", str(src), "a red sneaker", "-o", str(tmp_path / "run"), "--train", "albedo", *QUICK,
                      "--set", "stage_2.steps=2", "--set", "texture.size=32")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    glb = tmp_path / "run" / "asset.glb"
    (mat,) = pygltflib.GLTF2().load(str(glb)).materials
    pbr = mat.pbrMetallicRoughness
    assert (pbr.metallicFactor, pbr.roughnessFactor) == (0.0, 0.5) and pbr.metallicRoughnessTexture is None
    assert pbr.baseColorTexture is not None and pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0]
    for name, value in (("Metallic", 0.0), ("Roughness", 0.5)):
        (file,) = (tmp_path / "run" / "textures").glob(f"*_{name}.png")
        assert np.abs(read_image(file) / 255.0 - value).max() <= 1 / 255 + 1e-9
    before, after = _loaded(src), _loaded(glb)
    dist, _ = cKDTree(_corners(before)).query(_corners(after))
    assert after.num_vertices == before.num_vertices and dist.max() < 1e-6


@pytest.mark.slow
def test_refine_train_none_is_the_identity_round_trip(tmp_path):
    """``castex refine ASSET "…" --train none``: no stage II, the hard-edged cube comes back as in the corpus
    (its material, its pixels, its vertices and hard normals)."""
    from scipy.spatial import cKDTree

    from cli_helpers import castex_cli

    src = gltf_corpus.hard_cube(tmp_path)
    proc = castex_cli("refine", str(src), "a cube", "-o", str(tmp_path / "run"), "--train", "none", *QUICK)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "stage_2" not in proc.stdout
    before, after = _loaded(src), _loaded(tmp_path / "run" / "asset.glb")
    assert _material(after.meta["material_params"][0]) == _material(before.meta["material_params"][0])
    np.testing.assert_array_equal(after.textures["base_color"], before.textures["base_color"])
    dist, _ = cKDTree(_corners(before)).query(_corners(after))
    assert after.num_vertices == before.num_vertices == 24 and dist.max() < 1e-6


@pytest.mark.slow
def test_refine_hard_cube_training_roughness_keeps_the_rest(tmp_path):
    """Item 6 on the hard-edged case: --train roughness changes the roughness only; the base colour image and its
    factor, metallic 0 and the 24 hard-edged vertices come back as they were."""
    import pygltflib
    from scipy.spatial import cKDTree

    from cli_helpers import castex_cli

    src = gltf_corpus.hard_cube(tmp_path)
    proc = castex_cli("refine", str(src), "a cube", "-o", str(tmp_path / "run"), "--train", "roughness", *QUICK,
                      "--set", "stage_2.steps=2")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    glb = tmp_path / "run" / "asset.glb"
    before, after = _loaded(src), _loaded(glb)
    np.testing.assert_array_equal(after.textures["base_color"], before.textures["base_color"])
    (mat,) = pygltflib.GLTF2().load(str(glb)).materials
    pbr = mat.pbrMetallicRoughness
    assert pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0] and pbr.metallicRoughnessTexture is not None
    assert (pbr.metallicFactor, pbr.roughnessFactor) == (1.0, 1.0)  # the trained roughness absorbed its factor
    mr = after.textures["metallic_roughness"]
    assert (mr[..., 2] == 0).all() and not (mr[..., 1] == round(0.7 * 255)).all()
    dist, _ = cKDTree(_corners(before)).query(_corners(after))
    assert after.num_vertices == before.num_vertices == 24 and dist.max() < 1e-6
