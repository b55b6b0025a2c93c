"""Import (castex/mesh/load.py, castex/stages/import_asset.py) against hand-made files with known answers.

The glTF here is written by hand (JSON + ``data:`` URIs), with its textures *permuted*: no
``textures[i].source == i``, samplers whose index differs from the texture's, an unused decoy
image, and material factors, ``alphaCutoff`` and a ``KHR_texture_transform`` offset. Known
answers: the PNG pixels we wrote (compared exactly after load and after export), the sRGB
curve and glTF's linear factor product (IEC 61966-2-1 and the glTF 2.0 spec, written out here,
not castex's functions), the spec's UV offset, the MTL ``Tr = 1 − d`` rule. These tests kill the
import mutants of bench/mutants.py.
"""

from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from castex.config import load_config
from castex.mesh.load import load_mesh
from castex.textures import PBRMaps

from test_refine_asset import glb_images

S = 8  # texture size: small, every texel its own value
BASE_FACTOR = [0.5, 0.75, 0.25, 1.0]
ROUGH_FACTOR, METAL_FACTOR = 0.5, 0.25
CUTOFF = 0.3
OFFSET = [0.25, 0.125]


def _png(px: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(px).save(buf, format="PNG")
    return buf.getvalue()


def _images() -> dict[str, np.ndarray]:
    g = np.random.default_rng(23)
    base = g.integers(0, 256, (S, S, 3), dtype=np.uint8)
    mr = g.integers(0, 256, (S, S, 3), dtype=np.uint8)  # R (occlusion slot) random too: must not be read
    normal = np.stack([g.integers(64, 192, (S, S)), g.integers(64, 192, (S, S)), g.integers(200, 256, (S, S))],
                      axis=-1).astype(np.uint8)
    decoy = np.full((S, S, 3), 255, np.uint8)
    return {"base_color": base, "metallic_roughness": mr, "normal": normal, "decoy": decoy}


def permuted_gltf(path: Path, *, factors: bool = True) -> dict[str, np.ndarray]:
    """A unit quad in z = 0 with UVs (0..1), one named material; writes ``path`` (.gltf), returns the pixels.

    images:   0 normal, 1 metallic-roughness, 2 base colour, 3 decoy (referenced by no material)
    textures: 0 → image 2 (sampler 1), 1 → image 0 (sampler 0), 2 → image 1 (sampler 1), 3 → image 3
    material: baseColorTexture 0, normalTexture 1, metallicRoughnessTexture 2
    """
    px = _images()
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], np.float32)  # glTF: v down, so vertex 0 samples the bottom row
    nrm = np.tile(np.array([[0, 0, 1]], np.float32), (4, 1))
    idx = np.array([0, 1, 2, 0, 2, 3], np.uint16)
    blobs = [pos.tobytes(), nrm.tobytes(), uv.tobytes(), idx.tobytes()]
    views, offset = [], 0
    for b, target in zip(blobs, (34962, 34962, 34962, 34963)):
        views.append({"buffer": 0, "byteOffset": offset, "byteLength": len(b), "target": target})
        offset += len(b) + (-len(b) % 4)
    data = b"".join(b + b"\0" * (-len(b) % 4) for b in blobs)
    ext = {"extensions": {"KHR_texture_transform": {"offset": OFFSET}}}
    pbr = {"baseColorTexture": {"index": 0, **ext}, "metallicRoughnessTexture": {"index": 2, **ext}}
    if factors:
        pbr |= {"baseColorFactor": BASE_FACTOR, "roughnessFactor": ROUGH_FACTOR, "metallicFactor": METAL_FACTOR}
    material = {"name": "permuted", "pbrMetallicRoughness": pbr, "normalTexture": {"index": 1, **ext},
                "alphaMode": "MASK", "alphaCutoff": CUTOFF}
    order = ["normal", "metallic_roughness", "base_color", "decoy"]
    doc = {
        "asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}], "nodes": [{"mesh": 0, "name": "quad"}],
        "extensionsUsed": ["KHR_texture_transform"],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "TEXCOORD_0": 2}, "indices": 3,
                                    "material": 0}]}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": 4, "type": "VEC3", "min": [0, 0, 0], "max": [1, 1, 0]},
            {"bufferView": 1, "componentType": 5126, "count": 4, "type": "VEC3"},
            {"bufferView": 2, "componentType": 5126, "count": 4, "type": "VEC2"},
            {"bufferView": 3, "componentType": 5123, "count": 6, "type": "SCALAR"}],
        "bufferViews": views,
        "buffers": [{"byteLength": len(data), "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}],
        "images": [{"uri": "data:image/png;base64," + base64.b64encode(_png(px[k])).decode()} for k in order],
        "samplers": [{"magFilter": 9728, "minFilter": 9728}, {"wrapS": 33648, "wrapT": 33648}],
        "textures": [{"source": 2, "sampler": 1}, {"source": 0, "sampler": 0}, {"source": 1, "sampler": 1},
                     {"source": 3}],
        "materials": [material],
    }
    path.write_text(json.dumps(doc))
    return px


def srgb_decode(px: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB → linear, float64, written out here (not castex.render.encoding)."""
    c = px.astype(np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


@pytest.fixture(scope="module")
def permuted(tmp_path_factory) -> dict:
    work = tmp_path_factory.mktemp("permuted")
    px = permuted_gltf(work / "quad.gltf")
    return {"path": work / "quad.gltf", "px": px, "work": work}


def test_load_maps_each_permuted_texture_to_its_own_image(permuted):
    mesh = load_mesh(permuted["path"])
    (images,) = mesh.texture_sets()
    for slot in ("base_color", "metallic_roughness", "normal"):
        np.testing.assert_array_equal(images[slot][..., :3], permuted["px"][slot], err_msg=slot)


def test_load_reads_factors_cutoff_and_transform(permuted):
    (p,) = load_mesh(permuted["path"]).meta["material_params"]
    assert p["base_color_factor"] == BASE_FACTOR
    assert (p["roughness_factor"], p["metallic_factor"]) == (ROUGH_FACTOR, METAL_FACTOR)
    assert (p["alpha_mode"], p["alpha_cutoff"]) == ("MASK", pytest.approx(CUTOFF))
    assert p["texture_transform"]["offset"] == OFFSET


def test_texture_transform_offset_moves_the_uvs_as_the_spec_says(permuted):
    """KHR_texture_transform: uv' = uv + offset in glTF's frame (v down); castex's v is 1 − v_glTF, so
    castex's UVs are (u + ox, v − oy) of the file's (castex convention) UVs."""
    mesh = load_mesh(permuted["path"])
    file_uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], np.float64)  # the quad's UVs, v up (1 − v_glTF)
    # vertices may be reordered by the loader: match by position
    order = [int(np.argmin(np.abs(mesh.positions[:, :2] - q).sum(1))) for q in ([0, 0], [1, 0], [1, 1], [0, 1])]
    expected = file_uv + np.array([OFFSET[0], -OFFSET[1]])
    np.testing.assert_allclose(mesh.uvs[order], expected, atol=1e-6)


def _imported(path: Path, tmp: Path):
    from castex.stages import import_asset, load, preprocess, unwrap

    cfg = load_config("smoke")
    mesh = unwrap.run(preprocess.run(load.run(path, tmp)["mesh"], cfg.mesh, tmp)["mesh"],
                      cfg.unwrap.model_copy(update={"mode": "keep"}), cfg.texture.size, tmp)["mesh"]
    return mesh, PBRMaps.load(import_asset.run(mesh, cfg, tmp)["maps"])


def test_import_maps_are_the_right_images_times_their_factors(permuted, tmp_path):
    """kd = sRGB-decode(base image) × baseColorFactor (linear, glTF spec), roughness = G × roughnessFactor,
    metallic = B × metallicFactor, normal = normalize(2·n/255 − 1): pixels of the images the material names."""
    _, maps = _imported(permuted["path"], tmp_path)
    px = permuted["px"]
    assert maps.size == (S, S)
    kd = srgb_decode(px["base_color"]) * np.array(BASE_FACTOR[:3])
    np.testing.assert_allclose(maps.kd.numpy(), kd, rtol=0, atol=2e-6)
    mr = px["metallic_roughness"].astype(np.float64) / 255.0
    np.testing.assert_allclose(maps.roughness.numpy()[..., 0], mr[..., 1] * ROUGH_FACTOR, rtol=0, atol=1e-6)
    np.testing.assert_allclose(maps.metallic.numpy()[..., 0], mr[..., 2] * METAL_FACTOR, rtol=0, atol=1e-6)
    n = px["normal"].astype(np.float64) / 255.0 * 2.0 - 1.0
    np.testing.assert_allclose(maps.normal.numpy(), n / np.linalg.norm(n, axis=-1, keepdims=True), rtol=0, atol=1e-6)


def test_export_writes_each_permuted_image_back_to_its_slot(permuted, tmp_path):
    """Import → export untouched: the GLB's base colour / metallic-roughness (G, B) / normal images are the
    input's pixels exactly, each in the slot the input used it for, with the input's factors and cutoff."""
    from castex.export.glb import read_glb_json
    from castex.stages import export

    mesh, maps = _imported(permuted["path"], tmp_path)
    cfg = load_config("smoke").export.model_copy(update={"contact_sheet": False, "turntable": False})
    out = export.run(mesh, maps.save(tmp_path / "stage_2" / "maps.pt"), cfg, tmp_path / "out", metadata={})
    got = glb_images(Path(out["glb"]))
    px = permuted["px"]
    np.testing.assert_array_equal(got["base_color"][..., :3], px["base_color"])
    np.testing.assert_array_equal(got["metallic_roughness"][..., 1:3], px["metallic_roughness"][..., 1:3])
    np.testing.assert_array_equal(got["normal"][..., :3], px["normal"])
    mat = read_glb_json(Path(out["glb"]))["materials"][0]
    pbr = mat["pbrMetallicRoughness"]
    assert pbr.get("baseColorFactor") == pytest.approx(BASE_FACTOR)
    assert (pbr.get("roughnessFactor"), pbr.get("metallicFactor")) == pytest.approx((ROUGH_FACTOR, METAL_FACTOR))
    assert (mat.get("alphaMode"), mat.get("alphaCutoff")) == ("MASK", pytest.approx(CUTOFF))


def test_obj_mtl_tr_is_one_minus_dissolve(tmp_path):
    """MTL ``Tr t`` = transparency: opacity (glTF alpha) = 1 − t; ``d`` is the opacity itself."""
    for mtl, alpha in (("Tr 0.25", 0.75), ("d 0.25", 0.25)):
        (tmp_path / "m.mtl").write_text(f"newmtl tinted\nKd 0.2 0.4 0.6\n{mtl}\n")
        (tmp_path / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\n"
                                        "usemtl tinted\nf 1/1 2/2 3/3\n")
        (p,) = load_mesh(tmp_path / "m.obj").meta["material_params"]
        assert p["base_color_factor"] == pytest.approx([0.2, 0.4, 0.6, alpha]), mtl
        assert p["alpha_mode"] == "BLEND", mtl
