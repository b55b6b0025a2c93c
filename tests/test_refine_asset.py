"""Refine from a textured asset (``castex refine asset.glb``): the asset's own maps are stage II's
initial and frozen maps, and every map not trained leaves castex bit-identical.

Known answers: the asset's own image files (decoded pixels compared exactly), the DESIGN §4
initial values for maps an asset lacks, the asset's texture size.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
import torch

from castex.config import CastexConfig, load_config
from castex.textures import MAP_NAMES, PBRMaps

from cli_helpers import castex_cli
from conftest import make_test_maps

USER = {"kd": "albedo", "roughness": "roughness", "metallic": "metallic", "normal": "normal"}


def glb_images(path: Path) -> dict[str, np.ndarray]:
    """Decoded pixels of a GLB's embedded images by name (castex names them by slot)."""
    from castex.export.glb import read_glb_json
    from castex.images import read_image

    raw = path.read_bytes()
    doc = read_glb_json(path)
    json_len = struct.unpack_from("<I", raw, 12)[0]
    binary = raw[20 + json_len + (-json_len % 4) + 8:]
    def image(ref: dict) -> np.ndarray:
        img = doc["images"][doc["textures"][ref["index"]]["source"]]
        view = doc["bufferViews"][img["bufferView"]]
        start = view.get("byteOffset", 0)
        return read_image(binary[start:start + view["byteLength"]])

    mat = doc["materials"][0]  # one material: the slots by what the material says they are
    pbr = mat["pbrMetallicRoughness"]
    return {"base_color": image(pbr["baseColorTexture"]), "metallic_roughness": image(pbr["metallicRoughnessTexture"]),
            "normal": image(mat["normalTexture"])}


MAP_FILE_SUFFIX = {"albedo": "BaseColor", "roughness": "Roughness", "metallic": "Metallic", "normal": "Normal"}


def map_file(run: Path, file: str) -> Path:
    """A run's ``textures/T_<id>_<Map>.png`` (castex/names.py's default names)."""
    (found,) = (run / "textures").glob(f"*_{MAP_FILE_SUFFIX[file]}.png")
    return found


def map_pixels(glb: dict[str, np.ndarray], name: str) -> np.ndarray:
    """The pixels of map ``name`` (kd / roughness / metallic / normal) inside a castex GLB's images."""
    if name == "kd":
        return glb["base_color"]
    if name == "normal":
        return glb["normal"]
    return glb["metallic_roughness"][..., 1 if name == "roughness" else 2]


@pytest.fixture(scope="module")
def asset(tmp_path_factory, spot_obj) -> dict:
    """A castex-exported Spot GLB with 64² maps whose normals tilt past the 45° the optimizer's projection
    allows (so a projected or renormalized frozen normal map would show)."""
    from castex.stages import export, load, preprocess, unwrap

    cfg = load_config("smoke")
    run = tmp_path_factory.mktemp("asset")
    mesh = unwrap.run(preprocess.run(load.run(spot_obj, run)["mesh"], cfg.mesh, run)["mesh"],
                      cfg.unwrap.model_copy(update={"mode": "keep"}), 64, run)["mesh"]
    maps = make_test_maps(64, seed=11)
    n = torch.randn(64, 64, 3, generator=torch.Generator().manual_seed(2)) * torch.tensor([0.8, 0.8, 0.3])
    n[..., 2] = n[..., 2].abs() + 0.1
    maps.normal.copy_(n / n.norm(dim=-1, keepdim=True))
    ecfg = cfg.export.model_copy(update={"contact_sheet": False, "turntable": False})
    out = export.run(mesh, maps.save(run / "stage_1" / "maps.pt"), ecfg, run / "out", metadata={"name": "spot"})
    return {"glb": Path(out["glb"]), "out": run / "out", "export_cfg": ecfg}


def _imported(glb: Path, tmp: Path, cfg: CastexConfig | None = None):
    from castex.stages import import_asset, load, preprocess, unwrap

    cfg = cfg or load_config("smoke")
    mesh = unwrap.run(preprocess.run(load.run(glb, tmp)["mesh"], cfg.mesh, tmp)["mesh"],
                      cfg.unwrap.model_copy(update={"mode": "keep"}), cfg.texture.size, tmp)["mesh"]
    return mesh, import_asset.run(mesh, cfg, tmp)


def test_import_takes_every_map_at_the_asset_size(asset, tmp_path):
    import json

    from castex.images import to_unit
    from castex.render.encoding import srgb_to_linear

    _, out = _imported(asset["glb"], tmp_path)  # smoke's texture.size is 256: the asset's 64 is kept
    maps = PBRMaps.load(out["maps"])
    report = json.loads(Path(out["report"]).read_text())
    assert maps.size == (64, 64) and report["defaulted"] == [] and sorted(maps.encoded) == sorted(MAP_NAMES)
    src = glb_images(asset["glb"])
    torch.testing.assert_close(maps.kd, srgb_to_linear(torch.from_numpy(to_unit(src["base_color"]))),
                               rtol=0, atol=1e-6)
    np.testing.assert_array_equal(maps.roughness.numpy()[..., 0], to_unit(src["metallic_roughness"])[..., 1])
    np.testing.assert_array_equal(maps.metallic.numpy()[..., 0], to_unit(src["metallic_roughness"])[..., 2])
    for name in MAP_NAMES:
        np.testing.assert_array_equal(maps.encoded[name].numpy().squeeze(), map_pixels(src, name).squeeze())


@pytest.mark.parametrize("source", ["asset.glb", "asset.obj"])
@pytest.mark.parametrize("frozen", MAP_NAMES)
def test_an_untrained_map_is_exported_bit_identical(asset, tmp_path, frozen, source):
    """Import (GLB, or OBJ + MTL with map_Kd / map_Pr / map_Pm / norm) → the other three maps changed as
    training would → export: ``frozen`` is the input's pixels exactly, in the GLB and in the map file,
    and the trained maps differ."""
    from castex.images import read_image
    from castex.stages import export
    from castex.stages.texturing import _with_frozen_pixels

    mesh, out = _imported(asset["out"] / source, tmp_path)
    init = PBRMaps.load(out["maps"])
    trained = [n for n in MAP_NAMES if n != frozen]
    result = init.clone()
    g = torch.Generator().manual_seed(1)
    for name in trained:  # what a stage-II step does to a trained map: new values, projected
        t = getattr(result, name)
        t.add_(0.2 * torch.rand(t.shape, generator=g) - 0.1)
    result = PBRMaps(**result.tensors()).project_(trained)
    saved = _with_frozen_pixels(result, init, trained).save(tmp_path / "stage_2" / "maps.pt")
    refined = export.run(mesh, saved, asset["export_cfg"], tmp_path / "refined", metadata={})

    before, after = glb_images(asset["glb"]), glb_images(Path(refined["glb"]))
    np.testing.assert_array_equal(map_pixels(after, frozen), map_pixels(before, frozen))
    file = {"kd": "albedo"}.get(frozen, frozen)
    np.testing.assert_array_equal(read_image(Path(refined[file])), read_image(map_file(asset["out"], file)))
    for name in trained:
        assert not np.array_equal(map_pixels(after, name), map_pixels(before, name)), name


def test_the_float_path_alone_would_not_be_bit_identical(asset, tmp_path):
    """Why the file pixels travel (PBRMaps.encoded): re-encoding the imported normal map from floats
    (renormalize, quantize) changes texels; 8-bit sRGB albedo happens to round-trip."""
    from castex.export.maps import encode_maps, quantize

    _, out = _imported(asset["glb"], tmp_path)
    maps = PBRMaps.load(out["maps"])
    enc = encode_maps(maps.without_encoded())
    src = glb_images(asset["glb"])
    assert np.array_equal(quantize(enc["albedo"], 8), src["base_color"])
    assert not np.array_equal(quantize(enc["normal"], 8), src["normal"])


def test_missing_maps_take_the_initial_values_with_a_warning(spot_obj, tmp_path):
    import json

    cfg = load_config("smoke")  # spot.obj's MTL has map_Kd only, 1024²
    _, out = _imported(spot_obj, tmp_path, cfg)
    maps = PBRMaps.load(out["maps"])
    report = json.loads(Path(out["report"]).read_text())
    assert report["defaulted"] == ["roughness", "metallic", "normal"]
    assert "DESIGN §4 initial values" in report["warnings"][0]
    assert maps.size == (1024, 1024)
    assert (maps.roughness == cfg.texture.init_roughness).all() and (maps.metallic == cfg.texture.init_metallic).all()
    assert (maps.normal == torch.tensor([0.0, 0.0, 1.0])).all()
    assert sorted(maps.encoded) == ["kd"]


def test_resize_inputs_resamples_to_texture_size(asset, tmp_path):
    cfg = load_config("smoke", ["texture.size=32", "texture.resize_inputs=true"])
    _, out = _imported(asset["glb"], tmp_path, cfg)
    maps = PBRMaps.load(out["maps"])
    assert maps.size == (32, 32) and maps.encoded == {}  # resampled: no file pixels to write back


def test_train_names_map_to_config_names():
    from castex import api
    from castex.errors import ConfigError

    assert api.train_maps("roughness, metallic") == ["roughness", "metallic"]
    assert api.train_maps(["normal", "albedo"]) == ["kd", "normal"]
    with pytest.raises(ConfigError, match="'kd'"):
        api.train_maps("kd")  # users say albedo


def test_refine_asset_pipeline_is_declared():
    from castex.stages import dag

    nodes = dag.plan("refine_asset", load_config("smoke"), {"prompt": "a cow"}, {"mesh": __file__})
    by_name = {n.stage.name: n for n in nodes}
    assert "import_asset" in by_name and "stage_1" not in by_name and "import_diffuse" not in by_name
    assert by_name["stage_2"].sources["input_maps"] == "import_asset.maps"
    assert by_name["import_asset"].sources == {"uv_mesh": "unwrap.mesh"}


@pytest.mark.slow
def test_refine_castex_glb_training_roughness_metallic_keeps_albedo_and_normal(spot_obj, tmp_path):
    """Issue #16 acceptance: texture Spot with the smoke preset, refine that GLB with --train roughness,metallic:
    albedo and normal bit-identical to the input's (GLB images and map files), roughness and metallic changed."""
    from castex.images import read_image

    quick = ["--preset", "smoke", "--set", "export.turntable=false", "--set", "export.contact_sheet=false",
             "--set", "stage_1.views_per_step=1", "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64",
             "--set", "qa.resolution=64"]
    first = tmp_path / "textured"
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(first), *quick, "--set", "stage_1.steps=4",
                      "--set", "stage_2.steps=2", "--set", "texture.size=64")  # 64²: the refine keeps its size
    assert proc.returncode == 0, proc.stdout + proc.stderr
    second = tmp_path / "refined"
    proc = castex_cli("refine", str(first / "asset.glb"), "a cow", "-o", str(second), "--train", "roughness,metallic",
                      *quick, "--set", "stage_2.steps=3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "import_asset" in proc.stdout and "stage_1" not in proc.stdout
    before, after = glb_images(first / "asset.glb"), glb_images(second / "asset.glb")
    for name in ("kd", "normal"):
        np.testing.assert_array_equal(map_pixels(after, name), map_pixels(before, name))
    for name in ("roughness", "metallic"):
        assert not np.array_equal(map_pixels(after, name), map_pixels(before, name)), name
    for file in ("albedo", "normal"):
        np.testing.assert_array_equal(read_image(map_file(second, file)), read_image(map_file(first, file)))
    for file in ("roughness", "metallic"):
        assert not np.array_equal(read_image(map_file(second, file)), read_image(map_file(first, file)))
    start = torch.load(second / "import_asset" / "maps.pt", weights_only=True)
    assert tuple(start["kd"].shape[:2]) == before["base_color"].shape[:2]  # the asset's size, not resampled
