"""Previews (contact sheet, turntable), manifest, report.html in headless Chromium, library index.html."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from castex.config import ExportConfig
from castex.export import manifest as manifest_mod
from castex.export import previews
from castex.export.report import VENDOR, VIEWER_JS, write_library_index, write_report
from castex.io import read_json
from castex.stages import export as export_stage
from report_checks import check_manifest_typed, open_in_chromium, stringified_values

PREVIEW_RES = 40
FRAMES = 4


@pytest.fixture(scope="session")
def preview_run(export_runs, tmp_path_factory) -> dict:
    """Spot exported with previews at a tiny size, plus a manifest and a report: a complete run folder."""
    spot = export_runs["spot"]
    run = tmp_path_factory.mktemp("export-report-run")
    cfg = ExportConfig(preview_resolution=PREVIEW_RES, turntable_frames=FRAMES, preview_supersample=1,
                       preview_device="cpu")
    outputs = export_stage.run(spot["uv_mesh"], spot["run"] / "stage_1" / "maps.pt", cfg, run,
                               metadata={"prompt": "a <b>spotted</b> cow", "seed": 3, "name": "spot"})
    stages = {"load": {"status": "ok", "seconds": 0.5}, "stage_1": {"status": "ok", "seconds": 12.25, "steps": 12},
              "export": {"status": "ok", "seconds": 1.5}}
    man = manifest_mod.write_manifest(
        run, inputs={"mesh": spot["source"], "maps": spot["run"] / "stage_1" / "maps.pt"},
        config={"export": cfg.model_dump(mode="json"), "seed": 3, "preset": "smoke",
                "render": {"envmap": "builtin:mud_road_puresky", "envmap_scale": 2.0}}, stages=stages,
        outputs={k: v for k, v in outputs.items()}, metrics={"psnr_db": 31.5}, prompt="a <b>spotted</b> cow")
    report = write_report(run)
    return {"run": run, "outputs": outputs, "manifest": man, "report": report, "stages": stages}


# ----------------------------------------------------------------- previews
def test_contact_sheet_shows_the_20_views(preview_run):
    sheet = np.asarray(Image.open(preview_run["outputs"]["contact_sheet"]).convert("RGB")).astype(np.int64)
    pad = 2
    assert sheet.shape == (4 * (PREVIEW_RES + pad) + pad, 5 * (PREVIEW_RES + pad) + pad, 3)
    for i in range(20):
        r, c = divmod(i, 5)
        tile = sheet[pad + r * (PREVIEW_RES + pad):][:PREVIEW_RES, pad + c * (PREVIEW_RES + pad):][:, :PREVIEW_RES]
        not_white = (np.abs(tile - 255).sum(-1) > 30).mean()
        assert 0.03 < not_white < 0.9, f"view {i}: object covers {not_white:.3f} of the tile"
        assert tile[0, 0].tolist() == [255, 255, 255]  # corners are white background


def test_turntable_frames_differ_and_loop(preview_run):
    im = Image.open(preview_run["outputs"]["turntable"])
    assert im.n_frames == FRAMES and im.info.get("loop") == 0
    frames = []
    for k in range(FRAMES):
        im.seek(k)
        frames.append(np.asarray(im.convert("RGB")).astype(np.int64))
    assert frames[0].shape == (PREVIEW_RES, PREVIEW_RES, 3)
    # the asset turns: consecutive frames (90° apart) differ
    for a, b in zip(frames, frames[1:]):
        assert np.abs(a - b).mean() > 2.0


def test_turntable_cameras_orbit_at_eval_distance():
    from castex.camera import eval_cameras

    cams = previews.turntable_cameras(8, 20.0)
    ev = eval_cameras(2.0)
    np.testing.assert_allclose(cams.eye.norm(dim=1).numpy(), float(ev.eye[0].norm()), rtol=1e-5)
    np.testing.assert_allclose(cams.azimuth_deg.numpy(), np.arange(8) * 45.0, atol=1e-4)
    # elevation 20°: eye height = r sin 20°
    np.testing.assert_allclose(cams.eye[:, 1].numpy(), float(ev.eye[0].norm()) * np.sin(np.radians(20)), rtol=1e-4)


def test_grid_layout():
    imgs = np.stack([np.full((3, 4, 3), i, np.uint8) for i in range(7)])
    g = previews.grid(imgs, columns=5, pad=1)
    assert g.shape == (2 * 4 + 1, 5 * 5 + 1, 3)
    assert g[1, 1 + 2 * 5, 0] == 2 and g[1 + 4, 1 + 1 * 5, 0] == 6 and g[5, 16, 0] == 255


# ----------------------------------------------------------------- manifest
def test_manifest_records_hashes_versions_and_stages(preview_run):
    import castex

    doc = read_json(preview_run["manifest"])
    run = preview_run["run"]
    assert doc["schema"] == "castex.manifest/2" and doc["status"] == "ok"
    assert doc["libraries"]["torch"] == torch.__version__ and doc["libraries"]["castex"] == castex.__version__
    for key in ("diffusers", "transformers", "prefect", "trimesh"):
        assert doc["libraries"][key]
    glb = doc["outputs"]["glb"]
    assert glb["path"] == "asset.glb"  # relative to the run folder
    assert glb["sha256"] == hashlib.sha256((run / "asset.glb").read_bytes()).hexdigest()
    assert doc["outputs"]["albedo"]["path"] == "textures/T_spot_BaseColor.png"
    mesh = doc["inputs"]["mesh"]
    assert Path(mesh["path"]).is_absolute()  # outside the run folder
    assert mesh["sha256"] == hashlib.sha256(Path(mesh["path"]).read_bytes()).hexdigest()
    assert doc["stages"]["stage_1"] == {"status": "ok", "seconds": 12.25, "steps": 12}
    assert doc["metrics"] == {"psnr_db": 31.5} and doc["config"]["seed"] == 3
    assert doc["seed"] == 3 and doc["preset"] == "smoke"
    assert doc["inputs"]["prompt"] == {"text": "a <b>spotted</b> cow"}
    from castex.data import BUILTIN_ENVMAPS

    hdr = BUILTIN_ENVMAPS["builtin:mud_road_puresky"]
    assert doc["inputs"]["light"] == {"envmap": "builtin:mud_road_puresky", "name": "mud_road_puresky_1k",
                                      "scale": 2.0, "path": str(hdr.resolve()), "bytes": hdr.stat().st_size,
                                      "sha256": hashlib.sha256(hdr.read_bytes()).hexdigest()}
    check_manifest_typed(doc)
    assert manifest_mod.verify_manifest(run) == []


def test_manifest_names_the_torch_build_where_the_metadata_does_not(monkeypatch):
    """PyPI's CUDA wheel of torch 2.13.0 has ``2.13.0`` in its metadata and ``2.13.0+cu130`` as torch.__version__
    (seen in a newcomer's venv): the manifest records what torch says of itself once imported, the metadata's
    version otherwise, and the other libraries' metadata versions either way."""
    import importlib.metadata
    import sys
    import types

    real = importlib.metadata.version
    monkeypatch.setattr(manifest_mod.importlib_metadata, "version",
                        lambda name: "2.13.0" if name == "torch" else real(name))
    monkeypatch.setitem(sys.modules, "torch", types.SimpleNamespace(__version__="2.13.0+cu130"))
    with_torch = manifest_mod.library_versions()
    assert with_torch["torch"] == "2.13.0+cu130" and with_torch["numpy"] == real("numpy")
    monkeypatch.delitem(sys.modules, "torch")
    assert manifest_mod.library_versions()["torch"] == "2.13.0"


def test_manifest_records_the_procedural_studio_and_failed_runs(tmp_path):
    stages = {"load": {"status": "cached", "seconds": 0.01}, "stage_1": {"status": "failed", "seconds": 0.5,
                                                                          "error": "boom"}}
    manifest_mod.write_manifest(tmp_path, inputs={}, config={"render": {"envmap": "builtin:studio", "envmap_scale": 1.5}},
                                stages=stages, outputs={}, prompt="a chair", seed=4)
    doc = read_json(tmp_path / "manifest.json")
    assert doc["status"] == "failed" and doc["seed"] == 4 and doc["preset"] is None
    assert doc["inputs"]["light"] == {"envmap": "builtin:studio", "name": "studio", "scale": 1.5, "path": None,
                                      "sha256": None, "bytes": None}
    check_manifest_typed(doc)
    # a signal marks the same manifest (one writer: castex.export.manifest)
    from castex.export.manifest import mark_interrupted

    mark_interrupted(tmp_path, KeyboardInterrupt())
    again = read_json(tmp_path / "manifest.json")
    assert again["status"] == "interrupted" and again["interrupted"] == "KeyboardInterrupt"
    assert {k: v for k, v in again.items() if k not in ("status", "interrupted")} == \
           {k: v for k, v in doc.items() if k != "status"}


def test_stringified_values_are_found():
    """The walker the manifest tests rely on finds what it must (and only that)."""
    doc = {"stages": {"a": {"cache_hit": "False", "seconds": "1.5", "n": "12", "ok": True, "t": 0.5}},
           "inputs": {"prompt": {"text": "42"}, "x": {"v": [1, "none", "1e-3", "v2.0", "sha 12"]}},
           "libraries": {"pymeshlab": "2025.7"}, "status": "ok"}
    assert sorted(stringified_values(doc)) == sorted([
        ("stages.a.cache_hit", "False"), ("stages.a.seconds", "1.5"), ("stages.a.n", "12"),
        ("inputs.x.v[1]", "none"), ("inputs.x.v[2]", "1e-3")])


def test_manifest_notes_missing_and_changed_files(tmp_path):
    (tmp_path / "a.txt").write_text("one")
    manifest_mod.write_manifest(tmp_path, inputs={"gone": tmp_path / "nope.obj"}, config={}, stages={},
                                outputs={"a": tmp_path / "a.txt"})
    doc = read_json(tmp_path / "manifest.json")
    assert doc["inputs"]["gone"]["missing"] is True and doc["inputs"]["gone"]["sha256"] is None
    (tmp_path / "a.txt").write_text("two")
    assert manifest_mod.verify_manifest(tmp_path) == ["a"]


# ----------------------------------------------------------------- report.html
def test_report_html_references_local_files_only(preview_run):
    run = preview_run["run"]
    page = preview_run["report"].read_text()
    assert "a &lt;b&gt;spotted&lt;/b&gt; cow" in page  # the prompt is escaped
    refs = re.findall(r'(?:src|href)="([^"]+)"', page)
    assert refs
    for ref in refs:
        assert "://" not in ref and not ref.startswith("//"), f"non-local reference {ref}"
        assert (run / ref).is_file(), f"report refers to missing {ref}"
    for needed in ("textures/T_spot_BaseColor.png", "textures/T_spot_Roughness.png", "textures/T_spot_Metallic.png",
                   "textures/T_spot_Normal.png", "textures/T_spot_ORM.png",
                   "previews/contact_sheet.png", "previews/turntable.gif", "report_files/" + VIEWER_JS, "asset.glb"):
        assert needed in refs
    assert "12.25" in page and "psnr_db" in page  # timings and metrics


def test_vendored_viewer_matches_npm(node_js_dir):
    npm = node_js_dir / "node_modules" / "@google" / "model-viewer"
    # node_js_dir already skipped (plain pytest) or failed (--require-tools) when tests/js/node_modules is missing;
    # model-viewer is in the same lock file, so here its absence is a broken install
    assert (npm / "dist" / VIEWER_JS).is_file(), "tests/js/node_modules lacks @google/model-viewer: rerun scripts/setup.sh"
    version = json.loads((npm / "package.json").read_text())["version"]
    assert version in (VENDOR / "README.md").read_text()
    assert (VENDOR / VIEWER_JS).read_bytes() == (npm / "dist" / VIEWER_JS).read_bytes()
    assert (VENDOR / "LICENSE.model-viewer").is_file()


def test_report_opens_in_headless_chromium(preview_run, node_js_dir, tmp_path):
    shot = tmp_path / "viewer.png"
    res = open_in_chromium(preview_run["report"], shot, node_js_dir)
    assert res["state"] == "loaded", res
    assert res["defined"] and res["loadedProp"] is True and res["modelIsVisible"] is True
    assert res["externalRequests"] == []
    assert res["errors"] == [], res["errors"]
    assert res["images"] and all(i["ok"] for i in res["images"]), res["images"]
    # every image decodes to something: maps, contact sheet, turntable (measured variances 60..4000)
    assert all(i["variance"] > 20 for i in res["images"]), res["images"]
    img = np.asarray(Image.open(shot).convert("RGB")).astype(np.int64)
    bg = np.median(img.reshape(-1, 3), axis=0)
    differs = (np.abs(img - bg).sum(-1) > 40).mean()
    assert img.std() > 10 and differs > 0.05, f"screenshot looks blank (std {img.std():.1f}, {differs:.3f} non-bg)"


def test_report_finds_maps_by_what_export_json_names(preview_run, tmp_path):
    """Map files are whatever export.json names: its ``materials`` (per slot, by profile key), else its
    ``outputs`` by key; never a fixed file name."""
    import shutil

    from castex.io import write_json_atomic

    run = tmp_path / "renamed"
    shutil.copytree(preview_run["run"], run)
    export = read_json(run / "export.json")
    for rec in export["outputs"].values():  # as the export stage would have written it in this folder
        rec["path"] = str(run / Path(rec["path"]).relative_to(preview_run["run"]))
    originals = {}
    for key in ("albedo", "orm"):
        old = Path(export["outputs"][key]["path"])
        originals[key] = f"textures/{old.name}"
        new = run / "textures" / f"renamed_{key}.png"
        old.rename(new)
        export["outputs"][key]["path"] = str(new)
        export["materials"][0]["maps"][key] = f"textures/{new.name}"
    (run / "manifest.json").unlink()  # export.json alone names the files
    for without_materials in (False, True):
        if without_materials:  # an export.json from before profiles: the output keys
            del export["materials"]
        write_json_atomic(run / "export.json", export)
        page = write_report(run).read_text()
        refs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', page)
        assert "textures/renamed_albedo.png" in refs and "textures/renamed_orm.png" in refs, refs
        assert not set(originals.values()) & set(refs)
        assert export["outputs"]["roughness"]["path"].endswith(next(r for r in refs if "Roughness" in r))
        assert all((run / r).is_file() for r in refs)


# ----------------------------------------------------------------- loss curve
def _rgb_at(img: np.ndarray, x: float, y: float, r: int = 1) -> np.ndarray:
    """The pixels of the 3x3 block around (x, y) (row 0 = top), RGB."""
    xi, yi = int(round(x)), int(round(y))
    return img[yi - r:yi + r + 1, xi - r:xi + r + 1, :3].reshape(-1, 3).astype(np.int64)


def test_loss_curve_plots_exactly_the_history(tmp_path):
    import OpenImageIO as oiio

    from castex.export.loss_plot import LINE_RGB, plot_loss_curve

    rng = np.random.default_rng(0)
    losses = (1000 + 300 * rng.standard_normal(40)).tolist()
    losses[7] = float("nan")  # a skipped step
    history = [{"step": i + 1, "loss": v, "t": 500.0} for i, v in enumerate(losses)]
    drawn = plot_loss_curve(history, tmp_path / "loss.png", title="stage_1")
    finite = [(h["step"], h["loss"]) for h in history if np.isfinite(h["loss"])]
    assert drawn["steps"] == [s for s, _ in finite] and drawn["loss"] == [v for _, v in finite]
    assert drawn["skipped_steps"] == [8] and "mean" not in drawn  # 40 steps: no running mean (window 2)
    lo, hi = min(v for _, v in finite), max(v for _, v in finite)
    assert drawn["ylim"][0] < lo < hi < drawn["ylim"][1]
    assert drawn["xlim"][0] < 1 and drawn["xlim"][1] > 40
    buf = oiio.ImageBuf(str(tmp_path / "loss.png"))
    img = buf.get_pixels(oiio.UINT8)
    assert buf.spec().width == drawn["size"][0] and buf.spec().height == drawn["size"][1]
    assert img[..., :3].astype(float).var() > 100  # not blank
    # the curve is in the image where the data says: the lowest and the highest loss are drawn in the
    # line's colour at their positions, and the top-left corner (outside the axes) is not
    for value in (lo, hi):
        i = drawn["loss"].index(value)
        block = _rgb_at(img, *drawn["pixels"][i])
        assert np.abs(block - np.array(LINE_RGB)).sum(-1).min() <= 30, (value, block)
    assert np.abs(_rgb_at(img, 3, 3) - np.array(LINE_RGB)).sum(-1).min() > 200
    # the minimum is drawn lower in the image than the maximum, at the left-right place of its step
    p_lo, p_hi = drawn["pixels"][drawn["loss"].index(lo)], drawn["pixels"][drawn["loss"].index(hi)]
    assert p_lo[1] > p_hi[1]
    assert (p_lo[0] < p_hi[0]) == (drawn["steps"][drawn["loss"].index(lo)] < drawn["steps"][drawn["loss"].index(hi)])


def test_loss_curve_running_mean_and_empty_history(tmp_path):
    from castex.export.loss_plot import plot_loss_curve

    losses = np.linspace(10.0, 1.0, 300) + np.sin(np.arange(300))
    drawn = plot_loss_curve([{"step": i + 1, "loss": float(v)} for i, v in enumerate(losses)], tmp_path / "a.png",
                            title="stage_2")
    w = drawn["mean_window"]
    assert w == 15
    # trailing mean: numpy's cumulative sum, independently
    c = np.cumsum(np.r_[0.0, losses])
    expected = [(c[i + 1] - c[max(0, i + 1 - w)]) / min(i + 1, w) for i in range(len(losses))]
    np.testing.assert_allclose(drawn["mean"], expected, rtol=1e-12)
    assert plot_loss_curve([{"step": 1, "loss": float("nan")}], tmp_path / "b.png", title="x") is None
    assert not (tmp_path / "b.png").exists()


# ----------------------------------------------------------------- index.html
def test_library_index_lists_every_asset_with_status(preview_run, tmp_path):
    lib = tmp_path / "library"
    lib.mkdir()
    rows = [
        {"id": "spot", "prompt": "a cow", "status": "ok", "seconds": 12.5, "output": str(preview_run["run"]), "error": ""},
        {"id": "broken", "prompt": "a chair", "status": "failed", "seconds": 0.2, "output": str(lib / "broken"),
         "error": "mesh.obj: no faces <script>alert(1)</script>"},
    ]
    page = write_library_index(lib, rows).read_text()
    assert page.count('class="asset"') == 2
    assert 'data-status="ok"' in page and 'data-status="failed"' in page
    assert "no faces &lt;script&gt;" in page and "<script>alert" not in page  # the page's own review script only
    assert "1 ok" in page and "1 failed" in page
    hrefs = re.findall(r'href="([^"]+)"', page)
    report_links = [h for h in hrefs if h.endswith("report.html")]
    assert len(report_links) == 1
    target = (lib / report_links[0]) if "://" not in report_links[0] else Path(report_links[0][7:])
    assert target.resolve() == preview_run["report"].resolve()
    # relative links when the runs sit inside the library folder
    inner = lib / "spot"
    inner.mkdir()
    (inner / "report.html").write_text("<html></html>")
    page = write_library_index(lib, [{"name": "spot", "status": "ok", "run_dir": "spot"}]).read_text()
    assert 'href="spot/report.html"' in page


def test_viewer_opens_on_the_protocols_first_view(preview_run):
    """The 3D viewer's start orbit is the evaluation protocol's first view (Blender azimuth 45° = castex 135°,
    elevation 0°), not model-viewer's default from +Z (the back of the protocol's objects)."""
    views = json.loads((Path(__file__).resolve().parents[1] / "castex/data/castex_eval_20_viewpoints.json").read_text())
    first = views["views"][0]
    html = preview_run["report"].read_text()
    (orbit,) = re.findall(r'camera-orbit="([^"]+)"', html)
    theta, phi, radius = orbit.split()
    assert float(theta.removesuffix("deg")) == pytest.approx((first["azimuth_deg"] + 90.0) % 360.0, abs=0.01)
    assert float(phi.removesuffix("deg")) == pytest.approx(90.0 - first["elevation_deg"], abs=0.01)
    assert radius == "auto"
