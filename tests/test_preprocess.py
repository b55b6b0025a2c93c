"""Preprocess: clean-up, normalization, limits, and the load/preprocess/unwrap stage files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from castex.config import MeshConfig, UnwrapConfig
from castex.errors import InputError
from castex.mesh import MeshData
from castex.mesh.load import load_mesh
from castex.mesh.process import normalize_mesh, preprocess_mesh, topology_stats
from castex.stages import load as load_stage
from castex.stages import preprocess as preprocess_stage
from castex.stages import unwrap as unwrap_stage


def tetra(offset=(0.0, 0.0, 0.0), scale=1.0) -> tuple[np.ndarray, np.ndarray]:
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]) * scale + offset
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    return p, f


# --------------------------------------------------------------------------- normalize
def test_normalize_centres_scales_and_inverts():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(50, 3)) * [3, 1, 0.5] + [10, -4, 2]
    m = MeshData(positions=p, faces=rng.integers(0, 50, size=(30, 3)))
    n = normalize_mesh(m, 2.0)
    lo, hi = n.positions.min(0), n.positions.max(0)
    np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-12)
    assert (hi - lo).max() == pytest.approx(2.0)
    np.testing.assert_allclose(n.original_positions(), p, atol=1e-12)
    # normalizing again composes the inverse maps
    n2 = normalize_mesh(n, 0.5)
    np.testing.assert_allclose(n2.original_positions(), p, atol=1e-12)
    assert (n2.positions.max(0) - n2.positions.min(0)).max() == pytest.approx(0.5)


def test_normalize_zero_size_is_an_error():
    m = MeshData(positions=np.ones((3, 3)), faces=[[0, 1, 2]], meta={"source": "dot.obj"})
    with pytest.raises(InputError, match="zero size"):
        normalize_mesh(m)


# --------------------------------------------------------------------------- clean-up
def test_cleaning_keeps_order_and_drops_junk():
    p, f = tetra()
    # insert an unreferenced vertex at index 2 and shift the faces
    p2 = np.insert(p, 2, [[5, 5, 5]], axis=0)
    f2 = np.where(f >= 2, f + 1, f)
    faces = np.concatenate([f2, f2[:1], [[0, 0, 1]]])  # + a duplicate face + a null face
    m = MeshData(positions=p2, faces=faces, meta={"source": "t.obj"})
    out, rep = preprocess_mesh(m, MeshConfig(smooth_angle_deg=180))  # no normals: smooth everywhere
    assert out.num_faces == 4 and out.num_vertices == 4
    np.testing.assert_allclose(out.original_positions(), p, atol=1e-12)  # same order, junk vertex gone
    assert rep["steps"]["remove_duplicate_faces"]["faces_removed"] == 1
    assert rep["steps"]["remove_null_faces"]["faces_removed"] == 1
    assert rep["steps"]["remove_unreferenced_vertices"]["vertices_removed"] == 1
    assert not rep["vertex_order_kept"] and out.meta["preprocess"]["source_vertex"] == [0, 1, 3, 4]
    # normals: angle-weighted and outward for a closed tetrahedron
    centroid = out.positions.mean(0)
    assert (np.einsum("ij,ij->i", out.normals, out.positions - centroid) > 0).all()


def test_merge_close_vertices_without_uvs():
    p, f = tetra()
    # split vertex 0 into a twin 1e-9 away used by two of the faces
    p2 = np.concatenate([p, p[:1] + 1e-9])
    f2 = f.copy()
    f2[1, 0] = 4
    f2[2, 0] = 4
    m = MeshData(positions=p2, faces=f2)
    assert topology_stats(p2, f2)["boundary_edges"] > 0
    out, rep = preprocess_mesh(m, MeshConfig(merge_threshold=1e-6, smooth_angle_deg=180))
    assert out.num_vertices == 4 and topology_stats(out.positions, out.faces)["watertight"]
    out2, _ = preprocess_mesh(m, MeshConfig(merge_close_vertices=False, smooth_angle_deg=180))
    assert out2.num_vertices == 5


def test_merging_with_uvs_never_crosses_seams():
    p, f = tetra()
    # vertex 4: same position as 0, different uv (a seam) ; vertex 5: same position and uv as 1
    p2 = np.concatenate([p, p[[0, 1]]])
    uv = np.array([[0, 0], [1, 0], [0, 1], [1, 1], [0.5, 0.5], [1, 0]], float)
    f2 = f.copy()
    f2[1] = [4, 5, 3]
    m = MeshData(positions=p2, faces=f2, uvs=uv)
    out, rep = preprocess_mesh(m, MeshConfig(smooth_angle_deg=180))
    assert out.num_vertices == 5  # only the exact (position, uv) duplicate merged
    assert rep["steps"]["merge_equal_position_and_uv"]["vertices_removed"] == 1
    np.testing.assert_array_equal(out.uvs, uv[[0, 1, 2, 3, 4]])
    np.testing.assert_array_equal(out.uvs[out.faces], uv[f2])  # every corner keeps its uv


def test_decimation_to_a_face_budget(spot_obj):
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=4)  # 5120 faces
    out, rep = preprocess_mesh(MeshData(positions=s.vertices, faces=s.faces), MeshConfig(decimate_to=500))
    assert 400 <= out.num_faces <= 500 and rep["steps"]["decimate"]["faces_after"] == out.num_faces
    assert topology_stats(out.positions, out.faces)["genus"] == 0
    spot, rep_s = preprocess_mesh(load_mesh(spot_obj), MeshConfig(decimate_to=2000))
    assert spot.num_faces <= 2000 and spot.uvs is not None and rep_s["steps"]["decimate"]["uvs_kept"]
    assert np.isfinite(spot.uvs).all() and not rep_s["vertex_order_kept"]
    # texture-aware collapse keeps the layout: (nearly) no overlap, nearly the same coverage, same topology.
    # Measured overlap 2.3e-5 of the covered texels (a few texels; MeshLab's collapse does not test UV folds).
    # The earlier optimal placement happened to give 0 here but 1.1 % at 800 faces, where this one gives 0.14 %.
    from castex.mesh.unwrap import uv_stats

    before, after = uv_stats(load_mesh(spot_obj).uvs, load_mesh(spot_obj).faces), uv_stats(spot.uvs, spot.faces)
    assert after["overlap"] < 1e-4 and abs(after["coverage"] - before["coverage"]) < 0.03
    assert topology_stats(spot.positions, spot.faces)["genus"] == 0


def test_face_ceiling_suggests_decimation(spot_obj):
    m = load_mesh(spot_obj)
    with pytest.raises(InputError) as info:
        preprocess_mesh(m, MeshConfig(max_faces=1000))
    msg = str(info.value)
    assert str(spot_obj) in msg and "5856 faces" in msg and "--set mesh.decimate_to=1000" in msg
    out, _ = preprocess_mesh(m, MeshConfig(max_faces=1000, decimate_to=1000))
    assert out.num_faces <= 1000


def test_zero_faces_after_cleaning():
    m = MeshData(positions=np.eye(3), faces=[[0, 0, 1], [1, 2, 2], [0, 0, 1]], meta={"source": "junk.obj"})
    with pytest.raises(InputError) as info:
        preprocess_mesh(m, MeshConfig())
    assert "junk.obj" in str(info.value) and "no faces left after cleaning" in str(info.value)


def test_non_manifold_repair():
    # three triangles on one edge (a "book" with three pages)
    p = np.array([[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [-1, -1, 0]], float)
    f = np.array([[0, 1, 2], [0, 1, 3], [0, 1, 4]])
    assert topology_stats(p, f)["non_manifold_edges"] == 1
    out, rep = preprocess_mesh(MeshData(positions=p, faces=f), MeshConfig(repair_non_manifold=True))
    assert topology_stats(out.positions, out.faces)["non_manifold_edges"] == 0
    assert "repair_non_manifold_edges" in rep["steps"]


# --------------------------------------------------------------------------- stage files
def test_stages_write_files_and_reports(tmp_path, spot_obj):
    a = load_stage.run(spot_obj, tmp_path)
    b = preprocess_stage.run(a["mesh"], MeshConfig(), tmp_path)
    c = unwrap_stage.run(b["mesh"], UnwrapConfig(), 256, tmp_path)
    for d, stem in ((a, "loaded"), (b, "normalized"), (c, "uv")):
        assert d["mesh"] == tmp_path / "mesh" / f"{stem}.npz" and d["report"] == tmp_path / "mesh" / f"{stem}.json"
    rep = json.loads(c["report"].read_text())
    assert rep["stage"] == "unwrap" and rep["report"]["uv_source"] == "input"
    from castex.io import sha256_file

    assert rep["outputs"]["mesh"]["sha256"] == sha256_file(c["mesh"])
    assert rep["inputs"]["normalized"]["sha256"] == sha256_file(b["mesh"])
    uv = MeshData.load(c["mesh"])
    loaded = MeshData.load(a["mesh"])
    np.testing.assert_array_equal(uv.uvs, loaded.uvs)
    np.testing.assert_allclose(uv.original_positions(), loaded.positions, atol=1e-12)
    assert uv.tangents.shape == (uv.num_vertices, 4)
    norm_rep = json.loads(b["report"].read_text())
    np.testing.assert_allclose(np.array(norm_rep["report"]["to_original"]), uv.to_original)
    assert json.loads(a["report"].read_text())["report"]["genus"] == 0
    assert not list((tmp_path / "mesh").glob(".*tmp*"))  # no temporaries left behind


def test_failed_stage_leaves_no_done_marker(tmp_path, spot_obj):
    a = load_stage.run(spot_obj, tmp_path)
    b = preprocess_stage.run(a["mesh"], MeshConfig(), tmp_path)
    assert b["report"].exists()
    with pytest.raises(InputError, match="mesh.decimate_to"):
        preprocess_stage.run(a["mesh"], MeshConfig(max_faces=100), tmp_path)
    assert not b["report"].exists()  # the stale report of the earlier success is gone
    with pytest.raises(InputError):
        load_stage.run(tmp_path / "missing.obj", tmp_path / "other")
    assert not (tmp_path / "other" / "mesh" / "loaded.json").exists()
    with pytest.raises(InputError, match="run the load stage first"):
        preprocess_stage.run(tmp_path / "nope.npz", MeshConfig(), tmp_path / "third")
