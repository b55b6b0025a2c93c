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


def test_export_previews_are_lit_like_castex_render(spot_obj, tmp_path):
    """One light for looking at results (castex.data.VIEW_LIGHT_SCALE): the contact sheet's first cell equals
    `castex render`'s first evaluation view of the same mesh and maps (they were lit ×2 and ×1 before)."""
    import numpy as np

    from castex.config import ExportConfig
    from castex.export.previews import write_previews
    from castex.images import read_image
    from castex.materials import strip_mesh
    from castex.mesh import MeshData
    from castex.render.preview import maps_from_material
    from cli_helpers import castex_cli

    out = tmp_path / "renders"
    proc = castex_cli("render", str(spot_obj), "-o", str(out), "--resolution", "64", "--supersample", "2")
    assert proc.returncode == 0, proc.stderr
    assert "render" in proc.stderr and "20/20" in proc.stderr  # castex render shows its progress (it was silent)
    view0 = read_image(out / "view_000.png")[..., :3].astype(np.float64)
    (uv_npz,) = [p for p in (out / ".castex-render").rglob("*.npz") if p.parent.name == "mesh" and "uv" in p.name]
    mesh = MeshData.load(uv_npz)
    written = write_previews(strip_mesh(mesh), maps_from_material(mesh),
                             ExportConfig(preview_resolution=64, preview_supersample=2, turntable=False,
                                          preview_device="cpu"), tmp_path / "previews")
    cell0 = read_image(written["contact_sheet"])[2:66, 2:66, :3].astype(np.float64)
    covered = (view0 < 250).any(axis=-1)
    assert covered.mean() > 0.05, covered.mean()  # spot is in view, not a blank white tile
    diff = np.abs(cell0 - view0)
    assert diff.max() <= 1.0, (diff.mean(), diff.max())  # measured: identical (0.0); ×2 light differs by tens of levels
