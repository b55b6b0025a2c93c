"""The evaluate stage: Blender Cycles renders of spot's GLB with the paper's protocol.

CI renders the 20 views at the protocol's 512² through the same code path as the
paper's settings but with 1 sample and no denoiser (the full 32-sample denoised
protocol takes minutes on 2 cores: bench/blender_vs_ours.py runs it and records
the time); a second test runs the denoiser at a tiny size. Path tracing is most of
the render's CPU (Blender's, measured on the 2-core box at load 7-10: 24.1 CPU-s at
2 samples, 13.1 at 1); at 1 sample every check below holds with more margin than at 2
(measured: coverage 0.226-0.329, RGB std ≥ 49.4 (37.6 at 2), silhouette box within
0.51 px of the projected one (1.23 at 2); atol 2.5).

Known answers: every view is RGBA 512² with a transparent background that
composites to pure white; the silhouette's bounding box equals the box of spot's
vertices projected through the protocol camera (normalize to unit extent,
distance 1.4, 35 mm lens on a 32 mm sensor, looking at the origin, Z up),
computed here independently with numpy.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from castex.config import EvalConfig
from castex.errors import ModelError
from castex.eval.blender_render import LENS_MM, SENSOR_MM, camera_location
from castex.eval.metrics import composite_on_white
from castex.eval.protocol import load_views
from castex.stages import evaluate



pytestmark = pytest.mark.usefixtures("bpy_python")  # skips without bpy in a plain pytest; fails under --require-tools (make test)


@pytest.fixture(scope="session")
def spot_glb(tmp_path_factory, spot_obj) -> Path:
    """spot with its own albedo texture as a GLB (trimesh export; the export stage's GLB is tested elsewhere)."""
    path = tmp_path_factory.mktemp("spot_glb") / "spot.glb"
    trimesh.load(spot_obj, process=False).export(path)
    return path


@pytest.fixture(scope="session")
def fast_cfg() -> EvalConfig:
    return EvalConfig(samples=1, denoise=False)


@pytest.fixture(scope="session")
def rendered(tmp_path_factory, spot_glb, fast_cfg) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("eval_run")
    report = evaluate.run(spot_glb, fast_cfg, out)
    return out, report


def _projected_bbox(glb: Path, az: float, el: float, size: int) -> tuple[float, float, float, float]:
    """Pixel bbox (x0, y0, x1, y1) of the GLB's vertices under the protocol camera (numpy, independent of Blender)."""
    v = np.asarray(trimesh.load(glb, force="mesh", process=False).vertices, dtype=np.float64)
    v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)  # glTF Y-up -> Blender Z-up: (x, -z, y)
    lo, hi = v.min(0), v.max(0)
    v = (v - (lo + hi) / 2) / (hi - lo).max()
    eye = np.array(camera_location(az, el, 1.4))
    fwd = -eye / np.linalg.norm(eye)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    rel = v - eye
    depth = rel @ fwd
    focal = (LENS_MM / SENSOR_MM) * size  # pixels
    x = size / 2 + focal * (rel @ right) / depth
    y = size / 2 - focal * (rel @ up) / depth
    return x.min(), y.min(), x.max(), y.max()


def test_renders_20_rgba_views_at_512(rendered):
    out, report = rendered
    views = sorted((out / "eval" / "views").glob("view_*.png"))
    assert [p.name for p in views] == [f"view_{i:02d}.png" for i in range(20)]
    assert report["views"] == [p.name for p in views]
    assert (out / "eval" / "eval.json").is_file()
    assert "built-in" in report["light"] and report["builtin_light"] is True
    print(f"Blender {report['blender']} on {report['device']}: {report['render_seconds']:.1f} s for 20 views "
          f"at 512², {report['protocol']['samples']} spp")
    for p in views:
        img = np.asarray(Image.open(p))
        assert img.shape == (512, 512, 4) and img.dtype == np.uint8
        alpha = img[..., 3]
        assert alpha[0, :].max() == 0 and alpha[:, 0].max() == 0  # corners/edges: background
        cover = (alpha > 127).mean()
        assert 0.05 < cover < 0.6, (p.name, cover)
        rgb = img[..., :3][alpha == 255].astype(float)
        assert rgb.std() > 10  # the texture (black patches on white/grey) is there, not a flat colour
        white = composite_on_white(img)
        assert (white[alpha == 0] == 255).all()


@pytest.mark.parametrize("index", [0, 5, 10, 14, 19])
def test_silhouette_matches_protocol_camera(rendered, spot_glb, index):
    out, _ = rendered
    views, _ = load_views()
    v = views[index]
    alpha = np.asarray(Image.open(out / "eval" / "views" / f"view_{index:02d}.png"))[..., 3]
    ys, xs = np.nonzero(alpha > 127)
    got = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    want = np.clip(_projected_bbox(spot_glb, v.azimuth_deg, v.elevation_deg, 512), 0, 512)  # the frame clips
    assert np.allclose(got, want, atol=2.5), (v, got, want)


def test_reuses_current_renders_and_notices_changes(rendered, spot_glb, fast_cfg):
    out, _ = rendered
    assert evaluate.is_current(spot_glb, fast_cfg, out)
    assert not evaluate.is_current(spot_glb, fast_cfg.model_copy(update={"samples": 3}), out)
    assert len(evaluate.view_files(out)) == 20


def test_denoised_path_and_hdri_file(tmp_path, spot_glb, sky_hdr):
    """The protocol's OpenImageDenoise path and a user HDRI, at a tiny size on two views."""
    views_file = tmp_path / "two_views.json"
    views_file.write_text(json.dumps({"camera_distance": 1.4, "views": [
        {"azimuth_deg": 45.0, "elevation_deg": 0.0}, {"azimuth_deg": 180.0, "elevation_deg": 60.0}]}))
    hdri = sky_hdr
    cfg = EvalConfig(samples=4, resolution=64, views_file=str(views_file), hdri=str(hdri))
    rep = evaluate.run(spot_glb, cfg, tmp_path / "run")
    assert rep["views"] == ["view_00.png", "view_01.png"]
    assert rep["light"] == str(hdri.resolve()) and rep["builtin_light"] is False
    job = json.loads((tmp_path / "run" / "eval" / "job.json").read_text())
    assert job["denoise"] is True and job["samples"] == 4
    img = np.asarray(Image.open(tmp_path / "run" / "eval" / "views" / "view_01.png"))
    assert img.shape == (64, 64, 4) and img[..., 3].max() == 255


def test_missing_blender_python_is_a_clear_error(tmp_path, monkeypatch, spot_glb):
    monkeypatch.setenv("CASTEX_BLENDER_PYTHON", str(tmp_path / "no-python"))
    with pytest.raises(ModelError, match="does not exist"):
        evaluate.run(spot_glb, EvalConfig(), tmp_path / "run")


def test_broken_glb_reports_blender_error(tmp_path):
    bad = tmp_path / "bad.glb"
    bad.write_bytes(b"glTF not really")
    from castex.errors import StageError

    with pytest.raises(StageError, match="failed to render"):
        evaluate.run(bad, EvalConfig(samples=1, resolution=32), tmp_path / "run")
    assert not (tmp_path / "run" / "eval" / "eval.json").exists()
