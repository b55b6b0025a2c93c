"""Issue #21: the input's other UV sets and COLOR_0 are read, used and written back (castex.mesh.attributes).

Known answers: integers written into a GLB's normalized COLOR_0 accessor read back as c / (2^n - 1) (glTF §3.11);
vertex colours that are a linear function of the UVs bake into texture space exactly (barycentric interpolation of
a linear function is the function), so the initial albedo equals it texel for texel; a trained albedo absorbs
the colours (COLOR_0 RGB written as 1, alpha kept), an untrained one leaves them as they came.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import gltf_corpus


def _colour_of(uv: np.ndarray) -> np.ndarray:
    """A linear function of the UVs ``[N, 2]`` → RGBA ``[N, 4]`` (alpha varies too, to check it is kept)."""
    return np.stack([0.2 + 0.6 * uv[:, 0], 0.1 + 0.8 * uv[:, 1], 0.9 - 0.5 * uv[:, 0], 0.5 + 0.4 * uv[:, 1]], axis=1)


def _sheet(folder: Path, colours: str = "float", texcoord1: bool = False) -> Path:
    """The corpus' curved sheet, factor-only material, COLOR_0 = :func:`_colour_of` (``colours``: ``float`` VEC4,
    ``u8`` normalized unsigned byte VEC3, ``u16`` normalized unsigned short VEC4, interleaved with a stride)."""
    import pygltflib as g

    d = gltf_corpus._Doc()
    geo = gltf_corpus.grid(6)
    m = d.material(name="Painted", pbrMetallicRoughness=gltf_corpus._pbr(metallicFactor=0.0, roughnessFactor=0.5))
    c = _colour_of(geo["uvs"])
    extra = {}
    if colours == "float":
        extra["COLOR_0"] = (c, "VEC4")
    if texcoord1:
        extra["TEXCOORD_1"] = (geo["uvs"] * 0.5, "VEC2")
    mesh = d.mesh(geo, m, "SheetMesh", extra=extra)
    if colours in ("u8", "u16"):
        dtype, top, width, ctype = ((np.uint8, 255, 3, 5121) if colours == "u8" else (np.uint16, 65535, 4, 5123))
        ints = np.rint(c[:, :width] * top).astype(dtype)
        stride = 12 if colours == "u8" else 16  # padded rows: a byteStride the reader must honour
        rows = np.zeros((len(ints), stride), dtype=np.uint8)
        rows[:, :ints.itemsize * width] = ints.view(np.uint8).reshape(len(ints), -1)
        d.blob += b"\0" * (-len(d.blob) % 4)
        d.doc.bufferViews.append(g.BufferView(buffer=0, byteOffset=len(d.blob), byteLength=rows.size,
                                              byteStride=stride, target=g.ARRAY_BUFFER))
        d.blob += rows.tobytes()
        d.doc.accessors.append(g.Accessor(bufferView=len(d.doc.bufferViews) - 1, componentType=ctype,
                                          normalized=True, count=len(ints), type="VEC3" if width == 3 else "VEC4"))
        d.doc.meshes[mesh].primitives[0].attributes.COLOR_0 = len(d.doc.accessors) - 1
        (folder / "ints.npy").write_bytes(ints.tobytes())
    d.node("Sheet", mesh)
    return d.save(folder / f"sheet_{colours}.glb")


@pytest.mark.parametrize("colours", ["float", "u8", "u16"])
def test_color_0_is_read_as_linear_rgba(tmp_path, colours):
    from castex.mesh.load import load_mesh

    mesh = load_mesh(_sheet(tmp_path, colours))
    assert not [w for w in mesh.meta["warnings"] if "COLOR" in w]
    expected = _colour_of(mesh.uvs)
    if colours != "float":  # the integers written, in the file's vertex order (which castex keeps)
        dtype, top, width = (np.uint8, 255, 3) if colours == "u8" else (np.uint16, 65535, 4)
        ints = np.frombuffer((tmp_path / "ints.npy").read_bytes(), dtype=dtype).reshape(-1, width)
        expected = np.concatenate([ints / top, np.ones((len(ints), 4 - width))], axis=1)  # VEC3: alpha 1
        tol = 1e-12
    else:
        tol = 1e-6  # float32 in the file
    np.testing.assert_allclose(mesh.colors, expected, rtol=0, atol=tol)


def _pipeline(src: Path, run: Path):
    from castex.config import load_config
    from castex.mesh import MeshData
    from castex.stages import import_asset, load, preprocess, unwrap

    cfg = load_config("smoke")
    cfg = cfg.model_copy(update={"mesh": cfg.mesh.model_copy(update={"merge_close_vertices": False}),
                                 "texture": cfg.texture.model_copy(update={"size": 64})})
    mesh_path = unwrap.run(preprocess.run(load.run(src, run)["mesh"], cfg.mesh, run)["mesh"],
                           cfg.unwrap.model_copy(update={"mode": "keep"}), cfg.texture.size, run)["mesh"]
    imported = import_asset.run(mesh_path, cfg, run)
    return cfg, mesh_path, MeshData.load(mesh_path), imported


def test_vertex_colours_are_the_initial_albedo_and_a_trained_albedo_absorbs_them(tmp_path):
    """Factor-only material + COLOR_0: the imported (initial) albedo is COLOR_0's RGB at every covered texel
    (a linear function of UV, so exact up to float32); exported untrained: no base-colour texture and COLOR_0
    as it came; exported with a changed (trained) albedo: a base-colour texture, factor 1, COLOR_0 RGB 1 and its
    alpha as it came — glTF's base colour × COLOR_0 is the trained albedo, applied once."""
    import pygltflib

    from castex.mesh.unwrap import rasterize_uv
    from castex.stages import export
    from castex.textures import PBRMaps
    from test_roundtrip_corpus import _gltf_attributes

    src = _sheet(tmp_path)
    cfg, mesh_path, mesh, imported = _pipeline(src, tmp_path / "run")
    maps = PBRMaps.load(imported["maps"])
    size = maps.size[0]
    covered = rasterize_uv(mesh.uvs, mesh.faces, size) >= 0
    rows, cols = np.nonzero(covered)
    uv = np.stack([(cols + 0.5) / size, 1.0 - (rows + 0.5) / size], axis=1)
    kd = maps.kd.numpy()[rows, cols]
    assert covered.mean() > 0.9
    np.testing.assert_allclose(kd, _colour_of(uv)[:, :3], rtol=0, atol=1e-6)

    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    before = _gltf_attributes(src)
    untouched = export.run(mesh_path, imported["maps"], ecfg, tmp_path / "out_untrained", metadata={})
    doc = pygltflib.GLTF2().load(str(untouched["glb"]))
    assert doc.materials[0].pbrMetallicRoughness.baseColorTexture is None
    after = _gltf_attributes(untouched["glb"])
    order = [np.lexsort(x["POSITION"].T[::-1]) for x in (before, after)]
    np.testing.assert_allclose(after["COLOR_0"][order[1]], before["COLOR_0"][order[0]], rtol=0, atol=1e-7)

    trained = PBRMaps(**{**maps.tensors(), "kd": maps.kd * 0.5})  # what stage II returns: no file pixels
    trained_path = trained.save(tmp_path / "trained.pt")
    out = export.run(mesh_path, trained_path, ecfg, tmp_path / "out_trained", metadata={})
    doc = pygltflib.GLTF2().load(str(out["glb"]))
    pbr = doc.materials[0].pbrMetallicRoughness
    assert pbr.baseColorTexture is not None and pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0]
    after = _gltf_attributes(out["glb"])
    order = [np.lexsort(x["POSITION"].T[::-1]) for x in (before, after)]
    assert (after["COLOR_0"][:, :3] == 1.0).all()
    np.testing.assert_allclose(after["COLOR_0"][order[1], 3], before["COLOR_0"][order[0], 3], rtol=0, atol=1e-7)


def test_texcoord_1_survives_when_the_material_trains_on_texcoord_0(tmp_path):
    """A material whose textures name set 0 (here: none, so set 0) keeps the file's TEXCOORD_1 untouched."""
    from castex.stages import export
    from test_roundtrip_corpus import _gltf_attributes

    src = _sheet(tmp_path, "float", texcoord1=True)
    cfg, mesh_path, mesh, imported = _pipeline(src, tmp_path / "run")
    assert sorted(mesh.uv_sets) == [0, 1]
    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    out = export.run(mesh_path, imported["maps"], ecfg, tmp_path / "out", metadata={})
    a, b = _gltf_attributes(src), _gltf_attributes(out["glb"])
    oa, ob = (np.lexsort(x["POSITION"].T[::-1]) for x in (a, b))
    for key in ("TEXCOORD_0", "TEXCOORD_1"):
        np.testing.assert_allclose(b[key][ob], a[key][oa], rtol=0, atol=1e-7, err_msg=key)


@pytest.mark.slow
@pytest.mark.parametrize("case", ["second_uv", "vertex_colours"])
def test_refine_training_albedo_on_a_second_uv_set_or_vertex_colours(tmp_path, case, gltf_validate):
    """End to end (``castex refine --train albedo``): the trained base colour is written on the set the input's
    texture named (texCoord 1, TEXCOORD_0 and TEXCOORD_1 both still the input's), and over vertex colours it
    absorbs them (COLOR_0 RGB 1, alpha as it came); the Khronos validator reports 0/0 on the result."""
    import pygltflib

    from cli_helpers import castex_cli
    from test_roundtrip_corpus import QUICK, _gltf_attributes

    src = gltf_corpus.CASES[case](tmp_path)
    proc = castex_cli("refine", str(src), "a painted thing", "-o", str(tmp_path / "run"), "--train", "albedo", *QUICK,
                      "--set", "stage_2.steps=2", "--set", "texture.size=32")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    glb = tmp_path / "run" / "asset.glb"
    (report,) = gltf_validate(glb)
    assert (report["numErrors"], report["numWarnings"]) == (0, 0), report["messages"]
    (mat,) = pygltflib.GLTF2().load(str(glb)).materials
    pbr = mat.pbrMetallicRoughness
    assert pbr.baseColorTexture is not None and pbr.baseColorFactor == [1.0, 1.0, 1.0, 1.0]
    a, b = _gltf_attributes(src), _gltf_attributes(glb)
    oa, ob = (np.lexsort(x["POSITION"].T[::-1]) for x in (a, b))
    if case == "second_uv":
        assert pbr.baseColorTexture.texCoord == 1
        for key in ("TEXCOORD_0", "TEXCOORD_1"):
            np.testing.assert_allclose(b[key][ob], a[key][oa], rtol=0, atol=1e-6, err_msg=key)
    else:
        assert (b["COLOR_0"][:, :3] == 1.0).all()
        np.testing.assert_allclose(b["COLOR_0"][ob, 3], a["COLOR_0"][oa, 3], rtol=0, atol=1e-7)


def test_khr_texture_transform_texcoord_selects_the_uv_set_and_comes_back(tmp_path):
    """KHR_texture_transform's own ``texCoord`` overrides the textureInfo's (the extension's spec): a base colour
    whose textureInfo names set 0 but whose transform names set 1 is trained on TEXCOORD_1 through the transform
    (the loader's UVs are the transform of set 1, not of set 0), nothing is warned, and the identity export writes
    the textureInfo and the extension as they came (the textureInfo without texCoord, the extension with 1)."""
    import pygltflib

    from castex.mesh.load import load_mesh
    from castex.mesh.material_params import apply_uv_transform
    from castex.stages import export
    from test_roundtrip_corpus import _gltf_attributes

    src = gltf_corpus.transform_texcoord(tmp_path)
    loaded = load_mesh(src)
    assert loaded.meta["warnings"] == [] and loaded.meta["material_params"][0]["uv_set"] == 1
    attrs = _gltf_attributes(src)
    t = {"offset": [0.1, 0.2], "rotation": 0.25, "scale": [1.5, 0.75]}
    on = {k: apply_uv_transform(np.stack([attrs[k][:, 0], 1.0 - attrs[k][:, 1]], 1).astype(np.float64), t)
          for k in ("TEXCOORD_0", "TEXCOORD_1")}  # OBJ convention, as castex holds UVs
    order = [np.lexsort(x.T[::-1]) for x in (loaded.positions, attrs["POSITION"].astype(np.float64))]
    np.testing.assert_allclose(loaded.uvs[order[0]], on["TEXCOORD_1"][order[1]], rtol=0, atol=1e-6)
    assert np.abs(loaded.uvs[order[0]] - on["TEXCOORD_0"][order[1]]).max() > 0.1  # the sets differ: a real choice

    cfg, mesh_path, _, imported = _pipeline(src, tmp_path / "run")
    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    out = export.run(mesh_path, imported["maps"], ecfg, tmp_path / "out", metadata={})
    refs = [pygltflib.GLTF2().load(str(p)).materials[0].pbrMetallicRoughness.baseColorTexture for p in (src, out["glb"])]
    assert [(r.texCoord or 0, r.extensions["KHR_texture_transform"]) for r in refs] == [
        (0, {"offset": [0.1, 0.2], "rotation": 0.25, "scale": [1.5, 0.75], "texCoord": 1})] * 2
    b = _gltf_attributes(out["glb"])
    ob = np.lexsort(b["POSITION"].T[::-1])
    for key in ("TEXCOORD_0", "TEXCOORD_1"):
        np.testing.assert_allclose(b[key][ob], attrs[key][order[1]], rtol=0, atol=1e-6, err_msg=key)
    np.testing.assert_allclose(load_mesh(out["glb"]).uvs[np.lexsort(load_mesh(out["glb"]).positions.T[::-1])],
                               loaded.uvs[order[0]], rtol=0, atol=1e-6)  # and it trains on the same UVs again
