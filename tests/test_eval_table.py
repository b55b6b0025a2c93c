"""The results table and the Objaverse manifest builder (no Blender needed)."""

from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from castex.errors import InputError
from castex.eval import objaverse, table
from castex.eval.blender_render import LENS_MM, SENSOR_MM, camera_location
from castex.eval.library import runtime_seconds


def test_markdown_and_csv_hold_paper_rows_beside_ours(tmp_path):
    ours = table.Row("spot-m", "400M", 31.234, 6.5e-3, 41.6, notes="1 objects", extra={"kid_std": 1e-4, "n_objects": 1})
    paths = table.write_tables([ours], tmp_path, title="t")
    md = paths["markdown"].read_text()
    assert "| method | size | FID | KID×1e3 (deg 4) | KID×1e3 (deg 3) | runtime | Blender | notes |" in md
    # a castex-protocol row (the default): its KID is the degree-3 kernel's
    assert "| spot-m | 400M | 31.23 | — | 6.50 | 42 s | — | 1 objects |" in md
    # DESIGN §4 numbers, KID printed ×1e3 (the public code's degree-4 kernel, Blender 3.3.21)
    assert "| CasTex XL+L (paper) | 4.3B+1.2B | 19.50 | 3.00 | — | 710 s | 3.3.21 |" in md
    assert "| SyncMVD (paper) | — | 20.30 | 2.70 | — | 55 s | 3.3.21 |" in md
    assert md.index("spot-m") < md.index("(paper)")
    rows = list(csv.DictReader(io.StringIO(paths["csv"].read_text())))
    assert len(rows) == 1 + len(table.PAPER_ROWS)
    assert rows[0]["method"] == "spot-m" and float(rows[0]["KIDx1e3"]) == pytest.approx(6.5)
    assert float(rows[0]["KID_std_x1e3"]) == pytest.approx(0.1)
    paper = {r["method"]: r for r in rows[1:]}
    assert float(paper["CasTex M (paper)"]["FID"]) == 24.6 and float(paper["CasTex M (paper)"]["runtime_s"]) == 38


def test_missing_numbers_print_as_dash():
    md = table.to_markdown([table.Row("no-ref")], include_paper=False)
    assert "| no-ref | — | — | — | — |" in md


def test_guidance_size_from_model_ids():
    assert table.guidance_size(["DeepFloyd/IF-I-M-v1.0", "DeepFloyd/IF-II-L-v1.0"]) == "400M+1.2B"
    assert table.guidance_size(["DeepFloyd/IF-I-XL-v1.0"]) == "4.3B"
    assert table.guidance_size(["castex/tiny-if-I", None]) == "tiny-if-I"
    assert table.guidance_size([]) == "—"


def test_runtime_from_manifest_stage_seconds(tmp_path):
    assert runtime_seconds(tmp_path) is None
    (tmp_path / "manifest.json").write_text(json.dumps({"stages": {
        "load": {"status": "ok", "seconds": 0.5}, "stage_1": {"status": "ok", "seconds": 10.0},
        "stage_2": {"status": "ok", "seconds": 20.0}, "evaluate": {"status": "ok", "seconds": 99.0}}}))
    assert runtime_seconds(tmp_path) == pytest.approx(30.5)




def test_objaverse_manifest_from_a_local_folder(tmp_path, objaverse_subset_csv):
    subset = objaverse_subset_csv
    rows = objaverse.read_subset(subset)
    assert len(rows) == 410 and len({r["objaverse_uid"] for r in rows}) == 410
    # a fake local Objaverse tree holding 3 of the 410 objects, in the package's shard layout
    root = tmp_path / "hf-objaverse-v1" / "glbs"
    for i, r in enumerate(rows[:3]):
        shard = root / f"000-{i:03d}"
        shard.mkdir(parents=True)
        (shard / f"{r['objaverse_uid']}.glb").write_bytes(b"glTF")
    out = tmp_path / "obj410"
    summary = objaverse.build_manifest(subset, tmp_path / "hf-objaverse-v1", out)
    assert (summary["found"], summary["missing"]) == (3, 407)
    got = list(csv.DictReader(open(out / "manifest.csv", newline="")))
    assert [g["id"] for g in got] == [r["entry"] for r in rows[:3]]
    assert [g["prompt"] for g in got] == [r["prompt"] for r in rows[:3]]
    assert all(Path(g["mesh"]).is_file() for g in got)
    links = sorted((out / "reference").iterdir())
    assert len(links) == 3 and all(os.path.islink(p) and p.resolve().is_file() for p in links)
    assert len((out / "missing.txt").read_text().split()) == 407


def test_objaverse_manifest_errors(tmp_path, objaverse_subset_csv):
    subset = objaverse_subset_csv
    with pytest.raises(InputError, match="Objaverse folder not found"):
        objaverse.build_manifest(subset, tmp_path / "nope", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="none of the 410"):
        objaverse.build_manifest(subset, tmp_path / "empty", tmp_path / "out")
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    with pytest.raises(InputError, match="lacks columns"):
        objaverse.read_subset(bad)


def test_objaverse_manifest_is_read_by_castex_batch(tmp_path, objaverse_subset_csv):
    """The manifest is the input of `castex batch` (castex_flows.library.read_manifest)."""
    from castex_flows import library
    subset = objaverse_subset_csv
    rows = objaverse.read_subset(subset)[:2]
    for r in rows:
        (tmp_path / "objs").mkdir(exist_ok=True)
        (tmp_path / "objs" / f"{r['objaverse_uid']}.glb").write_bytes(b"glTF")
    objaverse.build_manifest(subset, tmp_path / "objs", tmp_path / "out")
    assets = library.read_manifest(tmp_path / "out" / "manifest.csv")
    assert [a["id"] for a in assets] == [r["entry"] for r in rows]
    assert [a["prompt"] for a in assets] == [r["prompt"] for r in rows]


def test_camera_location_matches_viewpoint_file():
    data = json.loads((Path(__file__).resolve().parents[1] / "castex" / "data" / "castex_eval_20_viewpoints.json").read_text())
    for v in data["views"]:
        assert np.allclose(camera_location(v["azimuth_deg"], v["elevation_deg"], 1.4),
                           v["camera_location_xyz_blender_zup"], atol=1e-6)
    assert math.degrees(2 * math.atan(SENSOR_MM / 2 / LENS_MM)) == pytest.approx(49.134, abs=1e-3)


def test_metric_plugins_are_registered(tmp_path):
    from PIL import Image

    from castex import plugins

    assert {"fid", "kid"} <= set(plugins.names("metric"))
    folder = tmp_path / "imgs"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 256, (32, 32, 3), dtype="uint8")).save(folder / f"{i}.png")
    fid = plugins.get("metric", "fid")(folder, folder, feature_extractor="random", image_size=32, kid_subsets=2)
    kid = plugins.get("metric", "kid")(folder, folder, feature_extractor="random", image_size=32, kid_subsets=2)
    assert abs(fid["fid"]) < 1e-6 and "random-cnn" in fid["extractor"]
    assert set(kid) == {"kid", "kid_std", "extractor", "n_real", "n_fake"}
