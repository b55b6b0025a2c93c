"""GLB and OBJ export: Khronos validator, trimesh and Blender read back what we wrote.

Known answers: the input mesh file itself (vertex count, UVs, bounding box in the
artist's coordinates), the IEC 61966-2-1 sRGB curve written out here in numpy
(independent of castex.render.encoding), the glTF spec's channel layout, and two
independent readers (trimesh, Blender's glTF importer) plus the Khronos validator.
"""

from __future__ import annotations

import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from castex.config import ExportConfig
from castex.export import glb as glb_mod
from castex.mesh import MeshData
from castex.mesh.load import load_mesh
from castex.stages import export as export_stage
from castex.mesh.unwrap import rasterize_uv

from conftest import make_test_maps


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 (independent re-statement for the tests)."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def q8(x: np.ndarray) -> np.ndarray:
    return np.rint(np.clip(x, 0, 1) * 255).astype(np.int64)


def load_glb_trimesh(path: Path):
    import trimesh

    return trimesh.load(path, force="mesh", process=False)


def glb_images(path: Path) -> dict[str, np.ndarray]:
    """Embedded images by name, decoded with PIL straight from the GLB's binary chunk."""
    raw = path.read_bytes()
    doc = glb_mod.read_glb_json(path)
    jlen = int.from_bytes(raw[12:16], "little")
    bin0 = 20 + jlen + 8
    out = {}
    for img in doc["images"]:
        view = doc["bufferViews"][img["bufferView"]]
        blob = raw[bin0 + view["byteOffset"]: bin0 + view["byteOffset"] + view["byteLength"]]
        out[img["name"]] = np.asarray(Image.open(io.BytesIO(blob)))
    return out


def glb_accessor(path: Path, name: str) -> np.ndarray:
    raw = path.read_bytes()
    doc = glb_mod.read_glb_json(path)
    jlen = int.from_bytes(raw[12:16], "little")
    bin0 = 20 + jlen + 8
    prim = doc["meshes"][0]["primitives"][0]
    acc = doc["accessors"][prim["indices"] if name == "indices" else prim["attributes"][name]]
    view = doc["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}[acc["type"]]
    dtype = {5126: np.float32, 5125: np.uint32}[acc["componentType"]]
    arr = np.frombuffer(raw, dtype=dtype, count=acc["count"] * width, offset=bin0 + view["byteOffset"])
    return arr.reshape(acc["count"], width) if width > 1 else arr


def inside_mask(run: dict) -> np.ndarray:
    mesh = MeshData.load(run["uv_mesh"])
    return rasterize_uv(mesh.uvs, mesh.faces, run["maps"].size[0]) >= 0


def uv_sphere_band(nu: int, nv: int) -> MeshData:
    """A unit sphere without its polar caps (latitudes ±80°), seam duplicated, outward CCW faces."""
    u, v = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0.06, 0.94, nv + 1))
    theta, phi = u.ravel() * 2 * np.pi, (v.ravel() - 0.5) * np.pi
    pos = np.stack([np.cos(phi) * np.sin(theta), np.sin(phi), np.cos(phi) * np.cos(theta)], 1)
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nv + 1, nu + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    fn = np.cross(pos[faces[:, 1]] - pos[faces[:, 0]], pos[faces[:, 2]] - pos[faces[:, 0]])
    inward = np.sum(fn * pos[faces].mean(1), axis=1) < 0
    faces[inward] = faces[inward][:, ::-1]
    return MeshData(pos, faces, uvs=np.stack([u.ravel(), v.ravel()], 1), normals=pos.copy())


# ----------------------------------------------------------------- variants
@pytest.fixture(scope="session")
def variant_runs(export_runs, tmp_path_factory) -> dict:
    """Spot again with 16-bit maps, the unreal profile (DirectX normals), EXR and a 512² resample; and a mirrored,
    stretched sphere."""
    spot = export_runs["spot"]
    out16 = tmp_path_factory.mktemp("export-spot16")
    cfg = ExportConfig(bit_depth=16, profile="unreal", exr=True, size=512,
                       contact_sheet=False, turntable=False)
    res16 = export_stage.run(spot["uv_mesh"], spot["run"] / "stage_1" / "maps.pt", cfg, out16, metadata={"seed": 1})

    # a UV sphere whose to_original mirrors x and stretches y: normals/tangents must follow
    mesh = uv_sphere_band(24, 12)
    from castex.mesh.unwrap import compute_tangents

    mesh.tangents = compute_tangents(mesh.positions, mesh.faces, mesh.uvs, mesh.normals)
    mesh.to_original = np.array([[-2.0, 0, 0, 1.0], [0, 3.0, 0, -2.0], [0, 0, 0.5, 0.25], [0, 0, 0, 1]])
    mdir = tmp_path_factory.mktemp("export-mirror")
    mesh.save(mdir / "uv.npz")
    make_test_maps(64).save(mdir / "maps.pt")
    resm = export_stage.run(mdir / "uv.npz", mdir / "maps.pt", ExportConfig(contact_sheet=False, turntable=False),
                            mdir / "out", metadata={})
    # no normals, no tangents (computed at export) and one degenerate triangle (zero area, zero UV area)
    bare = uv_sphere_band(8, 4)
    pos = np.concatenate([bare.positions, [[2.0, 0, 0], [2.0, 0, 0], [2.0, 0, 0]]])
    uvs = np.concatenate([bare.uvs, [[0.5, 0.5], [0.5, 0.5], [0.5, 0.5]]])
    faces = np.concatenate([bare.faces, [[len(pos) - 3, len(pos) - 2, len(pos) - 1]]])
    bdir = tmp_path_factory.mktemp("export-bare")
    MeshData(pos, faces, uvs=uvs).save(bdir / "uv.npz")
    make_test_maps(32).save(bdir / "maps.pt")
    resb = export_stage.run(bdir / "uv.npz", bdir / "maps.pt",
                            ExportConfig(formats=["glb"], contact_sheet=False, turntable=False), bdir / "out", metadata={})
    return {"spot16": {"dir": out16, "outputs": res16, "cfg": cfg},
            "mirror": {"dir": mdir / "out", "outputs": resm, "mesh": mesh},
            "bare": {"dir": bdir / "out", "outputs": resb}}


def test_every_glb_passes_the_khronos_validator(export_runs, variant_runs, gltf_validate):
    glbs = [export_runs["spot"]["outputs"]["glb"], export_runs["blub"]["outputs"]["glb"],
            variant_runs["spot16"]["outputs"]["glb"], variant_runs["mirror"]["outputs"]["glb"],
            variant_runs["bare"]["outputs"]["glb"]]
    reports = gltf_validate(*glbs)
    assert len(reports) == 5
    for rep in reports:
        assert rep["numErrors"] == 0 and rep["numWarnings"] == 0, json.dumps(rep["messages"], indent=1)[:3000]


def test_glb_json_layout(export_runs):
    doc = glb_mod.read_glb_json(export_runs["spot"]["outputs"]["glb"])
    prim = doc["meshes"][0]["primitives"][0]
    assert set(prim["attributes"]) == {"POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"}
    mat = doc["materials"][0]
    pbr = mat["pbrMetallicRoughness"]
    names = [doc["images"][doc["textures"][i]["source"]]["name"] for i in
             (pbr["baseColorTexture"]["index"], pbr["metallicRoughnessTexture"]["index"], mat["normalTexture"]["index"])]
    assert names == ["T_spot_BaseColor", "T_spot_ORM", "T_spot_Normal"]
    assert doc["nodes"][0]["name"] == "spot" and doc["meshes"][0]["name"] == "SM_spot"
    assert [m["name"] for m in doc["materials"]] == ["initialShadingGroup"]  # the OBJ's own usemtl name (#21)
    assert doc["samplers"] == [{"magFilter": 9729, "minFilter": 9987, "wrapS": 10497, "wrapT": 10497}]
    extras = doc["asset"]["extras"]
    assert extras["prompt"] == "a spot" and extras["seed"] == 7
    assert extras["generator"].startswith("castex ") and extras["castex_version"]
    assert doc["asset"]["generator"] == extras["generator"]


@pytest.mark.parametrize("name", ["spot", "blub"])
def test_trimesh_reload_counts_and_original_bbox(export_runs, name):
    run = export_runs[name]
    original = load_mesh(run["source"])  # the artist's file, its own coordinates
    uv = MeshData.load(run["uv_mesh"])
    tm = load_glb_trimesh(run["outputs"]["glb"])
    assert len(tm.vertices) == uv.num_vertices and len(tm.faces) == uv.num_faces
    lo, hi = original.positions.min(0), original.positions.max(0)
    extent = float((hi - lo).max())
    assert np.abs(np.asarray(tm.bounds[0]) - lo).max() <= 1e-5 * extent
    assert np.abs(np.asarray(tm.bounds[1]) - hi).max() <= 1e-5 * extent


def test_spot_keeps_vertex_order_uvs_and_faces(export_runs):
    run = export_runs["spot"]
    original = load_mesh(run["source"])
    assert original.num_vertices == 3225  # 3225 distinct v/vt pairs of spot.obj (2930 v lines)
    path = run["outputs"]["glb"]
    pos = glb_accessor(path, "POSITION").astype(np.float64)
    uv = glb_accessor(path, "TEXCOORD_0").astype(np.float64)
    idx = glb_accessor(path, "indices").reshape(-1, 3)
    assert len(pos) == original.num_vertices
    ext = np.ptp(original.positions, axis=0).max()
    assert np.abs(pos - original.positions).max() <= 1e-5 * ext
    flipped = np.stack([uv[:, 0], 1.0 - uv[:, 1]], 1)  # glTF top-left -> OBJ bottom-left
    assert np.abs(flipped - original.uvs).max() < 1e-6
    np.testing.assert_array_equal(idx, original.faces)
    # trimesh agrees on the UVs (it flips glTF's v on load itself)
    tm = load_glb_trimesh(path)
    assert np.abs(np.asarray(tm.visual.uv) - original.uvs).max() < 1e-6


def test_blub_exports_its_new_atlas(export_runs):
    run = export_runs["blub"]
    original = load_mesh(run["source"])
    assert original.uvs is None
    report = json.loads((run["run"] / "mesh" / "uv.json").read_text())["report"]
    assert report["uv_source"] == "xatlas"
    uvmesh = MeshData.load(run["uv_mesh"])
    uv = glb_accessor(run["outputs"]["glb"], "TEXCOORD_0").astype(np.float64)
    assert len(uv) == uvmesh.num_vertices > original.num_vertices  # seams split vertices
    assert np.abs(np.stack([uv[:, 0], 1 - uv[:, 1]], 1) - uvmesh.uvs).max() < 1e-6
    assert len(glb_accessor(run["outputs"]["glb"], "indices")) == 3 * original.num_faces


@pytest.mark.parametrize("name", ["spot", "blub"])
def test_glb_textures_round_trip_8bit(export_runs, name):
    run = export_runs[name]
    imgs = glb_images(run["outputs"]["glb"])
    inside = inside_mask(run)
    m = {k: v.numpy().astype(np.float64) for k, v in run["maps"].tensors().items()}
    n = m["normal"] / np.linalg.norm(m["normal"], axis=-1, keepdims=True)
    expect = {
        "base_color": q8(srgb_encode(m["kd"])),
        "metallic_roughness": np.concatenate([np.full_like(q8(m["roughness"]), 255), q8(m["roughness"]),
                                              q8(m["metallic"])], -1),
        "normal": q8((n + 1) / 2),
    }
    image = {"base_color": f"T_{name}_BaseColor", "metallic_roughness": f"T_{name}_ORM", "normal": f"T_{name}_Normal"}
    for key, want in expect.items():
        got = imgs[image[key]].astype(np.int64)
        assert got.shape == want.shape and imgs[image[key]].dtype == np.uint8
        assert np.abs(got[inside] - want[inside]).max() <= 1, key
    # trimesh decodes the same material slots
    mat = load_glb_trimesh(run["outputs"]["glb"]).visual.material
    got = np.asarray(mat.baseColorTexture.convert("RGB")).astype(np.int64)
    assert np.abs(got[inside] - expect["base_color"][inside]).max() <= 1
    mr = np.asarray(mat.metallicRoughnessTexture).astype(np.int64)
    assert np.abs(mr[..., 1][inside] - expect["metallic_roughness"][..., 1][inside]).max() <= 1
    assert np.abs(mr[..., 2][inside] - expect["metallic_roughness"][..., 2][inside]).max() <= 1


def test_map_files_16bit_directx_and_exr(export_runs, variant_runs):
    """16-bit ORM roughness/metallic within 2 LSB; DirectX (unreal profile) flips G; EXR holds linear albedo."""
    v = variant_runs["spot16"]
    out = v["outputs"]
    # the 512² export is a bilinear upsample of the 256² maps: compare to the same resample done here
    maps = export_runs["spot"]["maps"]
    up = lambda t: torch.nn.functional.interpolate(t.permute(2, 0, 1)[None], size=(512, 512), mode="bilinear",
                                                   align_corners=False)[0].permute(1, 2, 0).numpy().astype(np.float64)
    uvm = MeshData.load(export_runs["spot"]["uv_mesh"])
    inside = rasterize_uv(uvm.uvs, uvm.faces, 512) >= 0
    from castex.export.maps import read_image

    assert set(out) >= {"albedo", "orm", "normal"} and "roughness" not in out  # the unreal profile's files
    orm = read_image(out["orm"])
    assert orm.dtype == np.uint16 and orm.shape == (512, 512, 3)
    rough, metal = orm[..., 1], orm[..., 2]
    want = np.rint(np.clip(up(maps.roughness)[..., 0], 0, 1) * 65535)
    assert np.abs(rough[inside].astype(np.int64) - want[inside]).max() <= 2
    want = np.rint(np.clip(up(maps.metallic)[..., 0], 0, 1) * 65535)
    assert np.abs(metal[inside].astype(np.int64) - want[inside]).max() <= 2
    assert (orm[..., 0] == 65535).all()
    albedo = np.asarray(Image.open(out["albedo"]))
    assert albedo.dtype == np.uint8  # base colour is always 8-bit sRGB
    # GLB: normals stay OpenGL (glTF requires it) while the file is DirectX
    normal_dx = read_image(out["normal"]).astype(np.float64) / 65535
    nrm = up(maps.normal)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    assert np.abs(normal_dx[..., 1][inside] - (1 - (nrm[..., 1][inside] + 1) / 2)).max() <= 2 / 65535
    glb_normal = glb_images(out["glb"])["T_spot_Normal"].astype(np.float64) / 255
    assert np.abs(glb_normal[..., 1][inside] - (nrm[..., 1][inside] + 1) / 2).max() <= 1 / 255
    exr = read_image(out["albedo_exr"])
    assert exr.dtype == np.float32
    assert np.abs(exr[inside] - up(maps.kd)[inside]).max() < 2e-3  # half float


def test_tangent_frame_is_valid(export_runs, variant_runs):
    paths = [export_runs[n]["outputs"]["glb"] for n in ("spot", "blub")] + [variant_runs["bare"]["outputs"]["glb"]]
    for path in paths:  # bare: normals and tangents computed at export, one degenerate triangle
        n = glb_accessor(path, "NORMAL").astype(np.float64)
        t = glb_accessor(path, "TANGENT").astype(np.float64)
        assert np.abs(np.linalg.norm(n, axis=1) - 1).max() < 1e-5
        assert np.abs(np.linalg.norm(t[:, :3], axis=1) - 1).max() < 1e-5
        assert set(np.unique(t[:, 3])) <= {-1.0, 1.0}
        assert np.abs(np.sum(n * t[:, :3], axis=1)).max() < 1e-4


def test_mirrored_stretched_frame(variant_runs):
    """to_original with a reflection and non-uniform scale: positions, normals and tangents follow it."""
    v = variant_runs["mirror"]
    mesh, path = v["mesh"], v["outputs"]["glb"]
    pos = glb_accessor(path, "POSITION").astype(np.float64)
    np.testing.assert_allclose(pos, mesh.original_positions(), rtol=0, atol=1e-6)
    # known answer: an ellipsoid x²/4 + (y+2)²/9 + (z-0.25)²/0.25 = 1 around (1, -2, 0.25), mirrored;
    # its outward normal is the gradient (x-1)/4, (y+2)/9, (z-0.25)/0.25 (up to length)
    c = np.array([1.0, -2.0, 0.25])
    grad = (pos - c) / np.array([4.0, 9.0, 0.25])
    grad /= np.linalg.norm(grad, axis=1, keepdims=True)
    n = glb_accessor(path, "NORMAL").astype(np.float64)
    faces = glb_accessor(path, "indices").reshape(-1, 3)
    # the face winding's normal, mapped geometry: normals must agree with it (front faces stay front)
    tri = pos[faces]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    good = np.linalg.norm(fn, axis=1) > 1e-9
    vn = n[faces[good]].mean(axis=1)
    assert (np.sum(fn[good] * vn, axis=1) > 0).mean() > 0.99
    away = np.abs(pos[:, 1] - c[1]) < 2.9  # off the poles, where smooth vertex normals approximate the gradient
    sign = np.sign(np.median(np.sum(n[away] * grad[away], axis=1)))
    assert np.percentile(np.sum(n[away] * grad[away], axis=1) * sign, 5) > 0.9
    # tangent along +u of the mapped surface: d(pos)/du has a positive component on it
    t = glb_accessor(path, "TANGENT").astype(np.float64)
    uv = glb_accessor(path, "TEXCOORD_0").astype(np.float64)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    du1, du2 = uv[faces[:, 1], 0] - uv[faces[:, 0], 0], uv[faces[:, 2], 0] - uv[faces[:, 0], 0]
    dv1 = -(uv[faces[:, 1], 1] - uv[faces[:, 0], 1])  # back to v up
    dv2 = -(uv[faces[:, 2], 1] - uv[faces[:, 0], 1])
    det = du1 * dv2 - du2 * dv1
    ok = np.abs(det) > 1e-12
    dpdu = (e1[ok] * dv2[ok, None] - e2[ok] * dv1[ok, None]) / det[ok, None]
    dpdv = (e2[ok] * du1[ok, None] - e1[ok] * du2[ok, None]) / det[ok, None]
    tf = t[faces[ok, 0]]
    assert (np.sum(tf[:, :3] * dpdu, axis=1) > 0).mean() > 0.95
    b = tf[:, 3:4] * np.cross(n[faces[ok, 0]], tf[:, :3])
    assert (np.sum(b * dpdv, axis=1) > 0).mean() > 0.95


def test_obj_mtl_round_trip(export_runs):
    run = export_runs["spot"]
    obj, mtl = run["outputs"]["obj"], run["outputs"]["mtl"]
    text = mtl.read_text()
    for key in ("newmtl initialShadingGroup", "map_Kd textures/T_spot_BaseColor.png", "map_Pr textures/T_spot_Roughness.png",
                "map_Pm textures/T_spot_Metallic.png", "norm textures/T_spot_Normal.png"):
        assert key in text
    back = load_mesh(obj)  # castex's own OBJ reader (trimesh underneath)
    original = load_mesh(run["source"])
    assert back.num_vertices == original.num_vertices and back.num_faces == original.num_faces
    ext = np.ptp(original.positions, axis=0).max()
    assert np.abs(back.positions - original.positions).max() <= 1e-6 * ext
    assert np.abs(back.uvs - original.uvs).max() < 1e-8
    assert "base_color" in back.textures  # map_Kd resolved relative to the MTL


@pytest.mark.parametrize("target", ["castex.export.obj.write_obj", "castex.export.previews.write_previews"])
def test_failure_mid_export_leaves_no_glb(export_runs, tmp_path, monkeypatch, target):
    """A failure in the OBJ writer (after the maps) or in the previews (after the GLB is built) publishes nothing."""
    run = export_runs["spot"]
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        raise RuntimeError(f"injected failure in {target}")

    monkeypatch.setattr(target, boom)
    out = tmp_path / "out"
    with pytest.raises(RuntimeError, match="injected"):
        export_stage.run(run["uv_mesh"], run["run"] / "stage_1" / "maps.pt", ExportConfig(), out, metadata={})
    assert calls, "the failure was not reached"
    assert not (out / "asset.glb").exists()
    assert not (out / "export.json").exists()
    assert list(out.iterdir()) == []  # nothing half-published, no staging folder left


def test_stale_staging_folder_is_cleared(export_runs, tmp_path):
    run = export_runs["spot"]
    out = tmp_path / "out"
    stale = out / f"{export_stage.STAGING_PREFIX}killed"
    stale.mkdir(parents=True)
    (stale / "asset.glb").write_bytes(b"half")
    res = export_stage.run(run["uv_mesh"], run["run"] / "stage_1" / "maps.pt",
                           ExportConfig(formats=["glb"], contact_sheet=False, turntable=False), out, metadata={})
    assert not stale.exists()
    assert sorted(p.name for p in out.iterdir()) == ["asset.glb", "export.json"]
    assert res["glb"].read_bytes()[:4] == b"glTF"


def test_bad_inputs_give_clear_errors(export_runs, tmp_path):
    from castex.errors import InputError

    run = export_runs["spot"]
    with pytest.raises(InputError, match="maps file not found"):
        export_stage.run(run["uv_mesh"], tmp_path / "nope.pt", ExportConfig(), tmp_path / "o", metadata={})
    bad = tmp_path / "bad.pt"
    torch.save({"kd": torch.zeros(4, 4, 3)}, bad)
    with pytest.raises(InputError, match="not a castex maps file"):
        export_stage.run(run["uv_mesh"], bad, ExportConfig(), tmp_path / "o", metadata={})
    nan = run["maps"].clone()
    nan.roughness[0, 0] = float("nan")
    nan.save(tmp_path / "nan.pt")
    with pytest.raises(InputError, match="roughness map"):
        export_stage.run(run["uv_mesh"], tmp_path / "nan.pt", ExportConfig(), tmp_path / "o", metadata={})
    with pytest.raises(InputError, match="UV mesh not found"):
        export_stage.run(tmp_path / "uv.npz", run["run"] / "stage_1" / "maps.pt", ExportConfig(), tmp_path / "o",
                         metadata={})


# ----------------------------------------------------------------- Blender
BLENDER_SCRIPT = r"""
import json, sys
import bpy
import numpy as np

glb, normal16 = sys.argv[1], sys.argv[2]
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=glb)
objs = [o for o in bpy.data.objects if o.type == "MESH"]
me = objs[0].data
out = {"meshes": len(objs), "vertices": len(me.vertices), "faces": len(me.polygons), "uv_layers": len(me.uv_layers)}
bsdf = [n for n in me.materials[0].node_tree.nodes if n.type == "BSDF_PRINCIPLED"][0]

def source_image(sock):
    if not sock.is_linked:
        return None
    node = sock.links[0].from_node
    if node.type == "TEX_IMAGE":
        return node
    for s in node.inputs:
        found = source_image(s)
        if found is not None:
            return found
    return None

for name in ("Base Color", "Metallic", "Roughness", "Normal"):
    node = source_image(bsdf.inputs[name])
    out[name] = None if node is None else {
        "image": node.image.name, "colorspace": node.image.colorspace_settings.name,
        "via": bsdf.inputs[name].links[0].from_node.type}
# a 16-bit map file, read by Blender's own PNG loader
img = bpy.data.images.load(normal16)
img.colorspace_settings.name = "Non-Color"
w, h = img.size
px = np.empty(w * h * 4, dtype=np.float32)
img.pixels.foreach_get(px)
np.save(sys.argv[3], px.reshape(h, w, 4)[::-1, :, :3])  # Blender rows start at the bottom
out["normal16"] = {"size": [w, h], "is_float": bool(img.is_float), "depth": int(img.depth)}
print("CASTEX_RESULT " + json.dumps(out))
"""


def test_blender_imports_the_glb(export_runs, variant_runs, bpy_python, tmp_path):
    from castex.eval.blender import _clean_env  # Blender's Python must not see our NumPy 2

    script = tmp_path / "check.py"
    script.write_text(BLENDER_SCRIPT)
    results = {}
    for name, glb, normal16 in (("spot", export_runs["spot"]["outputs"]["glb"], variant_runs["spot16"]["outputs"]["normal"]),
                                ("blub", export_runs["blub"]["outputs"]["glb"], variant_runs["spot16"]["outputs"]["normal"])):
        npy = tmp_path / f"{name}_normal16.npy"
        proc = subprocess.run([str(bpy_python), str(script), str(glb), str(normal16), str(npy)],
                              capture_output=True, text=True, timeout=180, env=_clean_env())
        line = [ln for ln in proc.stdout.splitlines() if ln.startswith("CASTEX_RESULT ")]
        assert proc.returncode == 0 and line, f"Blender failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
        results[name] = (json.loads(line[0].split(" ", 1)[1]), npy)
    for name, (res, _) in results.items():
        uv = MeshData.load(export_runs[name]["uv_mesh"])
        assert res["meshes"] == 1
        assert res["vertices"] == uv.num_vertices and res["faces"] == uv.num_faces
        assert res["uv_layers"] == 1
        assert res["Base Color"] is not None and res["Base Color"]["colorspace"] == "sRGB"
        assert res["Metallic"] is not None and res["Roughness"] is not None
        assert res["Metallic"]["image"] == res["Roughness"]["image"]  # the packed ORM texture
        assert res["Metallic"]["colorspace"] == "Non-Color"
        assert res["Normal"] is not None and res["Normal"]["via"] == "NORMAL_MAP"
        assert res["Normal"]["colorspace"] == "Non-Color"
    # 16-bit normal file: Blender's decode equals ours within 2 LSB
    from castex.export.maps import read_image

    ours = read_image(variant_runs["spot16"]["outputs"]["normal"]).astype(np.float64)
    theirs = np.load(results["spot"][1]).astype(np.float64) * 65535
    assert ours.shape == theirs.shape
    assert np.abs(ours - theirs).max() <= 2
