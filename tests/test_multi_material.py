"""Multi-material meshes through load → preprocess → unwrap → training (issue #16 part 1).

Test asset: Spot split into 3 face groups by the x of each face's centroid, one glTF
material each with a constant base-colour texture and its own UV islands, written by
trimesh (``conftest.make_spot3_glb``). Known answers: the input's face groups (matched
by face centroid in the artist frame), the UVs trimesh wrote, the material colours,
closed-form counts.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from castex.config import MeshConfig, RenderConfig, UnwrapConfig
from castex.errors import InputError
from castex.materials import split_material_maps, strip_mesh, strip_size
from castex.mesh import MeshData
from castex.mesh.load import load_mesh
from castex.mesh.process import preprocess_mesh, topology_stats
from castex.mesh.unwrap import (split_vertex_indices, split_vertices_by_material, unwrap_mesh, uv_overlap,
                                uv_stats)
from castex.render.encoding import srgb_to_linear

from conftest import SPOT3_COLOURS


def _groups_of(mesh: MeshData, spot3: dict, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Input group and centroid distance of each face of ``mesh`` (nearest input face centroid, artist frame)."""
    pos = mesh.original_positions()
    dist, idx = cKDTree(spot3["centroids"]).query(pos[mesh.faces].mean(axis=1))
    return spot3["groups"][idx], dist


def _slot_to_group(mesh: MeshData, spot3: dict) -> np.ndarray:
    """``[M]`` the fixture group each material slot holds (slot names are spot3_m<k>)."""
    return np.array([spot3["names"].index(n) for n in mesh.meta["material_names"]])


@pytest.fixture(scope="module")
def spot3_stages(spot3_glb):
    t0 = time.perf_counter()
    loaded = load_mesh(spot3_glb["path"])
    norm, prep = preprocess_mesh(loaded, MeshConfig())
    uv, urep = unwrap_mesh(norm, UnwrapConfig(), 256)
    return loaded, norm, uv, urep, time.perf_counter() - t0


# --------------------------------------------------------------------------- load
def test_load_keeps_each_materials_faces_and_textures(spot3_stages, spot3_glb, tmp_path):
    loaded = spot3_stages[0]
    assert loaded.meta["material_names"] == ["spot3_m0", "spot3_m1", "spot3_m2"]  # the glTF's materials order
    assert loaded.num_materials == 3 and loaded.textures == {}
    np.testing.assert_array_equal(np.bincount(loaded.face_materials), np.bincount(spot3_glb["groups"]))
    for m, images in enumerate(loaded.texture_sets()):
        assert images["base_color"].shape == (16, 16, 3)
        assert (images["base_color"] == SPOT3_COLOURS[m]).all()
    assert not any("not carried over" in w for w in loaded.meta["warnings"])
    assert sorted(n["name"] for n in loaded.meta["nodes"]) == ["part0", "part1", "part2"]
    back = MeshData.load(loaded.save(tmp_path / "m.npz"))
    np.testing.assert_array_equal(back.face_materials, loaded.face_materials)
    for a, b in zip(back.material_textures, loaded.material_textures):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


def test_unnamed_materials_stay_apart_and_shared_ones_together(tmp_path):
    """Three boxes: two primitives share one unnamed glTF material, the third has another unnamed one."""
    import trimesh
    from PIL import Image
    from trimesh.visual.material import PBRMaterial

    box = trimesh.creation.box()
    grey = [PBRMaterial(baseColorTexture=Image.fromarray(np.full((4, 4, 3), g, np.uint8))) for g in (200, 20)]
    scene = trimesh.Scene()
    for i, mat in enumerate([grey[0], grey[0], grey[1]]):
        scene.add_geometry(trimesh.Trimesh(box.vertices + 2 * i, box.faces, process=False,
                                           visual=trimesh.visual.TextureVisuals(uv=np.random.default_rng(i).random((8, 2)),
                                                                                material=mat)), geom_name=f"g{i}")
    (tmp_path / "u.glb").write_bytes(scene.export(file_type="glb"))
    m = load_mesh(tmp_path / "u.glb")
    assert sorted(m.meta["material_names"]) == ["default", "default_1"]
    by_grey = {int(t["base_color"][0, 0, 0]): slot for slot, t in enumerate(m.material_textures)}
    assert np.bincount(m.face_materials)[by_grey[200]] == 24 and np.bincount(m.face_materials)[by_grey[20]] == 12
    # the box at x offset 4 (the third) is the 20-grey material
    third = m.positions[m.faces].mean(axis=1)[:, 0] > 3
    assert (m.face_materials[third] == by_grey[20]).all() and (m.face_materials[~third] == by_grey[200]).all()


def test_single_material_mesh_is_unchanged(spot_obj):
    spot = load_mesh(spot_obj)
    assert spot.face_materials is None and spot.material_textures == [] and spot.num_materials == 1
    assert spot.textures["base_color"].shape[:2] == (1024, 1024) and spot.texture_sets() == [spot.textures]


# --------------------------------------------------------------------------- face → material through the stages
def test_face_materials_survive_load_preprocess_unwrap(spot3_stages, spot3_glb, capsys):
    loaded, norm, uv, urep, seconds = spot3_stages
    for mesh in (loaded, norm, uv):
        groups, dist = _groups_of(mesh, spot3_glb)
        assert dist.max() < 1e-6  # every face is one of the input's (the GLB stores float32: measured 4e-8)
        np.testing.assert_array_equal(_slot_to_group(mesh, spot3_glb)[mesh.face_materials], groups)
    with capsys.disabled():
        print(f"\n[spot3 load+preprocess+unwrap] {seconds:.2f} s")


def test_kept_uvs_are_the_inputs_per_material_inside_the_unit_square(spot3_stages, spot3_glb):
    _, _, uv, urep, _ = spot3_stages
    assert urep["uv_source"] == "input" and urep["vertex_count_kept"]
    assert [e["uv_source"] for e in urep["materials"]] == ["input"] * 3
    slot_group = _slot_to_group(uv, spot3_glb)
    for m in range(3):
        faces = uv.faces[uv.face_materials == m]
        corner_uv = uv.uvs[faces]  # [F_m, 3, 2]
        assert corner_uv.min() >= 0.0 and corner_uv.max() <= 1.0
        written = spot3_glb["uvs"][slot_group[m]]
        # the GLB stores float32 and v flipped (glTF's top-left origin): equal to float32 precision
        np.testing.assert_allclose(corner_uv, written, atol=2e-7)
        assert uv_overlap(uv.uvs, faces, 256) < 0.01
    # materials overlap one another in [0,1]² (each set has its own square), so a shared atlas could not hold them
    assert uv_stats(uv.uvs, uv.faces, 256)["overlap"] > 0.15  # measured 0.229


def test_unusable_uvs_are_unwrapped_per_material(tmp_path):
    """A cube whose halves use two materials, every face on the same UV triangle (total overlap)."""
    import trimesh

    (tmp_path / "two.mtl").write_text("newmtl a\nKd 1 0 0\nnewmtl b\nKd 0 1 0\n")
    box = trimesh.creation.box()
    lines = ["mtllib two.mtl"] + [f"v {x} {y} {z}" for x, y, z in box.vertices] + ["vt 0 0", "vt 1 0", "vt 0 1"]
    for i, f in enumerate(box.faces):
        if i in (0, 6):
            lines.append("usemtl " + ("a" if i == 0 else "b"))
        lines.append("f " + " ".join(f"{v + 1}/{k + 1}" for k, v in enumerate(f)))
    (tmp_path / "two.obj").write_text("\n".join(lines) + "\n")
    loaded = load_mesh(tmp_path / "two.obj")
    norm, _ = preprocess_mesh(loaded, MeshConfig())
    out, rep = unwrap_mesh(norm, UnwrapConfig(mode="auto"), 128)
    assert [e["name"] for e in rep["materials"]] == ["a", "b"] and rep["uv_source"] == "xatlas"
    assert all(e["uv_source"] == "xatlas" and any("overlap" in r for r in e["why"]) for e in rep["materials"])
    assert out.num_faces == 12 and np.bincount(out.face_materials).tolist() == [6, 6]
    for m in range(2):
        faces = out.faces[out.face_materials == m]
        assert out.uvs[faces].min() >= 0 and out.uvs[faces].max() <= 1
        assert uv_overlap(out.uvs, faces, 128) < 0.01
    # the same cube faces, in the same order, with the same materials
    np.testing.assert_allclose(out.positions[out.faces], norm.positions[norm.faces], atol=0)
    np.testing.assert_array_equal(out.face_materials, norm.face_materials)
    with pytest.raises(InputError, match="material 'a' has no usable UVs|--uv keep"):
        unwrap_mesh(MeshData(norm.positions, norm.faces, normals=norm.normals, meta=norm.meta,
                             face_materials=norm.face_materials), UnwrapConfig(mode="keep"), 128)


def test_udim_tiles_are_re_unwrapped_with_a_clear_warning(spot3_stages):
    norm = spot3_stages[1]
    tiled = norm.uvs.copy()
    tiled[norm.faces[norm.face_materials == 1].reshape(-1), 0] += 1.0  # material 1 on UDIM tile 1002
    mesh = MeshData(norm.positions, norm.faces, uvs=tiled, normals=norm.normals, meta=norm.meta,
                    face_materials=norm.face_materials, material_textures=norm.material_textures)
    out, rep = unwrap_mesh(mesh, UnwrapConfig(), 128)
    assert [e["uv_source"] for e in rep["materials"]] == ["input", "xatlas", "input"] and rep["uv_source"] == "mixed"
    assert any("spot3_m1" in w and "UDIM" in w and "re-unwrapped" in w for w in rep["warnings"])
    assert out.material_textures[1] == {} and "base_color" in out.material_textures[0]
    faces = out.faces[out.face_materials == 1]
    assert out.uvs[faces].min() >= 0 and out.uvs[faces].max() <= 1
    # kept materials: their input UVs, face by face
    for m in (0, 2):
        np.testing.assert_array_equal(out.uvs[out.faces[out.face_materials == m]],
                                      norm.uvs[norm.faces[norm.face_materials == m]])


def test_merge_materials_is_one_atlas_as_before(spot3_stages):
    norm = spot3_stages[1]
    merged, rep = unwrap_mesh(norm, UnwrapConfig(merge_materials=True), 256)
    assert merged.face_materials is None and merged.num_materials == 1 and merged.material_textures == []
    assert rep["uv_source"] == "xatlas" and rep["merged_materials"] == ["spot3_m0", "spot3_m1", "spot3_m2"]
    assert uv_overlap(merged.uvs, merged.faces, 256) < 0.01
    # exactly the single-material code path on the same mesh
    plain = MeshData(norm.positions, norm.faces, uvs=norm.uvs, normals=norm.normals, meta=norm.meta)
    same, _ = unwrap_mesh(plain, UnwrapConfig(), 256)
    for name in ("positions", "faces", "uvs", "tangents"):
        np.testing.assert_array_equal(getattr(merged, name), getattr(same, name))


def test_split_vertices_by_material():
    faces = np.array([[0, 1, 2], [0, 2, 3], [2, 1, 4]])
    fm = np.array([0, 1, 1])
    new_faces, src = split_vertex_indices(faces, fm, 6)  # vertex 5 unused
    # vertex 0 and 2 are used by both materials: one copy each; order by source vertex then material
    assert src.tolist() == [0, 0, 1, 1, 2, 2, 3, 4, 5]
    np.testing.assert_array_equal(src[new_faces], faces)
    mesh = MeshData(np.random.default_rng(0).random((6, 3)), faces, face_materials=fm)
    split, s = split_vertices_by_material(mesh)
    assert split.num_vertices == 9 and np.array_equal(s, src)
    from castex.materials import vertex_materials

    assert vertex_materials(split.faces, fm, 9)[new_faces[1]].tolist() == [1, 1, 1]
    same, s2 = split_vertices_by_material(split)
    assert same is split and np.array_equal(s2, np.arange(9))


def test_preprocess_never_merges_two_materials(tmp_path):
    """Two triangles of two materials sharing an edge with equal positions AND UVs: kept apart."""
    obj = tmp_path / "pair.obj"
    (tmp_path / "pair.mtl").write_text("newmtl a\nnewmtl b\n")
    obj.write_text("mtllib pair.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n"
                   "usemtl a\nf 1/1 2/2 3/3\nusemtl b\nf 1/1 3/3 4/4\n")
    loaded = load_mesh(obj)
    norm, rep = preprocess_mesh(loaded, MeshConfig())
    assert norm.num_vertices == 6  # 2 × 3: the shared edge's vertices stay one per material
    from castex.materials import vertex_materials

    vertex_materials(norm.faces, norm.face_materials, norm.num_vertices)  # raises if one is shared
    # without UVs pymeshlab welds the edge; the material split undoes it for the two sides
    bare = MeshData(loaded.positions, loaded.faces, face_materials=loaded.face_materials, meta=loaded.meta)
    norm2, rep2 = preprocess_mesh(bare, MeshConfig())
    assert norm2.num_vertices == 6 and rep2["steps"]["split_vertices_by_material"]["vertices_added"] == 2


def test_decimation_keeps_each_faces_material(spot3_glb, capsys):
    import dataclasses

    from castex.mesh.process import vertex_normals

    # spot3.glb has no NORMAL: glTF says flat, so every edge is hard and decimation (which never collapses across
    # a hard edge) could remove nothing; the smooth surface this test is about gets spot's welded smooth normals
    loaded = load_mesh(spot3_glb["path"])
    loaded = dataclasses.replace(loaded, normals=vertex_normals(loaded.positions, loaded.faces, weld=True))
    t0 = time.perf_counter()
    norm, rep = preprocess_mesh(loaded, MeshConfig(decimate_to=3000))
    seconds = time.perf_counter() - t0
    assert rep["steps"]["decimate"]["per_material"] and norm.num_faces <= 3000
    counts = np.bincount(norm.face_materials, minlength=3)
    assert (np.abs(counts - 1000) <= 2).all(), counts  # measured exactly 1000 each
    # each face lies on its own material's part of the input surface: its centroid's nearest input face
    groups, dist = _groups_of(norm, spot3_glb)
    agree = float((_slot_to_group(norm, spot3_glb)[norm.face_materials] == groups).mean())
    # measured 100 % (97.9 % while the seam-keeping collapse used optimal placement; 99.8 % before it)
    assert agree > 0.995, agree
    # the material borders were kept fixed: no crack (spot is closed: no boundary edge after welding)
    assert topology_stats(loaded.positions, loaded.faces)["boundary_edges"] == 0
    assert topology_stats(norm.positions, norm.faces)["boundary_edges"] == 0
    out, urep = unwrap_mesh(norm, UnwrapConfig(), 256)
    assert urep["uv_source"] == "input"  # texture-aware decimation kept usable UVs per material
    with capsys.disabled():
        print(f"\n[spot3 decimate 5856→{norm.num_faces}] {seconds:.2f} s, per material {counts.tolist()}, "
              f"{agree:.2%} of faces on their input group, max centroid offset {dist.max():.4f}")


# --------------------------------------------------------------------------- training strip
def test_the_strip_renders_each_face_from_its_own_set(spot3_stages):
    """Sets of pure red / green / blue albedo, diffuse shading: every pixel's dominant channel is its face's set."""
    from castex.camera import orbit_cameras
    from castex.render import Renderer
    from castex.render.light import EnvLight
    from castex.textures import PBRMaps

    uv = spot3_stages[2]
    size = 64
    maps = PBRMaps.constant(strip_size(size, 3), roughness=1.0, metallic=0.0)
    for m, tile in enumerate(split_material_maps(maps, 3)):
        tile.kd.zero_()
        tile.kd[..., m] = 0.8
    cfg = RenderConfig(rasterizer="embree", device="cpu", supersample=1, diffuse_only=True)
    renderer = Renderer(strip_mesh(uv), EnvLight.default(), cfg, "cpu")
    cams = orbit_cameras(torch.tensor([0.0, 90.0, 180.0, 270.0]), torch.full((4,), 15.0), radius=4.4)
    gb = renderer.rasterize(cams, 96, 1)
    out = renderer.render(maps, cams, 96, background=torch.ones(3), gbuffer=gb, supersample=1)
    hit = gb.tri_id >= 0
    expected = torch.as_tensor(uv.face_materials)[gb.tri_id[hit]]
    got = out.rgb[hit].argmax(dim=-1)
    assert hit.sum() > 11000  # measured 11786 of 4 × 96² pixels
    right = float((got == expected).float().mean())
    assert right > 0.999, right  # measured 1.0
    # the same maps on the per-slot UVs (no strip) would show set 0 on every face
    plain = Renderer(uv, EnvLight.default(), cfg, "cpu").render(maps, cams, 96, background=torch.ones(3),
                                                                 supersample=1)
    assert float((plain.rgb[hit].argmax(dim=-1) == expected).float().mean()) < 0.5  # measured 0.42


@pytest.fixture(scope="module")
def spot3_stage_inputs(spot3_glb, tiny_cache, tmp_path_factory):
    from castex.api import resolve_config
    from castex.stages import encode_prompt, load, prepare_light, preprocess, unwrap

    mp = pytest.MonkeyPatch()
    mp.setenv("CASTEX_CACHE", str(tiny_cache))
    run = tmp_path_factory.mktemp("spot3-run")
    cfg = resolve_config("bake", texture_size=32, device="cpu", **{
        "stage_1.steps": 40, "stage_1.views_per_step": 2, "stage_1.resolution": 32, "stage_1.preview_every": 1000,
        "stage_1.preview_views": 1, "stage_1.lr": 0.05})
    mesh = unwrap.run(preprocess.run(load.run(spot3_glb["path"], run)["mesh"], cfg.mesh, run)["mesh"], cfg.unwrap,
                      cfg.texture.size, run)["mesh"]
    emb = encode_prompt.run("a cow", cfg.stage_1.guidance, run)["embeddings"]
    light = prepare_light.run(None, cfg.render, run)["light"]
    yield cfg, run, mesh, emb, light
    mp.undo()


def test_stage_1_trains_one_set_per_material_towards_its_colour(spot3_stage_inputs, capsys):
    """`reference` guidance (the bake preset's closed-form model) with targets = the mesh's own 3 materials:
    stage I on the strip moves each set's albedo from 0.5 grey towards its own material's colour."""
    from castex.mesh.unwrap import rasterize_uv
    from castex.stages import stage_1
    from castex.textures import PBRMaps

    cfg, run, mesh_path, emb, light = spot3_stage_inputs
    t0 = time.perf_counter()
    out = stage_1.run(mesh_path, emb, light, cfg, run, progress=False)
    seconds = time.perf_counter() - t0
    maps = PBRMaps.load(out["maps"])
    assert maps.size == (32, 96)
    mesh = MeshData.load(mesh_path)
    errors = []
    for m, tile in enumerate(split_material_maps(maps, 3)):
        island = torch.as_tensor(rasterize_uv(mesh.uvs, mesh.faces[mesh.face_materials == m], 32) >= 0)
        target = srgb_to_linear(torch.tensor(SPOT3_COLOURS[m], dtype=torch.float32) / 255)
        mean = tile.kd[island].mean(dim=0)
        errors.append(float((mean - target).abs().max()))
        assert int(mean.argmax()) == m, (m, mean)  # its own colour dominates
    start = max(float((0.5 - srgb_to_linear(torch.tensor(c, dtype=torch.float32) / 255)).abs().max())
                for c in SPOT3_COLOURS)
    assert max(errors) < 0.05, (errors, start)  # measured 0.015 (start 0.487)
    with capsys.disabled():
        print(f"\n[spot3 stage_1 reference 40 steps, 3×32² sets] {seconds:.1f} s; per-set max |mean kd − colour| "
              f"{[round(e, 3) for e in errors]} (start {start:.3f})")


def test_maps_of_the_wrong_width_are_refused(spot3_stage_inputs, tmp_path):
    from castex.stages import stage_2
    from castex.textures import PBRMaps

    cfg, run, mesh_path, emb, light = spot3_stage_inputs
    single = PBRMaps.constant(32).save(tmp_path / "maps.pt")
    with pytest.raises(InputError, match=r"(?s)32×32 \(1 texture set of.*3 material\(s\).*--merge-materials"):
        stage_2.run(mesh_path, emb, light, single, cfg, tmp_path, progress=False)


def test_material_node_uses_each_materials_base_colour(spot3_stage_inputs, tmp_path):
    """stage_1.impl=material and refine-from-an-asset: one set per material from its own image, at the images'
    own size (16², the fixture's), the file's pixels kept for a bit-identical export."""
    import json
    from pathlib import Path

    from castex.stages.import_asset import material_node
    from castex.textures import PBRMaps

    cfg, run, mesh_path, emb, light = spot3_stage_inputs
    written = material_node({"uv_mesh": mesh_path}, cfg, tmp_path, {})
    maps = PBRMaps.load(written["maps"])
    assert maps.size == (16, 48)
    for m, tile in enumerate(split_material_maps(maps, 3)):
        target = srgb_to_linear(torch.tensor(SPOT3_COLOURS[m], dtype=torch.float32) / 255)
        torch.testing.assert_close(tile.kd, target.expand(16, 16, 3), atol=1e-6, rtol=0)
        assert tile.encoded["kd"].shape == (16, 16, 3)
        assert (tile.encoded["kd"].reshape(-1, 3) == torch.tensor(SPOT3_COLOURS[m], dtype=torch.uint8)).all()
    report = json.loads(Path(written["report"]).read_text())
    # glTF materials: roughness/metallic start from each material's factors (spec default 1), no normal map = flat
    assert report["imported"] == ["kd", "roughness", "metallic", "normal"] and report["defaulted"] == []
    params = report["material_params"]
    for m, tile in enumerate(split_material_maps(maps, 3)):
        assert (tile.roughness == params[m]["roughness_factor"]).all()
        assert (tile.metallic == params[m]["metallic_factor"]).all()


def test_refine_from_an_asset_refuses_merge_materials(spot3_glb):
    from castex.config import CastexConfig
    from castex.mesh.load import load_mesh
    from castex.stages.import_asset import asset_maps

    cfg = CastexConfig.model_validate({"unwrap": {"merge_materials": True}})
    with pytest.raises(InputError, match="--merge-materials cannot lay them onto one atlas"):
        asset_maps(load_mesh(spot3_glb["path"]), cfg, spot3_glb["path"])


def test_doctor_counts_one_texture_set_per_material():
    from castex import doctor
    from castex.api import resolve_config

    cfg = resolve_config("paper", texture_size=1024)
    base = 64 * 1024 ** 2
    one, three = doctor.estimate_run_bytes(cfg, 1), doctor.estimate_run_bytes(cfg, 3)
    assert three - base == 3 * (one - base)
    merged = resolve_config("paper", texture_size=1024, merge_materials=True)
    assert doctor.estimate_run_bytes(merged, 3) == one
    # 3 sets of 1K are 1.7K texels on a side: the paper's 2K figure
    assert doctor._vram_need_gb(cfg, 3) == 10.8 and doctor._vram_need_gb(cfg, 1) == 10.5


# --------------------------------------------------------------------------- the CLI, through stage II
@pytest.mark.parametrize("merge", [False, True], ids=["per-material", "merged"])
def test_cli_smoke_run_on_the_3_material_glb(spot3_glb, tmp_path, merge, capsys, gltf_validate, bpy_python):
    """Through stage II and the export: one texture set (and glTF material) per material, or 1 merged; Blender
    imports the exported GLB with as many material slots, each face in the slot of its input material."""
    import json

    import yaml

    from castex.export.glb import read_glb_json

    from castex.textures import PBRMaps

    from cli_helpers import castex_cli

    out = tmp_path / "run"
    args = ["--preset", "smoke", "--texture-size", "64", "--set", "stage_1.steps=3", "--set", "stage_2.steps=2",
            "--set", "export.turntable=false", "--set", "export.contact_sheet=false",
            "--set", "stage_1.views_per_step=1", "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64",
            ] + (["--merge-materials"] if merge else [])
    t0 = time.perf_counter()
    proc = castex_cli("texture", str(spot3_glb["path"]), "a cow", "-o", str(out), *args)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    stages = json.loads((out / "manifest.json").read_text())["stages"]
    assert {n: s["status"] for n, s in stages.items()} == {n: "completed" for n in (
        "load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "stage_2", "export", "qa")}
    assert yaml.safe_load((out / "config.yaml").read_text())["unwrap"]["merge_materials"] is merge
    count = 1 if merge else 3
    assert MeshData.load(out / "mesh" / "uv.npz").num_materials == count
    for stage in ("stage_1", "stage_2"):
        assert PBRMaps.load(out / stage / "maps.pt").size == (64, 64 * count)
    uv_report = json.loads((out / "mesh" / "uv.json").read_text())["report"]
    assert uv_report["merge_materials"] is merge
    if not merge:
        assert [(e["name"], e["uv_source"]) for e in uv_report["materials"]] == [
            (f"spot3_m{k}", "input") for k in range(3)]
    doc = read_glb_json(out / "asset.glb")
    # the input's three nodes part0..2, one mesh each (#21: the node tree is the artist's); `count` materials
    assert sorted(n["name"] for n in doc["nodes"]) == ["part0", "part1", "part2"]
    assert len(doc["materials"]) == count and len(doc["meshes"]) == 3
    assert sorted({p["material"] for m in doc["meshes"] for p in m["primitives"]}) == list(range(count))
    (rep,) = gltf_validate(out / "asset.glb")
    assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, json.dumps(rep["messages"], indent=1)[:3000]
    # Blender (an independent glTF reader): slots and the face → slot assignment against the *input* file's
    # groups, faces matched by centroid (Blender is Z-up: glTF (x, y, z) → (x, −z, y))
    from test_export_materials import run_blender

    objects = run_blender(bpy_python, tmp_path, out / "asset.glb")["objects"]
    assert sorted(o["name"] for o in objects) == ["part0", "part1", "part2"]
    assert len({s for o in objects for s in o["slots"]}) == count
    centroids = np.concatenate([np.asarray(o["centroids"]) for o in objects])
    face_name = np.concatenate([np.asarray(o["slots"], dtype=object)[np.asarray(o["face_slots"])] for o in objects])
    dist, idx = cKDTree(spot3_glb["centroids"]).query(np.stack([centroids[:, 0], centroids[:, 2], -centroids[:, 1]], 1))
    assert dist.max() < 1e-4 and len(centroids) == len(spot3_glb["centroids"])
    input_group = spot3_glb["groups"][idx]
    if merge:
        assert len(set(face_name.tolist())) == 1
    else:  # slot k of the export holds material_names[k]; each is one input group
        slot_group = _slot_to_group(MeshData.load(out / "mesh" / "uv.npz"), spot3_glb)
        # the input's own material names, verbatim (#21)
        names = MeshData.load(out / "mesh" / "uv.npz").meta["material_names"]
        assert sorted({s for o in objects for s in o["slots"]}) == sorted(names)
        face_slot = np.array([names.index(n) for n in face_name])
        np.testing.assert_array_equal(slot_group[face_slot], input_group)
    with capsys.disabled():
        print(f"\n[spot3 CLI smoke, {count} set(s), 64² texture] {seconds:.1f} s")
