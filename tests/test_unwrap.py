"""UV rasterization, overlap, tangents and the unwrap stage, against closed-form answers."""

from __future__ import annotations

import json
import time
import tracemalloc

import numpy as np
import pytest

from castex.config import MeshConfig, UnwrapConfig
from castex.errors import InputError
from castex.mesh import MeshData
from castex.mesh.load import load_mesh
from castex.mesh.process import preprocess_mesh, vertex_normals
from castex.mesh.unwrap import (compute_tangents, rasterize_uv, unwrap_mesh, uv_coverage_counts, uv_overlap,
                           xatlas_unwrap)

SQUARE_UV = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
SQUARE_F = np.array([[0, 1, 2], [0, 2, 3]])


def square(x0, y0, s):
    return np.array([[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]], float)


# --------------------------------------------------------------------------- rasterize
@pytest.mark.parametrize("size", [7, 8, 64])
def test_two_triangles_tile_the_square_exactly_once(size):
    counts = uv_coverage_counts(SQUARE_UV, SQUARE_F, size)
    assert (counts == 1).all()  # the shared diagonal is not double-counted, nothing is missed
    ids = rasterize_uv(SQUARE_UV, SQUARE_F, size)
    assert ids.dtype == np.int64 and set(np.unique(ids)) == {0, 1}


def test_row_zero_is_top():
    # the triangle (0,1),(0,0.5),(0.5,1) lies in the top-left corner of the image
    uv = np.array([[0, 1], [0, 0.5], [0.5, 1.0]])
    ids = rasterize_uv(uv, np.array([[0, 1, 2]]), 16)
    rows, cols = np.nonzero(ids == 0)
    assert rows.max() < 8 and cols.max() < 8 and ids[0, 0] == 0
    assert (ids[8:] == -1).all() and (ids[:, 8:] == -1).all()
    # a right triangle with legs of 8 texels covers 8*7/2 + (its 8 hypotenuse centres, top-left rule) texels
    assert 28 <= (ids == 0).sum() <= 36


def test_mirrored_triangles_rasterize_too():
    uv = SQUARE_UV.copy()
    uv[:, 0] = 1 - uv[:, 0]  # clockwise in UV space
    assert (uv_coverage_counts(uv, SQUARE_F, 16) == 1).all()


def test_random_triangles_match_a_brute_force_point_test():
    """Independent check: barycentric inside-test of every texel centre against every triangle."""
    rng = np.random.default_rng(3)
    size = 48
    uv = rng.uniform(-0.2, 1.2, size=(60, 2))  # some corners outside the square
    faces = rng.integers(0, 60, size=(40, 3))
    counts = uv_coverage_counts(uv, faces, size)
    c = (np.arange(size) + 0.5) / size
    cu, cv = np.meshgrid(c, 1 - c)  # row 0 = top = v near 1
    expect = np.zeros((size, size), int)
    for a, b, d in uv[faces]:
        m = np.array([[b[0] - a[0], d[0] - a[0]], [b[1] - a[1], d[1] - a[1]]])
        if abs(np.linalg.det(m)) < 1e-12:
            continue
        s, t = np.linalg.solve(m, np.stack([cu.ravel() - a[0], cv.ravel() - a[1]]))
        expect += ((s > 0) & (t > 0) & (s + t < 1)).reshape(size, size)
    np.testing.assert_array_equal(counts, expect)  # random floats: no centre lies exactly on an edge


def test_overlap_closed_form():
    # two axis-aligned squares of side 1/2 offset by 1/4: intersection 1/16, union 7/16 → 1/7
    uv = np.concatenate([square(0, 0, 0.5), square(0.25, 0.25, 0.5)])
    f = np.concatenate([SQUARE_F, SQUARE_F + 4])
    assert uv_overlap(uv, f, 64) == pytest.approx(1 / 7, abs=1e-12)
    assert uv_overlap(SQUARE_UV, np.concatenate([SQUARE_F, SQUARE_F]), 32) == 1.0
    assert uv_overlap(SQUARE_UV, SQUARE_F, 32) == 0.0


def test_outside_unit_square_is_clipped():
    uv = square(0.5, 0.5, 1.0)  # three quarters outside
    counts = uv_coverage_counts(uv, SQUARE_F, 32)
    assert counts.sum() == 16 * 16 and counts[:16, 16:].min() == 1  # top-right quadrant


# --------------------------------------------------------------------------- tangents
def uv_sphere(n_lat=24, n_lon=48):
    """Lat-long sphere, +Y up, u = longitude/2π, v = 1 − colatitude/π; seam and poles split."""
    th = np.linspace(0, np.pi, n_lat + 1)
    ph = np.linspace(0, 2 * np.pi, n_lon + 1)
    T, P = np.meshgrid(th, ph, indexing="ij")
    pos = np.stack([np.sin(T) * np.sin(P), np.cos(T), np.sin(T) * np.cos(P)], -1)
    pos[:, -1] = pos[:, 0]  # seam copies bit-identical, as in a file
    pos[0], pos[-1] = pos[0, 0], pos[-1, 0]  # one pole position each
    pos = pos.reshape(-1, 3)
    uv = np.stack([P / (2 * np.pi), 1 - T / np.pi], -1).reshape(-1, 2)
    idx = np.arange((n_lat + 1) * (n_lon + 1)).reshape(n_lat + 1, n_lon + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    tri = pos[faces]
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return pos, faces[area > 1e-12], uv, T.reshape(-1), P.reshape(-1)


def test_tangents_on_a_plane_and_its_mirror():
    p = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    n = vertex_normals(p, SQUARE_F)
    np.testing.assert_allclose(n, [[0, 0, 1]] * 4)
    np.testing.assert_allclose(compute_tangents(p, SQUARE_F, SQUARE_UV, n), [[1, 0, 0, 1]] * 4, atol=1e-12)
    mirrored = SQUARE_UV * [-1, 1] + [1, 0]  # u runs along −x: tangent −x, bitangent still +y → w = −1
    t = compute_tangents(p, SQUARE_F, mirrored, n)
    np.testing.assert_allclose(t, [[-1, 0, 0, -1]] * 4, atol=1e-12)
    bitangent = t[:, 3:] * np.cross(n, t[:, :3])
    np.testing.assert_allclose(bitangent, [[0, 1, 0]] * 4, atol=1e-12)


def test_tangents_on_a_sphere_follow_dp_du():
    pos, faces, uv, T, P = uv_sphere()
    n = vertex_normals(pos, faces)
    t = compute_tangents(pos, faces, uv, n)
    away = (T > 0.3) & (T < np.pi - 0.3)  # the parametrisation is singular at the poles
    # ∂P/∂φ ∝ (cos φ, 0, −sin φ); ∂P/∂v = −π ∂P/∂θ ∝ −(cos θ sin φ, −sin θ, cos θ cos φ)
    dpdu = np.stack([np.cos(P), np.zeros_like(P), -np.sin(P)], -1)
    dpdv = -np.stack([np.cos(T) * np.sin(P), -np.sin(T), np.cos(T) * np.cos(P)], -1)
    err = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", t[:, :3], dpdu), -1, 1)))
    seam = (P == 0) | (P == P.max())
    assert err[away & ~seam].max() < 1e-4  # symmetric neighbourhood: exact
    # a seam copy sees faces on one side only (MikkTSpace too: its u differs from its twin's),
    # so its tangent is that of the adjacent chord: off by at most half a 7.5° step
    assert err[away & seam].max() < 3.75
    np.testing.assert_allclose(np.linalg.norm(t[:, :3], axis=1), 1.0, atol=1e-12)
    assert np.abs(np.einsum("ij,ij->i", t[:, :3], n)).max() < 1e-9
    b = t[:, 3:] * np.cross(n, t[:, :3])
    assert (np.einsum("ij,ij->i", b[away], dpdv[away]) > 0).all()  # handedness: bitangent along +v


def test_vertex_normals_on_a_sphere_are_radial():
    pos, faces, uv, T, P = uv_sphere(32, 64)
    used = np.unique(faces)
    n = vertex_normals(pos, faces)
    cos = np.einsum("ij,ij->i", n[used], pos[used])
    assert cos.min() > np.cos(np.radians(1))  # seam copies (φ = 0 and 2π) included: welded
    seam = (P == 0) & (T > 0) & (T < np.pi)
    np.testing.assert_allclose(n[seam], n[np.nonzero(seam)[0] + 64], atol=1e-12)  # φ = 2π copy
    unwelded = vertex_normals(pos, faces, weld=False)
    assert np.einsum("ij,ij->i", unwelded[seam], pos[seam]).min() < np.cos(np.radians(1))  # one-sided at the seam


def test_vertex_normals_are_angle_weighted():
    # a vertex at a cube corner: three faces, one of them split into 4 triangles; the
    # angle-weighted normal is still the diagonal (1,1,1)/√3, an area/count weighting is not
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0], [1, 1, 0]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2]])  # three quarter planes, outward −x, −y, −z
    f_split = np.array([[0, 2, 4], [0, 4, 1], [0, 1, 3], [0, 3, 2]])
    n1 = vertex_normals(p, f)[0]
    n2 = vertex_normals(p, f_split)[0]
    np.testing.assert_allclose(n1, -np.ones(3) / np.sqrt(3), atol=1e-12)
    np.testing.assert_allclose(n2, n1, atol=1e-12)


# --------------------------------------------------------------------------- xatlas
def icosphere_mesh(subdiv=2) -> MeshData:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=subdiv)
    return MeshData(positions=s.vertices, faces=s.faces, normals=s.vertex_normals, meta={"source": "icosphere"})


def test_xatlas_unwrap_small_sphere():
    m = icosphere_mesh(2)
    res = xatlas_unwrap(m.positions, m.faces, m.normals, texture_size=256)
    assert res["faces"].shape == m.faces.shape and res["atlas_size"] == [256, 256] and res["atlases"] == 1
    # each output vertex is an input vertex (seams duplicate), faces keep their corners
    np.testing.assert_array_equal(m.positions[res["vmapping"]][res["faces"]], m.positions[m.faces])
    assert res["uvs"].min() >= 0 and res["uvs"].max() <= 1
    assert uv_overlap(res["uvs"], res["faces"], 256) < 0.01
    assert 0.2 < res["utilization"] <= 1 and res["charts"] >= 1 and res["padding"] == 2


def _uv_mesh_from(m: MeshData, uvs: np.ndarray, **meta) -> MeshData:
    return MeshData(positions=m.positions, faces=m.faces, uvs=uvs, normals=m.normals,
                    meta={"source": "test", **meta})


def test_auto_rejects_overlapping_uvs():
    s = icosphere_mesh(1)
    # every triangle (own vertices) mapped onto the same UV triangle: 100% overlap
    m = MeshData(positions=s.positions[s.faces].reshape(-1, 3), faces=np.arange(3 * s.num_faces).reshape(-1, 3))
    uv = np.tile([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]], (s.num_faces, 1))
    out, rep = unwrap_mesh(_uv_mesh_from(m, uv), UnwrapConfig(mode="auto"), 128)
    assert rep["uv_source"] == "xatlas" and any("overlap" in r for r in rep["reason_for_xatlas"])
    assert uv_overlap(out.uvs, out.faces, 128) < 0.01
    # keep mode keeps them anyway, with a warning
    kept, rep_k = unwrap_mesh(_uv_mesh_from(m, uv), UnwrapConfig(mode="keep"), 128)
    np.testing.assert_array_equal(kept.uvs, uv)
    assert any("overlap" in w for w in rep_k["warnings"])


def test_keep_without_uvs_is_an_error():
    with pytest.raises(InputError, match="no usable UVs"):
        unwrap_mesh(icosphere_mesh(1), UnwrapConfig(mode="keep"), 128)


def test_xatlas_mode_replaces_good_uvs(spot_obj):
    m, _ = preprocess_mesh(load_mesh(spot_obj), MeshConfig())
    out, rep = unwrap_mesh(m, UnwrapConfig(mode="xatlas"), 256)
    assert rep["uv_source"] == "xatlas" and out.textures == {}
    assert any("dropped" in w for w in rep["warnings"])


def test_several_materials_are_merged_into_one_atlas():
    m = icosphere_mesh(1)
    uv = np.random.default_rng(0).random((m.num_vertices, 2))
    mesh = _uv_mesh_from(m, uv, material_names=["red", "blue"])
    out, rep = unwrap_mesh(mesh, UnwrapConfig(mode="auto"), 128)
    assert rep["uv_source"] == "xatlas" and rep["merged_materials"] == ["red", "blue"]
    assert any("2 materials merged into one UV atlas" in w for w in rep["warnings"])


# --------------------------------------------------------------------------- acceptance on real assets
def test_spot_keeps_its_uvs(spot_obj):
    loaded = load_mesh(spot_obj)
    norm, _ = preprocess_mesh(loaded, MeshConfig())
    out, rep = unwrap_mesh(norm, UnwrapConfig(mode="auto"), 1024)
    assert rep["uv_source"] == "input" and rep["vertex_count_kept"]
    assert out.num_vertices == loaded.num_vertices == 3225
    np.testing.assert_array_equal(out.uvs, loaded.uvs)
    np.testing.assert_array_equal(out.faces, loaded.faces)
    np.testing.assert_allclose(out.original_positions(), loaded.positions, atol=1e-12)
    assert out.tangents.shape == (3225, 4) and set(np.unique(out.tangents[:, 3])) <= {-1.0, 1.0}


def test_bob_genus_one_passes(bob_obj):
    loaded = load_mesh(bob_obj)
    norm, _ = preprocess_mesh(loaded, MeshConfig())
    out, rep = unwrap_mesh(norm, UnwrapConfig(mode="auto"), 1024)
    assert rep["uv_source"] == "input" and out.num_vertices == 5647
    np.testing.assert_array_equal(out.uvs, loaded.uvs)


@pytest.fixture(scope="session")
def blub_unwrapped(blub_obj):
    norm, _ = preprocess_mesh(load_mesh(blub_obj), MeshConfig())
    tracemalloc.start()
    t0 = time.perf_counter()
    out, rep = unwrap_mesh(norm, UnwrapConfig(mode="auto"), 1024)
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return norm, out, rep, seconds, peak


def test_blub_gets_xatlas_uvs_on_every_face(blub_unwrapped, capsys):
    norm, out, rep, seconds, peak = blub_unwrapped
    assert rep["uv_source"] == "xatlas"
    assert out.num_faces == norm.num_faces == 14208
    assert np.isfinite(out.uvs).all() and out.uvs.min() >= 0 and out.uvs.max() <= 1
    tri = out.uvs[out.faces]
    d1, d2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    uv_area = 0.5 * np.abs(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    assert (uv_area > 0).all()  # every face has a real UV triangle
    overlap = uv_overlap(out.uvs, out.faces, 1024)
    assert overlap < 0.01
    assert 0.3 < rep["utilization"] <= 1.0 and rep["xatlas"]["charts"] > 1
    assert rep["xatlas"]["atlas_size"] == [1024, 1024]
    with capsys.disabled():
        print(f"\n[blub unwrap] {seconds:.2f} s total (xatlas {rep['xatlas']['seconds']:.2f} s), "
              f"python-heap peak {peak / 2**20:.1f} MiB, overlap {overlap:.4%}, "
              f"utilization {rep['utilization']:.3f}, charts {rep['xatlas']['charts']}")
    json.dumps(rep)


def test_nan_uvs_from_a_file_fall_back_to_xatlas(tmp_path):
    p = tmp_path / "nanuv.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 0.5 1\nvt 0 0\nvt 1 0\nvt nan 1\nvt 0 1\nvt 0.5 0.5\n"
                 "f 1/1 2/2 5/5\nf 2/2 3/3 5/5\nf 3/3 4/4 5/5\nf 4/4 1/1 5/5\n")
    norm, rep = preprocess_mesh(load_mesh(p), MeshConfig())
    assert norm.uvs is None and any("NaN/inf" in w for w in rep["warnings"])
    out, urep = unwrap_mesh(norm, UnwrapConfig(mode="auto"), 64)
    assert urep["uv_source"] == "xatlas" and "NaN/inf" in urep["reason_for_xatlas"][0]
    assert np.isfinite(out.uvs).all()
    with pytest.raises(InputError, match="NaN/inf"):
        unwrap_mesh(norm, UnwrapConfig(mode="keep"), 64)


def test_two_material_obj_end_to_end_merged(tmp_path):
    """A cube whose halves use two materials with overlapping UV sets, unwrap.merge_materials → one xatlas
    atlas (the default, one set per material: tests/test_multi_material.py)."""
    (tmp_path / "two.mtl").write_text("newmtl a\nKd 1 0 0\nnewmtl b\nKd 0 1 0\n")
    import trimesh

    box = trimesh.creation.box()
    lines = ["mtllib two.mtl"] + [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines += ["vt 0 0", "vt 1 0", "vt 0 1"]
    for i, f in enumerate(box.faces):
        if i in (0, 6):
            lines.append("usemtl " + ("a" if i == 0 else "b"))
        lines.append("f " + " ".join(f"{v + 1}/{k + 1}" for k, v in enumerate(f)))
    p = tmp_path / "two.obj"
    p.write_text("\n".join(lines) + "\n")
    loaded = load_mesh(p)
    assert sorted(loaded.meta["material_names"]) == ["a", "b"]
    norm, _ = preprocess_mesh(loaded, MeshConfig())
    out, rep = unwrap_mesh(norm, UnwrapConfig(mode="auto", merge_materials=True), 128)
    assert out.face_materials is None and out.num_materials == 1
    assert rep["uv_source"] == "xatlas" and sorted(rep["merged_materials"]) == ["a", "b"]
    assert any("merged into one UV atlas" in w for w in rep["warnings"])
    assert out.num_faces == 12 and uv_overlap(out.uvs, out.faces, 128) < 0.01


# --------------------------------------------------------------------------- independent reference: Blender
BLENDER_TANGENTS = '''
import sys, numpy as np, bpy
d = np.load(sys.argv[1])
me = bpy.data.meshes.new("m")
me.from_pydata(d["positions"].tolist(), [], d["faces"].tolist())
me.update()
me.shade_smooth()  # corner normals = Blender's angle-weighted vertex normals
uv = me.uv_layers.new(name="UV")
uv.data.foreach_set("uv", d["corner_uv"].astype(np.float32).ravel())
me.calc_tangents(uvmap="UV")  # Blender's MikkTSpace
n = len(me.loops)
t = np.zeros(n * 3, np.float32); me.loops.foreach_get("tangent", t)
s = np.zeros(n, np.float32); me.loops.foreach_get("bitangent_sign", s)
nr = np.zeros(n * 3, np.float32); me.loops.foreach_get("normal", nr)
lv = np.zeros(n, np.int64); me.loops.foreach_get("vertex_index", lv)
np.savez(sys.argv[2], loop_vertex=lv, tangent=t.reshape(-1, 3), sign=s, normal=nr.reshape(-1, 3))
'''


def test_tangents_match_blenders_mikktspace(bpy_python, spot_obj, tmp_path):
    """Blender's calc_tangents is MikkTSpace: per corner, ours must agree (float32 precision).

    Blender gets the surface with seam copies welded (its vertices are positions; UVs
    live on corners), so its smooth vertex normals are the same angle-weighted normals
    and MikkTSpace splits at UV seams exactly where castex's vertices are split.
    """
    import subprocess

    from castex.mesh.process import vertex_normals, weld_by_position

    m, _ = preprocess_mesh(load_mesh(spot_obj), MeshConfig())
    m.normals = vertex_normals(m.positions, m.faces)  # Blender's smooth normals (the file's vn are kept otherwise)
    upos, ufaces = weld_by_position(m.positions, m.faces)
    (tmp_path / "tangents.py").write_text(BLENDER_TANGENTS)
    np.savez(tmp_path / "in.npz", positions=upos, faces=ufaces, corner_uv=m.uvs[m.faces].reshape(-1, 2))
    proc = subprocess.run([str(bpy_python), str(tmp_path / "tangents.py"), str(tmp_path / "in.npz"),
                           str(tmp_path / "out.npz")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    ref = np.load(tmp_path / "out.npz")
    np.testing.assert_array_equal(ref["loop_vertex"].reshape(-1, 3), ufaces)  # corners in our face order
    corner = m.faces.reshape(-1)
    cos_n = np.einsum("ij,ij->i", ref["normal"], m.normals[corner])
    assert cos_n.min() > np.cos(np.radians(0.1))  # same normals
    ours = compute_tangents(m.positions, m.faces, m.uvs, m.normals)
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", ref["tangent"], ours[corner, :3]), -1, 1)))
    agree = (ang < 0.1) & (ref["sign"] == ours[corner, 3])
    # MikkTSpace gives one vertex several tangents where (a) its UV triangles have both
    # orientations (mirrored UVs) or (b) its faces do not form one edge-connected fan
    # (UV triangles touching only at that corner). castex keeps the vertex (fixed
    # topology, one tangent per vertex), so only corners of such vertices may differ.
    f = m.faces
    tuv = m.uvs[f]
    d1, d2 = tuv[:, 1] - tuv[:, 0], tuv[:, 2] - tuv[:, 0]
    orient = np.sign(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0])
    pos_seen = np.zeros(m.num_vertices, bool)
    neg_seen = np.zeros(m.num_vertices, bool)
    np.logical_or.at(pos_seen, corner, np.repeat(orient > 0, 3))
    np.logical_or.at(neg_seen, corner, np.repeat(orient < 0, 3))
    faces_at = np.bincount(corner, minlength=m.num_vertices)
    spokes = np.concatenate([f[:, [0, 1]], f[:, [1, 0]], f[:, [1, 2]], f[:, [2, 1]], f[:, [2, 0]], f[:, [0, 2]]])
    keys, counts = np.unique(spokes, axis=0, return_counts=True)  # (v, w): faces at v sharing edge v-w
    shared_at = np.bincount(keys[counts == 2, 0], minlength=m.num_vertices)
    fans = np.maximum(faces_at - shared_at, 1)  # connected fans around a manifold vertex
    splits = (pos_seen & neg_seen) | (fans > 1)
    special = splits[corner]
    assert special.sum() < 0.005 * len(corner)
    assert agree[~special].all(), f"max deviation {ang[~special].max():.3f} deg"
    assert agree.mean() > 0.998
