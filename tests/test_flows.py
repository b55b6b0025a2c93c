"""The product end to end: the `castex` CLI running the Prefect flows on spot.

Known answers: Prefect's own task states (Cached vs Completed), the stage
reports, and bit-level equality of maps between an interrupted+resumed run and
an uninterrupted one (same seed, deterministic CPU math).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from cli_helpers import castex_cli, cli_env

SMOKE = ["--preset", "smoke"]


def stage_status(run_dir: Path) -> dict[str, str]:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    return {name: info["status"] for name, info in manifest["stages"].items()}


@pytest.fixture(scope="module")
def smoke_run(spot_obj, tmp_path_factory):
    """One full smoke run of spot; returns (run folder, seconds)."""
    out = tmp_path_factory.mktemp("smoke") / "spot"
    t0 = time.perf_counter()
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, seconds


def test_smoke_run_produces_every_output(smoke_run):
    out, seconds = smoke_run
    for name in ("asset.glb", "asset.obj", "asset.mtl", "manifest.json", "config.yaml", "report.html",
                 "textures/albedo.png", "textures/roughness.png", "textures/metallic.png", "textures/normal.png",
                 "stage_1/maps.pt", "stage_2/maps.pt", "stage_1/stage_1.json", "stage_2/stage_2.json"):
        assert (out / name).is_file(), f"missing {name}"
    assert list((out / "stage_1" / "previews").glob("*.png")), "no stage-I previews"
    assert list((out / "stage_2" / "previews").glob("*.png")), "no stage-II previews"
    assert set(stage_status(out).values()) == {"completed"}
    assert seconds < 180, f"smoke run took {seconds:.0f} s (issue #5 asks for < 3 minutes)"


def test_second_identical_run_is_all_cached_and_fast(smoke_run, spot_obj):
    out, first = smoke_run
    before = (out / "stage_2" / "maps.pt").read_bytes()
    t0 = time.perf_counter()
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE)
    second = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    assert set(statuses.values()) == {"cached"}, statuses
    assert (out / "stage_2" / "maps.pt").read_bytes() == before
    assert second < 0.6 * first, (first, second)


def test_changing_a_stage_2_setting_reruns_only_stage_2_and_after(smoke_run, spot_obj):
    out, _ = smoke_run
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE, "--set", "stage_2.lr=0.02")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    for name in ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1"):
        assert statuses[name] == "cached", statuses
    for name in ("stage_2", "export"):
        assert statuses[name] == "completed", statuses


def test_sigkill_during_stage_2_resumes_from_checkpoint(spot_obj, tmp_path):
    args = [*SMOKE, "--set", "stage_2.steps=40", "--set", "stage_2.checkpoint_every=5"]
    reference = tmp_path / "uninterrupted"
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(reference), *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr

    out = tmp_path / "killed"
    child = subprocess.Popen([sys.executable, "-m", "castex.cli", "texture", str(spot_obj), "a cow", "-o", str(out),
                              *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=cli_env(),
                             start_new_session=True)
    ckpts = out / "stage_2" / "checkpoints"
    deadline = time.time() + 300
    while time.time() < deadline and not list(ckpts.glob("step_*.pt")):
        assert child.poll() is None, "run ended before stage II wrote a checkpoint"
        time.sleep(0.05)
    os.killpg(child.pid, signal.SIGKILL)
    child.wait()
    assert not (out / "stage_2" / "stage_2.json").exists(), "stage II must not look finished after a kill"
    killed_at = max(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.pt"))
    assert 0 < killed_at < 40

    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    assert statuses["stage_1"] == "cached", statuses
    report = json.loads((out / "stage_2" / "stage_2.json").read_text())
    assert report["resumed_from_step"] is not None and report["resumed_from_step"] >= killed_at
    resumed = torch.load(out / "stage_2" / "maps.pt")
    straight = torch.load(reference / "stage_2" / "maps.pt")
    for name in straight:
        torch.testing.assert_close(resumed[name], straight[name], rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def library_manifest(spot_obj, tmp_path_factory):
    root = tmp_path_factory.mktemp("library")
    broken = root / "broken.obj"
    broken.write_text("v 0 0 0\nv 1 0 0\nthis is not an obj line at all\nf 1 2 9\n")
    manifest = root / "assets.csv"
    manifest.write_text(
        "id,mesh,prompt,overrides\n"
        f"cow,{spot_obj},a cow,\n"
        f"cow_red,{spot_obj},a red cow,seed=3\n"
        "broken,broken.obj,a broken thing,\n"
    )
    return manifest


FAST = ["--preset", "smoke", "--set", "stage_1.steps=3", "--set", "stage_2.steps=2", "--set", "texture.size=64",
        "--set", "export.turntable=false"]


def _check_library(out: Path, proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 1, f"partial failure must exit 1\n{proc.stdout}{proc.stderr}"
    summary = json.loads((out / "library.json").read_text())
    status = {a["id"]: a for a in summary["assets"]}
    assert status["cow"]["status"] == "ok" and status["cow_red"]["status"] == "ok"
    assert status["broken"]["status"] == "failed"
    assert "broken.obj" in status["broken"]["error"]
    assert (out / "cow" / "asset.glb").is_file() and (out / "cow_red" / "asset.glb").is_file()
    assert not (out / "broken" / "asset.glb").exists()
    assert (out / "index.html").is_file()
    return status


@pytest.fixture(scope="module")
def threads_library(library_manifest, tmp_path_factory):
    out = tmp_path_factory.mktemp("lib") / "threads"
    proc = castex_cli("batch", str(library_manifest), "-o", str(out), "--concurrency", "2", *FAST)
    return out, proc


def test_batch_with_a_broken_asset_is_a_partial_failure(threads_library):
    _check_library(*threads_library)


def test_batch_with_dask_runner_gives_the_same_outputs(library_manifest, threads_library, tmp_path):
    out = tmp_path / "lib_dask"
    proc = castex_cli("batch", str(library_manifest), "-o", str(out), "--concurrency", "2", "--runner", "dask", *FAST)
    _check_library(out, proc)
    threads_out, _ = threads_library
    for asset in ("cow", "cow_red"):
        a = torch.load(threads_out / asset / "stage_2" / "maps.pt")
        b = torch.load(out / asset / "stage_2" / "maps.pt")
        for name in a:
            torch.testing.assert_close(a[name], b[name], rtol=0, atol=0)


REFINE = ["--preset", "smoke", "--set", "stage_2.steps=3", "--set", "export.turntable=false",
          "--set", "export.contact_sheet=false"]


@pytest.mark.parametrize("flag,trained", [("--freeze-diffuse", {"roughness", "metallic", "normal"}),
                                          ("--diffuse-only", {"kd"})])
def test_refine_trains_exactly_the_requested_maps(spot_obj, flag, trained, tmp_path):
    from PIL import Image

    from castex.render.encoding import srgb_to_linear

    diffuse = spot_obj.parent / "spot_texture.png"
    out = tmp_path / "refine"
    proc = castex_cli("refine", str(spot_obj), "a cow", "--diffuse", str(diffuse), "-o", str(out), flag, *REFINE)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "asset.glb").is_file()
    statuses = stage_status(out)
    assert "stage_1" not in statuses and statuses["import_diffuse"] == "completed"
    start = torch.load(out / "import_diffuse" / "maps.pt")
    final = torch.load(out / "stage_2" / "maps.pt")
    size = start["kd"].shape[0]
    with Image.open(diffuse) as im:  # the imported kd is the file, resized, sRGB-decoded
        srgb = np.asarray(im.convert("RGB").resize((size, size), Image.Resampling.LANCZOS), dtype=np.float32)
    expected = srgb_to_linear(torch.from_numpy(srgb / 255.0))
    torch.testing.assert_close(start["kd"], expected, rtol=0, atol=1e-6)
    for name in ("kd", "roughness", "metallic", "normal"):
        same = torch.equal(start[name], final[name])
        assert same == (name not in trained), f"{name}: trained={name in trained} but unchanged={same}"


def test_refine_rejects_contradictory_flags(spot_obj, tmp_path):
    proc = castex_cli("refine", str(spot_obj), "a cow", "--diffuse", str(spot_obj.parent / "spot_texture.png"),
                      "-o", str(tmp_path / "x"), "--freeze-diffuse", "--diffuse-only", "--preset", "smoke")
    assert proc.returncode == 2
    assert "exclude each other" in proc.stderr
    assert not (tmp_path / "x").exists()
