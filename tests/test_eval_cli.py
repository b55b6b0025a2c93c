"""`castex eval` end to end: run folder + reference GLBs → renders, FID/KID, the table.

Known answers: the run's asset.glb and the reference are the same GLB rendered
with the same deterministic Cycles settings, so the two image sets are identical
and FID is 0; against a *different* reference (Spot with its texture tinted), FID and
KID equal an independent computation on the same render files (straight-alpha
compositing, Pillow bicubic, scipy's FID closed form and numpy's unbiased MMD², in
tests/test_eval_paper_metrics.py), so a bug on both sides cannot cancel; runtime is the sum of the manifest's stage seconds without
`evaluate`; size comes from the run's config.yaml (M+L → 400M+1.2B).
"""

from __future__ import annotations

import csv
import io
import json
import shutil

import numpy as np
import pytest
import trimesh
from PIL import Image
from typer.testing import CliRunner

from castex.cli import app
from castex.config import load_config



pytestmark = pytest.mark.usefixtures("bpy_python")  # skips without bpy in a plain pytest; fails under --require-tools (make test)

FAST = ["--samples", "1", "--resolution", "64", "--set", "eval.denoise=false", "--feature-extractor", "random"]


@pytest.fixture(scope="module")
def run_and_reference(tmp_path_factory, spot_obj):
    root = tmp_path_factory.mktemp("cli_eval")
    run = root / "spot-mpl"
    run.mkdir()
    trimesh.load(spot_obj, process=False).export(run / "asset.glb")
    (run / "config.yaml").write_text(load_config("m+l").to_yaml())
    (run / "manifest.json").write_text(json.dumps({"schema": "castex.manifest/1", "stages": {
        "stage_1": {"status": "ok", "seconds": 12.0}, "stage_2": {"status": "ok", "seconds": 30.0},
        "export": {"status": "ok", "seconds": 1.5}, "evaluate": {"status": "ok", "seconds": 500.0}}}))
    ref = root / "reference"
    ref.mkdir()
    shutil.copy(run / "asset.glb", ref / "spot.glb")
    return run, ref, root / "out"


def test_castex_eval_writes_the_table(run_and_reference):
    run, ref, out = run_and_reference
    res = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(out)] + FAST)
    assert res.exit_code == 0, res.output
    assert len(list((run / "eval" / "views").glob("view_*.png"))) == 20
    assert len(list((out / "reference" / "spot" / "eval" / "views").glob("view_*.png"))) == 20
    a = np.asarray(Image.open(run / "eval" / "views" / "view_07.png"))
    b = np.asarray(Image.open(out / "reference" / "spot" / "eval" / "views" / "view_07.png"))
    assert a.shape == (64, 64, 4) and np.array_equal(a, b)  # same GLB, same settings, deterministic
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    ours = rows[0]
    assert ours["method"] == "spot-mpl" and ours["size"] == "400M+1.2B"
    assert abs(float(ours["FID"])) < 1e-6
    assert float(ours["runtime_s"]) == pytest.approx(43.5)
    assert "random-cnn" in ours["notes"] and "TEST-ONLY" in ours["notes"]
    assert any(r["method"] == "CasTex XL+L (paper)" for r in rows)
    md = (out / "results.md").read_text()
    assert "| spot-mpl | 400M+1.2B | 0.00 |" in md and "44 s" in md
    assert "| method | size | FID | KID×1e3 (deg 4) | KID×1e3 (deg 3) | runtime | Blender | notes |" in res.output
    assert "## Protocol `castex`" in md and "NOT comparable" in md  # the default protocol, labelled
    assert md.index("## Protocol `castex`") < md.index("spot-mpl") < md.index("## Protocol `paper`") < md.index("(paper)")
    assert ours["protocol"] == "castex" and ours["blender"] == doc_blender(run)
    doc = json.loads((out / "results.json").read_text())
    assert doc["methods"][0]["scores"]["n_real"] == 20 and doc["methods"][0]["scores"]["n_fake"] == 20


def test_castex_eval_against_another_asset_equals_an_independent_computation(run_and_reference, tmp_path):
    from test_eval_paper_metrics import features, fid, kid

    run, _, _ = run_and_reference
    ref = tmp_path / "tinted"
    ref.mkdir()
    spot = trimesh.load(run / "asset.glb", force="mesh", process=False)
    img = np.asarray(spot.visual.material.baseColorTexture.convert("RGB"), dtype=np.float32)
    spot.visual.material.baseColorTexture = Image.fromarray((img * [1.0, 0.55, 0.4]).astype(np.uint8))
    spot.export(ref / "spot_tinted.glb")
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(out)] + FAST)
    assert res.exit_code == 0, res.output
    ours = [np.asarray(Image.open(p)) for p in sorted((run / "eval" / "views").glob("view_*.png"))]
    theirs = [np.asarray(Image.open(p)) for p in sorted((out / "reference" / "spot_tinted" / "eval" / "views").glob("view_*.png"))]
    assert len(ours) == len(theirs) == 20 and ours[0].shape == (64, 64, 4)
    real, fake = features(theirs, "BICUBIC"), features(ours, "BICUBIC")  # the castex protocol's resize
    want_fid, want_kid = fid(real, fake), kid(real, fake, 3)  # castex protocol: torchmetrics' degree 3
    green = [float(np.mean(v[..., 1][v[..., 3] == 255])) for v in (ours[0], theirs[0])]
    assert green[1] < 0.8 * green[0]  # the reference really is tinted
    assert want_fid > 0.05  # measured 0.121 (random-CNN features); ≫ the 1e-6 of identical sets
    scores = json.loads((out / "results.json").read_text())["methods"][0]["scores"]
    assert scores["fid"] == pytest.approx(want_fid, rel=1e-5)
    assert scores["kid"] == pytest.approx(want_kid, rel=1e-6) and scores["kid_subset_size"] == 20


def doc_blender(run_dir) -> str:
    return json.loads((run_dir / "eval" / "eval.json").read_text())["blender"]


def test_castex_eval_reuses_renders(run_and_reference):
    run, ref, out = run_and_reference
    before = (run / "eval" / "eval.json").stat().st_mtime_ns
    res = CliRunner().invoke(app, ["eval", str(run), "-o", str(out)] + FAST)
    assert res.exit_code == 0, res.output
    assert (run / "eval" / "eval.json").stat().st_mtime_ns == before  # nothing re-rendered
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    assert rows[0]["FID"] == "" and float(rows[0]["runtime_s"]) == pytest.approx(43.5)


def test_castex_eval_errors_are_friendly(tmp_path):
    res = CliRunner().invoke(app, ["eval", str(tmp_path / "nope")] + FAST)
    assert res.exit_code == 2 and "run folder not found" in res.output
    (tmp_path / "empty").mkdir()
    res = CliRunner().invoke(app, ["eval", str(tmp_path / "empty")] + FAST)
    assert res.exit_code == 2 and "no asset.glb" in res.output


def test_missing_inception_weights_fail_before_rendering(tmp_path, spot_obj, no_inception_weights):


    run, ref = tmp_path / "run", tmp_path / "ref"
    run.mkdir()
    ref.mkdir()
    trimesh.load(spot_obj, process=False).export(run / "asset.glb")
    shutil.copy(run / "asset.glb", ref / "spot.glb")
    no_inception_weights()
    res = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(tmp_path / "out")])
    assert res.exit_code == 2 and "--inception-weights" in res.output
    assert not (run / "eval").exists()  # nothing was rendered


def test_paper_protocol_with_another_hdri_and_an_external_blender(tmp_path, spot_obj, sky_hdr, bpy_python):
    """`--protocol paper --hdri <not the public file>` runs, and every row's notes carry the warning;
    `--blender-executable` with the bpy venv's Python standing in for `blender` (it is run as
    `EXE -b -P blender_render.py -- --job FILE`, so the script must read its arguments after `--`),
    and the version it reports is in the row."""
    run, ref = tmp_path / "spot", tmp_path / "ref"
    run.mkdir()
    ref.mkdir()
    trimesh.load(spot_obj, process=False).export(run / "asset.glb")
    shutil.copy(run / "asset.glb", ref / "spot.glb")
    views = tmp_path / "two_views.json"
    views.write_text(json.dumps({"camera_distance": 1.4, "views": [
        {"azimuth_deg": 45.0, "elevation_deg": 0.0}, {"azimuth_deg": 225.0, "elevation_deg": 30.0}]}))
    out = tmp_path / "out"
    res = CliRunner().invoke(app, ["eval", str(run), "--reference", str(ref), "-o", str(out), "--protocol", "paper",
                                   "--hdri", str(sky_hdr), "--blender-executable", str(bpy_python),
                                   "--samples", "2", "--resolution", "64", "--feature-extractor", "random",
                                   "--set", f"eval.views_file={views}"])
    assert res.exit_code == 0, res.output
    rep = json.loads((run / "eval" / "eval.json").read_text())
    assert rep["blender_kind"] == "executable" and rep["protocol_name"] == "paper" and rep["role"] == "method"
    ref_rep = json.loads((out / "reference" / "spot" / "eval" / "eval.json").read_text())
    assert ref_rep["role"] == "reference" and ref_rep["cycles"]["denoiser"] == "OPENIMAGEDENOISE"
    rows = list(csv.DictReader(io.StringIO((out / "results.csv").read_text())))
    ours = rows[0]
    assert ours["method"] == "spot" and ours["protocol"] == "paper"
    assert "WARNING: HDRI" in ours["notes"] and "studio_small_06_2k.hdr" in ours["notes"]
    assert ours["blender"] == rep["blender"] and rep["blender"].startswith("5.0")  # the bpy 5.0.1 venv
    assert abs(float(ours["FID"])) < 1e-6  # same GLB, same settings
    assert ours["KIDx1e3_deg4"] != "" and ours["KIDx1e3_deg3"] != ""  # both kernels, side by side
    assert ours["KIDx1e3"] == ours["KIDx1e3_deg4"]  # the public code's kernel is the paper protocol's KID
    md = (out / "results.md").read_text()
    paper_sec = md.split("## Protocol `paper`")[1]
    assert "Filmic (look None)" in paper_sec and "WARNING: HDRI" in paper_sec and "| spot |" in paper_sec
    assert "## Protocol `castex`" not in md
    doc = json.loads((out / "results.json").read_text())
    assert doc["protocol_name"] == "paper" and doc["hdri_warning"].startswith("WARNING")
