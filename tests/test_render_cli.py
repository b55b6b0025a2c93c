"""`castex render`: PNGs from the mesh's own material, from a maps folder, and clear errors."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image
from typer.testing import CliRunner

from castex.cli import app


def test_render_spot_with_its_own_texture(spot_obj, tmp_path):
    res = CliRunner().invoke(app, ["render", str(spot_obj), "-o", str(tmp_path), "--views", "2",
                                   "--resolution", "32", "--supersample", "1"])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "views.json").read_text())
    assert info["rasterizer"] == "embree" and len(info["views"]) == 2
    img = np.array(Image.open(tmp_path / "view_000.png"))
    assert img.shape == (32, 32, 3)
    assert (img[0, 0] == 255).all()  # white background by default
    obj = (img != 255).any(-1)
    assert obj.mean() > 0.1
    # spot's texture is mostly white/grey with dark patches: a textured render has contrast
    assert img[obj].std() > 20


def test_render_with_a_maps_folder(spot_obj, tmp_path):
    maps_dir = tmp_path / "maps"
    maps_dir.mkdir()
    Image.fromarray(np.full((8, 8, 3), [255, 0, 0], np.uint8)).save(maps_dir / "albedo.png")
    Image.fromarray(np.full((8, 8), 255, np.uint8)).save(maps_dir / "roughness.png")
    res = CliRunner().invoke(app, ["render", str(spot_obj), "-o", str(tmp_path / "out"), "--views", "1",
                                   "--resolution", "24", "--textures", str(maps_dir), "--background", "0", "0", "0"])
    assert res.exit_code == 0, res.output
    img = np.array(Image.open(tmp_path / "out" / "view_000.png")).astype(float)
    obj = img.sum(-1) > 0
    assert img[obj][:, 0].mean() > 3 * img[obj][:, 1].mean()  # red albedo renders red


def test_render_errors(spot_obj, tmp_path):
    res = CliRunner().invoke(app, ["render", str(spot_obj), "-o", str(tmp_path), "--views", "many"])
    assert res.exit_code == 2 and "--views" in res.output
    res = CliRunner().invoke(app, ["render", str(spot_obj), "-o", str(tmp_path), "--textures", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "textures" in res.output
    res = CliRunner().invoke(app, ["render", str(spot_obj), "-o", str(tmp_path), "--envmap", str(tmp_path / "x.hdr")])
    assert res.exit_code == 2 and "not found" in res.output
