"""Issue #21 item 1: the file's normals and hard edges survive load → preprocess → unwrap → export.

The known answer is geometric: a flat-shaded mesh (one normal per triangle) has every
corner normal equal to its face's normal; a file without normals is smoothed only
across edges flatter than ``mesh.smooth_angle_deg`` or inside an OBJ smoothing group.
Blender (an independent OBJ/glTF reader) must see the same world-space corners in the
input and in castex's output.
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from castex.config import MeshConfig, UnwrapConfig
from castex.mesh import MeshData
from castex.mesh.load import load_mesh
from castex.mesh.process import corner_normals, preprocess_mesh
from castex.mesh.unwrap import unwrap_mesh

N = 5  # 5 × 5 positions, 32 triangles, 96 corners


def height_field(variant: str) -> tuple[str, np.ndarray, np.ndarray]:
    """OBJ text of a low-poly height field with planar, continuous UVs (one ``vt`` per ``v``).

    variant ``vn``: one ``vn`` per triangle (flat shading written out); ``s_off``: no ``vn``,
    ``s off``; ``s1``: no ``vn``, one smoothing group. → (text, positions [25, 3], faces [32, 3]).
    """
    xs, ys = np.meshgrid(np.arange(N, dtype=float), np.arange(N, dtype=float), indexing="xy")
    zs = 0.6 * np.sin(1.3 * xs) * np.cos(0.9 * ys) + 0.15 * xs  # bumpy: neighbouring faces differ by 10°-50°
    pos = np.stack([xs.ravel(), zs.ravel(), -ys.ravel()], axis=1)  # Y up, the field in XZ
    faces = []
    for j in range(N - 1):
        for i in range(N - 1):
            a, b, c, d = j * N + i, j * N + i + 1, (j + 1) * N + i, (j + 1) * N + i + 1
            faces += [[a, b, d], [a, d, c]]
    faces = np.array(faces)
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in pos]
    lines += [f"vt {x / (N - 1):.6f} {y / (N - 1):.6f}" for x, y in zip(xs.ravel(), ys.ravel())]
    tri = pos[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    if variant == "vn":
        lines += [f"vn {x:.7f} {y:.7f} {z:.7f}" for x, y, z in fn]
        lines += [f"f {a + 1}/{a + 1}/{k + 1} {b + 1}/{b + 1}/{k + 1} {c + 1}/{c + 1}/{k + 1}"
                  for k, (a, b, c) in enumerate(faces)]
    else:
        lines.append("s off" if variant == "s_off" else "s 1")
        lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in faces]
    return "\n".join(lines) + "\n", pos, faces


def face_normals(pos: np.ndarray, faces: np.ndarray) -> np.ndarray:
    tri = pos[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    return fn / np.linalg.norm(fn, axis=1, keepdims=True)


def max_corner_angle_deg(pos: np.ndarray, normals: np.ndarray, faces: np.ndarray) -> float:
    """Largest angle between a corner's normal and its face's normal."""
    cos = np.einsum("fkc,fc->fk", normals[faces], face_normals(pos, faces))
    return float(np.degrees(np.arccos(np.clip(cos, -1, 1))).max())


@pytest.mark.parametrize("variant", ["vn", "s_off"])
def test_flat_height_field_keeps_one_normal_per_triangle(tmp_path, variant):
    text, _, faces = height_field(variant)
    (tmp_path / "hf.obj").write_text(text)
    mesh, rep = preprocess_mesh(load_mesh(tmp_path / "hf.obj"), MeshConfig())
    assert rep["normals"] == ("file" if variant == "vn" else "computed: OBJ smoothing groups")
    out, _ = unwrap_mesh(mesh, UnwrapConfig(mode="keep"), 64)
    # 96 corners stay 96 vertices (the UVs are continuous: only the normals split them)
    assert out.num_vertices == 3 * len(faces) and out.num_faces == len(faces)
    assert max_corner_angle_deg(out.positions, out.normals, out.faces) < 0.01
    # tangents are built on the kept normals: perpendicular to them
    assert np.abs(np.einsum("ij,ij->i", out.tangents[:, :3], out.normals)).max() < 1e-9


def test_smoothing_group_and_angle_decide_without_normals(tmp_path):
    text, _, faces = height_field("s1")
    (tmp_path / "hf.obj").write_text(text)
    loaded = load_mesh(tmp_path / "hf.obj")
    assert loaded.normals is None and (loaded.smooth_groups == 1).all()
    smooth, rep = preprocess_mesh(loaded, MeshConfig())
    assert smooth.num_vertices == N * N and "split_hard_edges" not in rep["steps"]  # one group: all smooth
    # no `s` at all: the angle decides; a cube's 90° edges are hard at 30°, soft at 180°
    import trimesh

    box = trimesh.creation.box()
    cube = MeshData(positions=box.vertices, faces=box.faces)
    hard, rep = preprocess_mesh(cube, MeshConfig(smooth_angle_deg=30))
    assert hard.num_vertices == 24 and rep["steps"]["split_hard_edges"]["vertices_added"] == 16
    assert max_corner_angle_deg(hard.positions, hard.normals, hard.faces) < 1e-9
    soft, _ = preprocess_mesh(cube, MeshConfig(smooth_angle_deg=180))
    assert soft.num_vertices == 8
    np.testing.assert_allclose(np.abs(soft.normals), 1 / np.sqrt(3), atol=1e-12)  # corner of a cube: the diagonal
    # a fine sphere has no edge sharper than 30°: nothing splits, normals ≈ radial
    ico = trimesh.creation.icosphere(subdivisions=3)
    cn = corner_normals(ico.vertices, ico.faces, angle_deg=30)
    radial = ico.vertices[ico.faces] / np.linalg.norm(ico.vertices[ico.faces], axis=2, keepdims=True)
    assert np.degrees(np.arccos(np.clip(np.einsum("fkc,fkc->fk", cn, radial), -1, 1))).max() < 1.0


def test_glb_normals_and_splits_are_kept(tmp_path):
    """A flat-shaded GLB box (24 vertices, NORMAL per face side): preprocess keeps all 24 and their normals."""
    import trimesh

    from castex.mesh.process import split_by_corner_normals

    cube = trimesh.creation.box()
    faces, src, normals = split_by_corner_normals(cube.faces, corner_normals(cube.vertices, cube.faces, angle_deg=0))
    box = trimesh.Trimesh(cube.vertices[src], faces, vertex_normals=normals, process=False,
                          visual=trimesh.visual.TextureVisuals(uv=(cube.vertices[src][:, [0, 2]] + 0.5) * 0.9))
    assert len(box.vertices) == 24  # the 24 vertices a DCC exports for a flat box
    box.export(tmp_path / "box.glb", include_normals=True)
    loaded = load_mesh(tmp_path / "box.glb")
    assert loaded.num_vertices == 24 and loaded.normals is not None
    out, rep = preprocess_mesh(loaded, MeshConfig())
    assert rep["normals"] == "file" and out.num_vertices == 24
    assert max_corner_angle_deg(out.positions, out.normals, out.faces) < 1e-5


# ----------------------------------------------------------------- through the CLI, checked by Blender
BLENDER_CORNERS = r'''
import bpy, json, sys
bpy.ops.wm.read_factory_settings(use_empty=True)
path = sys.argv[1]
if path.endswith(".glb"):
    bpy.ops.import_scene.gltf(filepath=path)
else:
    bpy.ops.wm.obj_import(filepath=path)
out = []
for ob in bpy.data.objects:
    entry = {"name": ob.name, "type": ob.type, "parent": ob.parent.name if ob.parent else None}
    if ob.type == "MESH":
        me, mw = ob.data, ob.matrix_world
        nm = mw.to_3x3().inverted().transposed()
        cn = me.corner_normals
        entry["corners"] = [list(mw @ me.vertices[lp.vertex_index].co) + list((nm @ cn[lp.index].vector).normalized())
                            for lp in me.loops]
    out.append(entry)
print("CASTEX_RESULT " + json.dumps(out))
'''


def blender_corners(bpy_python: Path, tmp_path: Path, path: Path) -> list[dict]:
    """Blender's objects (name, type, parent) and every mesh corner's world position + normal ``[6]``."""
    from castex.eval.blender import _clean_env  # Blender's Python must not see our NumPy 2

    script = tmp_path / "corners.py"
    script.write_text(BLENDER_CORNERS)
    proc = subprocess.run([str(bpy_python), str(script), str(path)], capture_output=True, text=True,
                          timeout=300, env=_clean_env())
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CASTEX_RESULT ")]
    assert proc.returncode == 0 and line, f"Blender failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    return json.loads(line[0].split(" ", 1)[1])


def assert_same_corners(a: list[dict], b: list[dict], tol: float = 1e-5) -> None:
    """Every world-space corner (position, normal) of ``a``'s meshes has one in ``b`` within ``tol`` and back."""
    from scipy.spatial import cKDTree

    ca = np.concatenate([np.asarray(o["corners"]) for o in a if o["type"] == "MESH"])
    cb = np.concatenate([np.asarray(o["corners"]) for o in b if o["type"] == "MESH"])
    assert len(ca) == len(cb)
    for x, y in ((ca, cb), (cb, ca)):
        dist, _ = cKDTree(y).query(x, p=np.inf)
        assert dist.max() < tol, f"a corner is {dist.max():.2e} from the other file's nearest"


@pytest.mark.parametrize("variant", ["vn", "s_off"])
def test_cli_smoke_flat_height_field(tmp_path, variant, gltf_validate, bpy_python):
    """Acceptance (#21): textured with --preset smoke, every exported corner normal is within 1° of its face's
    normal (GLB and OBJ), the GLB validates 0/0, and Blender sees the input's corners in the output."""
    import trimesh

    from cli_helpers import castex_cli

    text, _, faces = height_field(variant)
    src = tmp_path / "hf.obj"
    src.write_text(text)
    out = tmp_path / "run"
    proc = castex_cli("texture", str(src), "rusty metal", "-o", str(out), "--preset", "smoke", "--texture-size", "32",
                      "--set", "stage_1.steps=2", "--set", "stage_2.steps=1", "--set", "export.turntable=false",
                      "--set", "export.contact_sheet=false", "--set", "stage_1.views_per_step=1",
                      "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    glb = trimesh.load(out / "asset.glb", force="mesh", process=False)
    assert len(glb.faces) == len(faces)
    assert max_corner_angle_deg(np.asarray(glb.vertices), np.asarray(glb.vertex_normals), np.asarray(glb.faces)) < 1.0
    exported = load_mesh(out / "asset.obj")  # castex's OBJ: the same corners, each with its vn
    assert max_corner_angle_deg(exported.positions, exported.normals, exported.faces) < 1.0
    (rep,) = gltf_validate(out / "asset.glb")
    assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, json.dumps(rep["messages"], indent=1)[:3000]
    # Blender's reading of the output against the input file's own corners (face normals; Blender is Z-up:
    # (x, y, z) → (x, −z, y)), 1e-5; and against Blender's reading of the input: positions 1e-5, normals 1e-5 where
    # Blender computes them (s off) — Blender stores an OBJ's vn as custom normals encoded relative to its own smooth
    # normal of the welded input (measured up to 6.0e-3 off the file's vn here), so 1e-2 there
    _, pos, _ = height_field(variant)
    fn = face_normals(pos, faces)
    file_corners = np.concatenate([pos[faces].reshape(-1, 3), np.repeat(fn, 3, axis=0)], axis=1)[:, [0, 2, 1, 3, 5, 4]]
    file_corners[:, [1, 4]] *= -1
    before = blender_corners(bpy_python, tmp_path, src)
    for result in (out / "asset.glb", out / "asset.obj"):
        after = blender_corners(bpy_python, tmp_path, result)
        assert [o["type"] for o in after] == [o["type"] for o in before] == ["MESH"]
        assert_same_corners([{"type": "MESH", "corners": file_corners}], after)
        assert_same_corners(before, after, tol=1e-5 if variant == "s_off" else 1e-2)


# ----------------------------------------------------------------- names (#21 item 4)
def test_obj_material_names_come_back_verbatim(tmp_path):
    """OBJ materials ``Default_OBJ`` / ``None`` keep those names (not ``default`` / ``material_0``); a name the file
    does not give (an OBJ without ``usemtl``) gets the template; an over-long name is cut and reported."""
    from castex.names import AssetNames, keep_name
    from castex.stages.export import _kept_names

    (tmp_path / "m.mtl").write_text("newmtl Default_OBJ\nKd 0.8 0.8 0.8\nnewmtl None\nKd 0.5 0.5 0.5\n")
    (tmp_path / "two.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 0 1\n"
                                      "vt 1 1\nusemtl Default_OBJ\nf 1/1 2/2 3/3\nusemtl None\nf 2/2 4/4 3/3\n")
    mesh = load_mesh(tmp_path / "two.obj")
    assert mesh.meta["material_names"] == ["Default_OBJ", "None"]
    from castex.config import ExportConfig

    templates = ExportConfig().names.model_dump()
    names = AssetNames.build("two", mesh.meta["material_names"], templates, kept=_kept_names(mesh))
    assert [names.material(0), names.material(1)] == ["Default_OBJ", "None"] and not names.warnings
    (tmp_path / "bare.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert _kept_names(load_mesh(tmp_path / "bare.obj")) == [None]  # trimesh's `material_0` is not the artist's
    long = "Ä" * 40  # 80 UTF-8 bytes: Blender would cut it
    cut = keep_name(long)
    assert len(cut.encode()) <= 63 and cut.startswith("Ä" * 28) and keep_name("Material.001 (copy)") == "Material.001 (copy)"
    built = AssetNames.build("x", [long], templates, kept=[long])
    assert built.material(0) == cut and len(built.warnings) == 1 and repr(long) in built.warnings[0]


def test_decimation_never_merges_across_hard_edges():
    """A finely tessellated flat-shaded box (the file's normals: one per side, no UVs) decimated to a quarter: every
    corner normal still equals its face's normal, i.e. no collapse smoothed or moved a hard edge. (With UVs:
    test_textured_decimation_never_merges_across_hard_edges.)"""
    import trimesh

    from castex.mesh.process import split_by_corner_normals

    cube = trimesh.creation.box()
    for _ in range(3):
        cube = cube.subdivide()  # 768 faces, planar sides
    faces, src, normals = split_by_corner_normals(cube.faces, corner_normals(cube.vertices, cube.faces, angle_deg=1))
    pos = cube.vertices[src]
    mesh = MeshData(positions=pos, faces=faces, normals=normals)
    out, rep = preprocess_mesh(mesh, MeshConfig(decimate_to=200))
    assert out.num_faces <= 200 and rep["steps"]["decimate"]["hard_edges_kept"]
    assert max_corner_angle_deg(out.positions, out.normals, out.faces) < 1e-6
    world = out.original_positions()
    assert np.abs(np.abs(world).max(axis=1) - 0.5).max() < 1e-9  # every vertex still on the box's surface


def _tessellated_box_with_continuous_uvs(with_normals: bool = True) -> MeshData:
    """768-face unit box, flat-shaded (one normal per side), UVs a linear function of position: continuous across
    every hard edge, so the hard edges are the only splits (the case MeshLab's texture-aware collapse used to weld)."""
    import trimesh

    from castex.mesh.process import split_by_corner_normals

    cube = trimesh.creation.box()
    for _ in range(3):
        cube = cube.subdivide()
    faces, src, normals = split_by_corner_normals(cube.faces, corner_normals(cube.vertices, cube.faces, angle_deg=1))
    pos = cube.vertices[src]
    if not with_normals:  # the same box as a file without normals: one vertex per position
        pos, faces = cube.vertices, cube.faces
    return MeshData(positions=pos, faces=faces, normals=normals if with_normals else None, uvs=_box_uv(pos))


def _box_uv(pos: np.ndarray) -> np.ndarray:
    return np.stack([0.5 + 0.6 * pos[:, 0] + 0.3 * pos[:, 2], 0.5 + 0.6 * pos[:, 1] + 0.2 * pos[:, 2]], axis=1)


def _hard_edge_length(pos: np.ndarray, faces: np.ndarray, limit_deg: float = 1.0) -> tuple[float, float]:
    """(total length of the edges whose two faces meet at more than ``limit_deg``, the largest distance of such an
    edge's endpoints from the box's 12 edges), positions welded."""
    uniq, inv = np.unique(np.round(pos, 9), axis=0, return_inverse=True)
    f = inv.reshape(-1)[faces]
    tri = uniq[f]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    fn /= np.linalg.norm(fn, axis=1, keepdims=True)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    owner = np.tile(np.arange(len(f)), 3)
    order = np.lexsort(edges.T[::-1])
    e, o = edges[order], owner[order]
    same = (e[1:] == e[:-1]).all(axis=1)
    a, b = o[:-1][same], o[1:][same]
    hard = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", fn[a], fn[b]), -1, 1))) > limit_deg
    ends = uniq[e[:-1][same][hard]]  # [H, 2, 3]
    length = float(np.linalg.norm(ends[:, 0] - ends[:, 1], axis=1).sum())
    off_edge = np.sort(np.abs(np.abs(ends) - 0.5), axis=2)[..., 1].max()  # two coordinates at ±0.5 on a box edge
    return length, float(off_edge)


@pytest.mark.parametrize("with_normals", [True, False])
def test_textured_decimation_never_merges_across_hard_edges(with_normals):
    """Known answer: the 768-face flat box with UVs continuous across its edges, decimated to 200 faces, is still
    the box: every corner normal within 1° of its face's (measured 0°, every vertex being an input vertex; 3e-4°
    with MeshLab's optimal placement; before, MeshLab's welded texture-aware collapse gave 7.7°), every vertex on
    the surface, the hard edges exactly the box's 12 edges (total length 12),
    and the UVs still the linear function of position. Without normals in the file the 30° angle finds the same
    hard edges before decimating."""
    mesh = _tessellated_box_with_continuous_uvs(with_normals)
    assert _hard_edge_length(mesh.positions, mesh.faces) == pytest.approx((12.0, 0.0), abs=1e-9)
    out, rep = preprocess_mesh(mesh, MeshConfig(decimate_to=200))
    assert out.num_faces <= 200 and rep["steps"]["decimate"]["uvs_kept"]
    assert out.num_faces >= 150  # the collapse did run: the split edges only pin the 12 box edges
    assert max_corner_angle_deg(out.positions, out.normals, out.faces) < 1.0
    world = out.original_positions()
    assert np.abs(np.abs(world).max(axis=1) - 0.5).max() < 1e-6
    length, off_edge = _hard_edge_length(world, out.faces)
    assert length == pytest.approx(12.0, abs=1e-6) and off_edge < 1e-6
    assert np.abs(out.uvs - _box_uv(world)).max() < 1e-6  # measured 2.4e-8 (3.8e-4 with optimal placement)


def test_refine_of_a_castex_asset_keeps_its_id(tmp_path):
    """castex writes asset.extras.asset_id; refining that GLB names the result after it, not after `asset.glb`."""
    from castex.export.glb import pack_glb
    from castex.names import source_asset_id

    doc = {"asset": {"version": "2.0", "generator": "castex", "extras": {"asset_id": "rock_07"}}}
    (tmp_path / "asset.glb").write_bytes(pack_glb(doc, b""))
    assert source_asset_id(tmp_path / "asset.glb") == "rock_07"
    (tmp_path / "other.glb").write_bytes(pack_glb({"asset": {"version": "2.0"}}, b""))
    assert source_asset_id(tmp_path / "other.glb") is None and source_asset_id(tmp_path / "none.obj") is None


def test_partial_uv_obj_is_decided_per_material(tmp_path):
    """#21: a material with UVs keeps them although another has none (was: every UV dropped, "0 of N faces")."""
    (tmp_path / "part.mtl").write_text("newmtl withuv\nKd 1 1 1\nnewmtl nouv\nKd 1 1 1\n")
    lines = ["mtllib part.mtl", "v 0 0 0", "v 1 0 0", "v 1 1 0", "v 0 1 0", "v 2 0 0", "v 2 1 0",
             "vt 0.1 0.1", "vt 0.9 0.1", "vt 0.9 0.9", "vt 0.1 0.9",
             "usemtl withuv", "f 1/1 2/2 3/3", "f 1/1 3/3 4/4", "usemtl nouv", "f 2 5 6", "f 2 6 3"]
    (tmp_path / "part.obj").write_text("\n".join(lines) + "\n")
    loaded = load_mesh(tmp_path / "part.obj")
    assert loaded.meta["uvs_partial"] and loaded.meta["uv_faces"] == 2
    assert any("only 2 of 4 faces have UVs" in w and "'nouv'" in w for w in loaded.meta["warnings"])
    mesh, _ = preprocess_mesh(loaded, MeshConfig())
    out, rep = unwrap_mesh(mesh, UnwrapConfig(mode="auto"), 64)
    by_name = {e["name"]: e for e in rep["materials"]}
    assert by_name["withuv"]["uv_source"] == "input"
    assert by_name["nouv"]["uv_source"] == "xatlas"
    assert by_name["nouv"]["why"] == ["no UVs on every face (0 of 2 faces have UVs)"]
    slot = loaded.meta["material_names"].index("withuv")
    kept = out.uvs[out.faces[out.face_materials == slot]]
    np.testing.assert_allclose(np.sort(kept.reshape(-1, 2), axis=0),
                               np.sort(np.array([[.1, .1], [.9, .1], [.9, .9], [.1, .1], [.9, .9], [.1, .9]]), axis=0))
    assert np.isfinite(out.uvs).all()
