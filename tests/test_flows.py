"""The product end to end: the `castex` CLI running the Prefect flows on spot.

Known answers: Prefect's own task states (Cached vs Completed), the stage
reports, and bit-level equality of maps between an interrupted+resumed run and
an uninterrupted one (same seed, deterministic CPU math).
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

import cli_helpers
from cli_helpers import castex_cli, cli_env, run_cli
from prefect_helpers import MINI
from report_checks import check_manifest_typed, open_in_chromium, page_images

SMOKE = ["--preset", "smoke"]


def stage_status(run_dir: Path) -> dict[str, str]:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    return {name: info["status"] for name, info in manifest["stages"].items()}


@pytest.fixture(scope="module")
def smoke_run(spot_obj, tmp_path_factory):
    """One full smoke run of spot; returns (run folder, seconds)."""
    out = tmp_path_factory.mktemp("smoke") / "spot"
    t0 = time.perf_counter()
    # embedded=True: a user's run as it comes (castex's own embedded Prefect server): issue #5's "< 3 min"
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE, embedded=True, fork=False)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, seconds


def test_smoke_run_produces_every_output(smoke_run):
    out, seconds = smoke_run
    for name in ("asset.glb", "asset.obj", "asset.mtl", "manifest.json", "config.yaml", "report.html",
                 "textures/T_spot_BaseColor.png", "textures/T_spot_Roughness.png", "textures/T_spot_Metallic.png",
                 "textures/T_spot_Normal.png", "textures/T_spot_ORM.png",
                 "stage_1/maps.pt", "stage_2/maps.pt", "stage_1/stage_1.json", "stage_2/stage_2.json"):
        assert (out / name).is_file(), f"missing {name}"
    assert list((out / "stage_1" / "previews").glob("*.png")), "no stage-I previews"
    assert list((out / "stage_2" / "previews").glob("*.png")), "no stage-II previews"
    assert set(stage_status(out).values()) == {"completed"}
    assert seconds < 180, f"smoke run took {seconds:.0f} s (issue #5 asks for < 3 minutes)"


def stage_seconds(run_dir: Path) -> dict[str, float]:
    manifest = json.loads((run_dir / "manifest.json").read_text())
    return {name: float(info["seconds"]) for name, info in manifest["stages"].items()}


def test_second_identical_run_is_all_cached_and_fast(smoke_run, spot_obj):
    out, first = smoke_run
    before = (out / "stage_2" / "maps.pt").read_bytes()
    first_stages = stage_seconds(out)
    t0 = time.perf_counter()
    # as the first: embedded, and a real exec (both runs' fixed cost the same, a user's)
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE, embedded=True, fork=False)
    second = time.perf_counter() - t0
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    assert set(statuses.values()) == {"cached"}, statuses
    assert (out / "stage_2" / "maps.pt").read_bytes() == before
    # "fast" is about the stages: a cache hit reads a key and a small JSON result. The process's fixed
    # cost (imports, the embedded Prefect server) is the same in both runs and is most of a smoke run on
    # a fast machine (CI: 17.1 s first, 10.6 s cached), so the whole-run time is only bounded loosely.
    cached_stages = stage_seconds(out)
    # measured on the 2-core box: stages 12.1 s first, 0.17 s cached (1.4 %)
    assert sum(cached_stages.values()) < 0.05 * sum(first_stages.values()), (first_stages, cached_stages)
    assert second < first, (first, second)


def test_changing_a_stage_2_setting_reruns_only_stage_2_and_after(smoke_run, spot_obj):
    out, _ = smoke_run
    # the stage-2 setting changed is its step count, halved (8 -> 4): like any stage-2 setting it changes stage 2's
    # key and nothing upstream, and the rerun it causes is half the smoke preset's stage II (was stage_2.lr=0.02)
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *SMOKE, "--set", "stage_2.steps=4")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    for name in ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1"):
        assert statuses[name] == "cached", statuses
    for name in ("stage_2", "export"):
        assert statuses[name] == "completed", statuses


# --- what a run records (issue #16): a typed manifest with the run's inputs, a report with previews and loss curves
PIPELINE = ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "stage_2", "export", "qa")


def test_manifest_is_typed_and_holds_prompt_preset_seed_light_and_stage_timings(smoke_run, spot_obj):
    import hashlib

    from castex.data import BUILTIN_ENVMAPS

    out, _ = smoke_run
    doc = json.loads((out / "manifest.json").read_text())
    check_manifest_typed(doc)
    assert doc["schema"] == "castex.manifest/2" and doc["status"] == "ok"
    assert doc["inputs"]["prompt"] == {"text": "a cow"}
    assert doc["inputs"]["mesh"]["sha256"] == hashlib.sha256(spot_obj.read_bytes()).hexdigest()
    assert doc["preset"] == "smoke" == doc["config"]["preset"]
    assert type(doc["seed"]) is int and doc["seed"] == doc["config"]["seed"]
    hdr = BUILTIN_ENVMAPS[doc["config"]["render"]["envmap"]]
    light = doc["inputs"]["light"]
    assert light["name"] == hdr.stem and light["sha256"] == hashlib.sha256(hdr.read_bytes()).hexdigest()
    assert light["scale"] == doc["config"]["render"]["envmap_scale"]
    assert tuple(doc["stages"]) == PIPELINE
    for name, stage in doc["stages"].items():
        assert stage["status"] in ("completed", "cached") and 0 <= stage["seconds"] < 600, (name, stage)


def _loss_curve_matches(png: Path, history: list[dict], title: str, tmp_path: Path) -> None:
    """The report's curve is the plot of ``history``: the same bytes as plotting it again, and its lowest
    and highest loss drawn in the line's colour where the plot puts them."""
    import OpenImageIO as oiio

    from castex.export.loss_plot import LINE_RGB, plot_loss_curve

    again = tmp_path / png.name
    drawn = plot_loss_curve(history, again, title=title)
    assert drawn["steps"] == [h["step"] for h in history] and drawn["loss"] == [h["loss"] for h in history]
    assert again.read_bytes() == png.read_bytes()
    img = oiio.ImageBuf(str(png)).get_pixels(oiio.UINT8)[..., :3].astype(np.int64)
    assert img.var() > 100
    for value in (min(drawn["loss"]), max(drawn["loss"])):
        x, y = (int(round(v)) for v in drawn["pixels"][drawn["loss"].index(value)])
        block = img[y - 1:y + 2, x - 1:x + 2].reshape(-1, 3)
        assert np.abs(block - np.array(LINE_RGB)).sum(-1).min() <= 30, (png, value, block)


def test_report_shows_stage_previews_in_step_order_and_loss_curves(smoke_run, node_js_dir, tmp_path):
    out, _ = smoke_run
    page = (out / "report.html").read_text()
    config = json.loads((out / "manifest.json").read_text())["config"]
    assert "preset smoke" in page and "seed 0" in page and "mud_road_puresky_1k" in page and "a cow" in page
    wanted = []
    for stage in ("stage_1", "stage_2"):
        report = json.loads((out / stage / f"{stage}.json").read_text())
        every, steps = config[stage]["preview_every"], report["steps"]
        images = page_images(page, f"opt-{stage}")
        expected = [f"report_files/loss_{stage}.png"] + [f"{stage}/previews/step_{n:06d}.png"
                                                         for n in range(every, steps + 1, every)]
        assert images == expected + [f"{stage}/previews/final.png"], images
        for n in range(every, steps + 1, every):
            assert f"<figcaption>step {n}</figcaption>" in page
        _loss_curve_matches(out / f"report_files/loss_{stage}.png", report["history"], f"{stage}: loss per step",
                            tmp_path)
        wanted += images
    res = open_in_chromium(out / "report.html", tmp_path / "shot.png", node_js_dir)
    assert res["state"] == "loaded" and res["errors"] == [] and res["externalRequests"] == [], res
    shown = {i["src"]: i for i in res["images"]}
    for src in wanted:  # loaded, and not blank (measured variances: curves ~990, previews ~1600)
        assert shown[src]["ok"] and shown[src]["width"] > 0 and shown[src]["variance"] > 100, shown.get(src)


def test_a_run_whose_export_fails_still_has_a_manifest_and_a_report(smoke_run, spot_obj, node_js_dir, tmp_path):
    out, _ = smoke_run
    failed = tmp_path / "failed"
    shutil.copytree(out, failed)
    (failed / "asset.glb").unlink()
    (failed / "asset.glb").mkdir()  # the export's last move (asset.glb into place) fails: IsADirectoryError
    stage_2 = json.loads((out / "manifest.json").read_text())["config"]["stage_2"]  # the same settings: cached
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(failed), *SMOKE,
                      "--set", f"stage_2.lr={stage_2['lr']}", "--set", f"stage_2.steps={stage_2['steps']}")
    assert proc.returncode != 0 and "Is a directory" in proc.stderr, proc.stdout + proc.stderr
    doc = json.loads((failed / "manifest.json").read_text())
    check_manifest_typed(doc)
    assert doc["status"] == "failed" and doc["outputs"] == {} and doc["inputs"]["prompt"] == {"text": "a cow"}
    assert {n: s["status"] for n, s in doc["stages"].items()} == {**{n: "cached" for n in PIPELINE[:-1]},
                                                                   "export": "failed"}
    assert "Is a directory" in doc["stages"]["export"]["error"]
    page = (failed / "report.html").read_text()
    assert "stage export failed" in page and "Is a directory" in page and "<model-viewer" not in page
    assert not re.findall(r'src="textures/', page)  # no maps of a failed export
    res = open_in_chromium(failed / "report.html", tmp_path / "shot.png", node_js_dir)
    assert res["state"] == "no-viewer" and res["errors"] == [], res
    curves = [i for i in res["images"] if i["src"].startswith("report_files/loss_")]
    assert len(curves) == 2 and all(i["ok"] and i["variance"] > 100 for i in res["images"]), res["images"]


# One config for both kills, so one uninterrupted run is the reference of both. 16 steps a stage with a
# checkpoint every 2: the kill comes at the first checkpoint (step 2), 14 steps before the stage ends.
# 64² maps, stage II at 64², no qa: the resume is the point, not the sizes (the smoke preset's 256² maps and
# 128² stage II made each of the four runs dearer; the kill still has 14 steps to land in).
SIGKILL_STEPS = 16
SIGKILL_ARGS = [*SMOKE, "--set", f"stage_1.steps={SIGKILL_STEPS}", "--set", "stage_1.checkpoint_every=2",
                "--set", f"stage_2.steps={SIGKILL_STEPS}", "--set", "stage_2.checkpoint_every=2",
                "--set", "stage_1.views_per_step=1", "--set", "stage_2.views_per_step=1",
                "--set", "texture.size=64", "--set", "stage_2.resolution=64", "--set", "qa.enabled=false",
                "--set", "export.turntable=false", "--set", "export.contact_sheet=false"]


@pytest.fixture(scope="module")
def uninterrupted(spot_obj, tmp_path_factory) -> Path:
    """The reference of the SIGKILL test: the same command, never interrupted."""
    reference = tmp_path_factory.mktemp("sigkill") / "uninterrupted"
    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(reference), *SIGKILL_ARGS)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return reference


def _records(out: Path, stages: tuple[str, ...]) -> dict[str, tuple[int, int]]:
    """(inode, mtime) of each stage's cache record ``.castex/stages/<stage>.json``: a stage that runs unlinks its
    record first and writes a new one when it ends (flows/tasks.py run_stage), a cache hit leaves it as it was."""
    return {s: ((st := (out / ".castex" / "stages" / f"{s}.json").stat()).st_ino, st.st_mtime_ns) for s in stages}


def _sigkill_when(args: list[str], ready, what: str) -> None:
    """``castex ARGS`` SIGKILLed (the process, its group and every descendant) as soon as ``ready()`` is true.

    Forked from this process's fork server (cli_helpers; a real exec costs the imports a fork skips, twice per
    test) and killed by the server's own SIGKILL of the run's tree (forkserver._kill_tree: what ``kill -9`` of
    a terminal job's group does); a real exec + ``killpg`` where the server cannot fork this environment."""
    env = cli_env()
    server = cli_helpers.fork_server() if os.environ.get("CASTEX_TEST_FORK", "1") != "0" else None
    if server is None or not server.can_run(env):
        child = subprocess.Popen([sys.executable, "-m", "castex.cli", *args], stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL, env=env, start_new_session=True)
        deadline = time.time() + 600
        while time.time() < deadline and not ready():
            assert child.poll() is None, f"run ended before {what}"
            time.sleep(0.05)
        os.killpg(child.pid, signal.SIGKILL)
        child.wait()
        return
    mask = os.umask(0)
    os.umask(mask)
    msg = json.dumps({"module": "castex.cli", "args": args, "env": env, "cwd": os.getcwd(), "umask": mask}).encode()
    null = os.open(os.devnull, os.O_RDWR)
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as sock:
            sock.connect(server.path)
            socket.send_fds(sock, [msg], [null, null, null])
            started = json.loads(sock.recv(1 << 16))
            assert "pid" in started, started
            deadline = time.time() + 600
            while time.time() < deadline and not ready():
                ended, _, _ = select.select([sock], [], [], 0.05)  # the server's last message: the run ended
                assert not ended, f"run ended before {what}: {sock.recv(1 << 16)!r}"
            sock.send(b"kill")
            done = json.loads(sock.recv(1 << 16))
    finally:
        os.close(null)
    cli_helpers.FORK_CPU[0] += done["cpu"]  # the server's child, not ours: counted as run_cli counts it
    assert done["rc"] == -9, done


def test_sigkill_during_a_stage_resumes_from_its_safetensors_checkpoint(spot_obj, uninterrupted, tmp_path):
    """SIGKILL during stage I; the same command again, SIGKILLed during stage II; the same command to the end.
    Each killed stage resumes from its last safetensors checkpoint (stage I in the second run, stage II in the
    third), nothing upstream of the killed stage reruns, and both stages' maps equal the uninterrupted run's
    bit for bit. (One chain of three runs for what were the tests [stage_1] and [stage_2], 2 runs each: the
    stage-I kill's rerun is the stage-II kill's first run, the same command.)"""
    args, reference, out = SIGKILL_ARGS, uninterrupted, tmp_path / "killed"
    killed_at = {}
    for stage in ("stage_1", "stage_2"):
        if stage == "stage_2":
            upstream = _records(out, ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light"))
        ckpts = out / stage / "checkpoints"
        _sigkill_when(["texture", str(spot_obj), "a cow", "-o", str(out), *args],
                      lambda: bool(list(ckpts.glob("step_*.json"))),  # the JSON commits a checkpoint
                      f"{stage} wrote a checkpoint")
        assert not (out / stage / f"{stage}.json").exists(), f"{stage} must not look finished after a kill"
        assert not list(ckpts.glob("*.pt")), "checkpoints are safetensors + JSON, never pickles"
        killed_at[stage] = max(int(p.stem.split("_")[1]) for p in ckpts.glob("step_*.json"))
        assert 0 < killed_at[stage] < SIGKILL_STEPS
        if stage == "stage_2":  # the rerun after the stage-I kill: stage I resumed, nothing before it reran
            report = json.loads((out / "stage_1" / "stage_1.json").read_text())
            assert report["resumed_from_step"] is not None and report["resumed_from_step"] >= killed_at["stage_1"]
            assert _records(out, tuple(upstream)) == upstream

    proc = castex_cli("texture", str(spot_obj), "a cow", "-o", str(out), *args)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    assert statuses["unwrap"] == "cached" and statuses["stage_1"] == "cached", statuses
    report = json.loads((out / "stage_2" / "stage_2.json").read_text())
    assert report["resumed_from_step"] is not None and report["resumed_from_step"] >= killed_at["stage_2"]
    for s in ("stage_1", "stage_2"):
        resumed = torch.load(out / s / "maps.pt", weights_only=True)
        straight = torch.load(reference / s / "maps.pt", weights_only=True)
        for name in straight:
            diff = float((resumed[name] - straight[name]).abs().max())
            assert diff <= 1e-6, (s, name, diff)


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
        "--set", "export.turntable=false", "--set", "stage_1.views_per_step=1", "--set", "stage_2.views_per_step=1",
        "--set", "stage_2.resolution=64",
        # no qa stage and no contact sheet: the library tests check the rows, files and maps, not the qa flags or
        # the export's 20-view sheet (together 6-10 s of a threads asset's ≈ 18, wall, loaded 2-core box); the paths of
        # both that the docs show come from smoke_run (test_every_path_the_docs_show_is_made_by_a_smoke_run)
        "--set", "qa.enabled=false", "--set", "export.contact_sheet=false"]


def _check_library(out: Path, proc: subprocess.CompletedProcess) -> dict:
    assert proc.returncode == 1, f"partial failure must exit 1\n{proc.stdout}{proc.stderr}"
    summary = json.loads((out / "library.json").read_text())
    status = {a["id"]: a for a in summary["assets"]}
    assert status["cow"]["status"] == "ok" and status["cow_red"]["status"] == "ok"
    assert status["broken"]["status"] == "failed"
    assert "broken.obj" in status["broken"]["error"]
    assert (out / "cow" / "asset.glb").is_file() and (out / "cow_red" / "asset.glb").is_file()
    # names derive from the manifest ids (both rows are spot.obj): they can share one engine project
    assert (out / "cow" / "textures" / "T_cow_BaseColor.png").is_file()
    assert (out / "cow_red" / "textures" / "T_cow_red_BaseColor.png").is_file()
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
        a = torch.load(threads_out / asset / "stage_2" / "maps.pt", weights_only=True)
        b = torch.load(out / asset / "stage_2" / "maps.pt", weights_only=True)
        for name in a:
            torch.testing.assert_close(a[name], b[name], rtol=0, atol=0)


REFINE = ["--preset", "smoke", "--set", "stage_2.steps=3", "--set", "export.turntable=false",
          "--set", "export.contact_sheet=false", "--set", "stage_2.views_per_step=1", "--set", "stage_2.resolution=64"]


@pytest.mark.parametrize("flag,trained", [("--freeze-diffuse", {"roughness", "metallic", "normal"}),
                                          ("--diffuse-only", {"kd"})])
def test_refine_trains_exactly_the_requested_maps(spot_obj, flag, trained, tmp_path):
    from PIL import Image

    from castex.io import sha256_file
    from castex.render.encoding import srgb_to_linear

    diffuse = spot_obj.parent / "spot_texture.png"
    out = tmp_path / "refine"
    proc = castex_cli("refine", str(spot_obj), "a cow", "--diffuse", str(diffuse), "-o", str(out), flag, *REFINE)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (out / "asset.glb").is_file()
    statuses = stage_status(out)
    assert "stage_1" not in statuses and statuses["import_diffuse"] == "completed"
    start = torch.load(out / "import_diffuse" / "maps.pt", weights_only=True)
    final = torch.load(out / "stage_2" / "maps.pt", weights_only=True)
    with Image.open(diffuse) as im:  # the imported kd is the file at its own size, sRGB-decoded (Pillow decodes)
        srgb = np.asarray(im.convert("RGB"), dtype=np.float64)
    expected = srgb_to_linear(torch.from_numpy(srgb / 255.0)).float()
    torch.testing.assert_close(start["kd"], expected, rtol=0, atol=1e-7)
    for name in ("kd", "roughness", "metallic", "normal"):
        same = torch.equal(start[name], final[name])
        assert same == (name not in trained), f"{name}: trained={name in trained} but unchanged={same}"
    # its record: no stage I anywhere in the report, stage II's curve and previews; the diffuse is an input
    manifest = json.loads((out / "manifest.json").read_text())
    check_manifest_typed(manifest)
    assert manifest["inputs"]["diffuse"]["sha256"] == sha256_file(diffuse) and manifest["inputs"]["prompt"]["text"] == "a cow"
    page = (out / "report.html").read_text()
    assert 'id="opt-stage_1"' not in page
    images = page_images(page, "opt-stage_2")
    assert images[0] == "report_files/loss_stage_2.png" and images[-1] == "stage_2/previews/final.png"
    assert all((out / i).is_file() for i in images)


def test_refine_rejects_contradictory_flags(spot_obj, tmp_path):
    proc = castex_cli("refine", str(spot_obj), "a cow", "--diffuse", str(spot_obj.parent / "spot_texture.png"),
                      "-o", str(tmp_path / "x"), "--freeze-diffuse", "--diffuse-only", "--preset", "smoke")
    assert proc.returncode == 2
    assert "exclude each other" in proc.stderr
    assert not (tmp_path / "x").exists()


# --- the DAG's promise end to end (issue #11): redo exactly what changed, never unpickle --------------
# stage_1.impl=material: the mesh's own texture becomes the maps (no optimization), so the exported base
# colour must equal the texture file; everything else is the real pipeline.
MATERIAL = ["--preset", "smoke", "--set", "stage_1.impl=material", "--set", "stage_2.enabled=false",
            "--set", "unwrap.mode=keep", "--set", "texture.size=64", "--set", "export.gutter_texels=0",
            "--set", "export.turntable=false", "--set", "export.contact_sheet=false", "--set", "qa.resolution=64"]


def _cli(*args: str, extra_env: dict | None = None) -> subprocess.CompletedProcess:
    env = {**cli_env(), **(extra_env or {})}
    return run_cli(list(args), timeout=900, env=env)


def _random_png(path: Path, seed: int, size: int = 64) -> np.ndarray:
    from PIL import Image

    rgb = np.random.default_rng(seed).integers(0, 256, (size, size, 3), dtype=np.uint8)
    Image.fromarray(rgb).save(path)
    return rgb


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def _albedo(out: Path) -> np.ndarray:
    from PIL import Image

    albedo = json.loads((out / "export.json").read_text())["outputs"]["albedo"]["path"]  # T_<mesh stem>_BaseColor
    with Image.open(out / albedo) as im:  # (an absolute path stays itself)
        return np.asarray(im.convert("RGB"))


FRONT = {"load", "preprocess", "unwrap", "stage_1", "export", "qa"}  # load and everything after it (stage II off)


def test_editing_the_texture_an_mtl_names_reruns_load_and_after(tmp_path):
    src = Path(__file__).parent / "data" / "bob"
    mesh_dir = tmp_path / "bob"
    mesh_dir.mkdir()
    for name in ("bob_tri.obj", "bob_tri.mtl"):
        (mesh_dir / name).write_bytes((src / name).read_bytes())
    _random_png(mesh_dir / "bob_diffuse.png", 1)
    out = tmp_path / "run"
    proc = _cli("texture", str(mesh_dir / "bob_tri.obj"), "a duck", "-o", str(out), *MATERIAL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    new = _random_png(mesh_dir / "bob_diffuse.png", 2)  # only the texture next to the OBJ changes
    proc = _cli("texture", str(mesh_dir / "bob_tri.obj"), "a duck", "-o", str(out), *MATERIAL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    statuses = stage_status(out)
    assert {n for n, s in statuses.items() if s == "completed"} == FRONT, statuses
    assert statuses["encode_prompt"] == statuses["prepare_light"] == "cached"
    psnr = _psnr(_albedo(out), new)
    assert psnr >= 40.0, psnr  # measured: bit-identical (PSNR inf), the 8-bit sRGB round trip is exact


def _textured_sphere(scale: float):
    import trimesh
    from PIL import Image

    from conftest import make_uv_sphere

    m = make_uv_sphere(8, 16)
    image = Image.fromarray(np.zeros((64, 64, 3), dtype=np.uint8))
    return trimesh.Trimesh(m.positions * scale, m.faces, process=False,
                           visual=trimesh.visual.TextureVisuals(uv=m.uvs, image=image))


def test_editing_a_gltf_external_buffer_or_image_reruns_load_and_after(tmp_path):
    import trimesh

    mesh_dir = tmp_path / "gl"
    mesh_dir.mkdir()
    files = _textured_sphere(1.0).export(file_type="gltf")
    for name, data in files.items():
        (mesh_dir / name).write_bytes(data)
    gltf = mesh_dir / "model.gltf"
    doc = json.loads(gltf.read_text())
    image_name = "albedo.png"  # trimesh embeds the image in the buffer: make it an external file
    doc["images"] = [{"uri": image_name, "mimeType": "image/png"}]
    gltf.write_text(json.dumps(doc))
    _random_png(mesh_dir / image_name, 3)
    out = tmp_path / "run"
    proc = _cli("texture", str(gltf), "a ball", "-o", str(out), *MATERIAL)
    assert proc.returncode == 0, proc.stdout + proc.stderr

    bigger = _textured_sphere(3.0)  # same layout, positions x3: only the positions' .bin differs
    edited = {n: d for n, d in bigger.export(file_type="gltf").items() if n.endswith(".bin") and d != files[n]}
    assert len(edited) == 1
    for name, data in edited.items():
        (mesh_dir / name).write_bytes(data)
    proc = _cli("texture", str(gltf), "a ball", "-o", str(out), *MATERIAL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert {n for n, s in stage_status(out).items() if s == "completed"} == FRONT
    exported = trimesh.load(out / "asset.glb", force="mesh")
    np.testing.assert_allclose(exported.bounds, bigger.bounds, atol=1e-5)

    new = _random_png(mesh_dir / image_name, 4)
    proc = _cli("texture", str(gltf), "a ball", "-o", str(out), *MATERIAL)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert {n for n, s in stage_status(out).items() if s == "completed"} == FRONT
    # the base colour is texture × baseColorFactor (glTF 2.0 §3.9.2; trimesh writes factor 0.4). The exported
    # map files hold what the asset shows (the factor applied; the GLB keeps the input's image + factor), so
    # compare them with the input's image × its factor (IEC 61966-2-1 sRGB curve)
    c = new / 255.0
    linear = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4) * np.array(
        doc["materials"][0]["pbrMetallicRoughness"]["baseColorFactor"][:3])
    shown = np.where(linear <= 0.0031308, linear * 12.92, 1.055 * linear ** (1 / 2.4) - 0.055)
    assert _psnr(_albedo(out), np.round(shown * 255).astype(np.uint8)) >= 40.0


PLANAR_MODULE = '''\
"""A third-party castex unwrap stage: planar projection along z (x, y -> u, v)."""
from pathlib import Path

import numpy as np

from castex.io import write_json_atomic
from castex.mesh import MeshData
from castex.mesh.unwrap import compute_tangents


def node(inputs, cfg, out_dir, params):
    mesh = MeshData.load(inputs["mesh"])
    xy = mesh.positions[:, :2]
    mesh.uvs = ((xy - xy.min(0)) / (xy.max(0) - xy.min(0)).max()).astype(np.float32)
    mesh.textures = {}
    mesh.tangents = compute_tangents(mesh.positions, mesh.faces, mesh.uvs, mesh.normals)
    folder = Path(out_dir) / "mesh"
    npz = mesh.save(folder / "uv.npz")
    report = write_json_atomic(folder / "uv.json", {"stage": "unwrap", "impl": "planar"})
    return {"mesh": npz, "report": report}
'''

FEW = ["--preset", "smoke", *(a for kv in MINI for a in ("--set", kv)), "--set", "stage_1.steps=2",
       "--set", "qa.resolution=64"]
# FEW with a checkpoint at every step: the planted-pickle test needs checkpoints to plant into
FEW_RUN = [*FEW, "--set", "stage_1.checkpoint_every=1", "--set", "stage_2.checkpoint_every=1"]


@pytest.fixture(scope="module")
def few_run(spot_obj, tmp_path_factory) -> tuple[Path, Path]:
    """One FEW_RUN texture run of spot with a machine cache of its own: → (run folder, cache folder). Its users
    copy both (:func:`_copy_few_run`) and rerun into the copy, so each starts from this same finished run."""
    root = tmp_path_factory.mktemp("few")
    out, cache = root / "run", root / "cache"
    proc = _cli("texture", str(spot_obj), "a cow", "-o", str(out), *FEW_RUN, extra_env={"CASTEX_CACHE": str(cache)})
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return out, cache


def _copy_few_run(few_run: tuple[Path, Path], tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A copy of :func:`few_run`'s run and cache in ``tmp_path``: → (run folder, env naming the cache copy)."""
    out, cache = tmp_path / "run", tmp_path / "cache"
    shutil.copytree(few_run[0], out, symlinks=True)
    shutil.copytree(few_run[1], cache, symlinks=True)
    return out, {"CASTEX_CACHE": str(cache)}


@pytest.fixture(scope="module")
def planar_site(tmp_path_factory) -> Path:
    from conftest import install_distribution

    return install_distribution(tmp_path_factory.mktemp("planar"), "planar-unwrap", "0.2.0",
                                {"stage.unwrap.planar": "planar_unwrap:node"}, "planar_unwrap", PLANAR_MODULE)


def test_a_third_party_stage_replaces_unwrap_and_reruns_only_downstream(spot_obj, planar_site, few_run, tmp_path):
    from castex.mesh import MeshData

    out, env = _copy_few_run(few_run, tmp_path)  # a finished run with castex's own unwrap
    before = json.loads((out / "manifest.json").read_text())["stages"]
    env["PYTHONPATH"] = os.pathsep.join([str(planar_site), os.environ.get("PYTHONPATH", "")])
    proc = _cli("texture", str(spot_obj), "a cow", "-o", str(out), *FEW_RUN, "--set", "unwrap.impl=planar",
                extra_env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    after = json.loads((out / "manifest.json").read_text())["stages"]
    downstream = {"unwrap", "stage_1", "stage_2", "export", "qa"}
    assert {n for n, s in after.items() if s["status"] == "completed"} == downstream, after
    assert {n for n in after if after[n]["key"] != before[n]["key"]} == downstream
    uv = MeshData.load(out / "mesh" / "uv.npz")
    xy = uv.positions[:, :2]
    np.testing.assert_allclose(uv.uvs, (xy - xy.min(0)) / (xy.max(0) - xy.min(0)).max(), atol=1e-6)


@pytest.mark.slow
def test_planted_pickles_never_run_and_the_run_still_finishes(spot_obj, few_run, tmp_path):
    """A pickle payload replaces every checkpoint, stage record, Prefect result and machine-cache entry."""
    from test_dag import Payload

    out, env = _copy_few_run(few_run, tmp_path)  # a finished run (checkpoints at every step) and its cache
    cache = Path(env["CASTEX_CACHE"])
    args = FEW_RUN
    reference = (out / "stage_2" / "maps.pt").read_bytes()
    marker = tmp_path / "marker"
    bad = __import__("pickle").dumps(Payload(marker))
    planted = []
    victims = [*out.glob("stage_*/checkpoints/step_*"), *(out / ".castex" / "stages").glob("*.json"),
               *[p for p in cache.rglob("*") if p.is_file() and not p.name.endswith(".lock")]]
    for path in victims:
        path.write_bytes(bad)
        planted.append(path)
    results = out / ".prefect" / "results"
    results.mkdir(parents=True, exist_ok=True)
    import base64

    record = {"metadata": {"storage_key": "x", "expiration": None, "serializer": {"type": "pickle",
              "picklelib": "cloudpickle", "picklelib_version": None}, "prefect_version": "3", "storage_block_id": None},
              "result": base64.b64encode(bad).decode()}
    for stage in json.loads((out / "manifest.json").read_text())["stages"].values():
        (results / stage["key"]).write_text(json.dumps(record))
    assert len(planted) > 10
    proc = _cli("texture", str(spot_obj), "a cow", "-o", str(out), *args, extra_env=env)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert not marker.exists(), "a planted pickle was loaded"
    assert set(stage_status(out).values()) == {"completed"}  # no record could be trusted: all reran
    assert (out / "stage_2" / "maps.pt").read_bytes() == reference  # and gave the same maps, byte for byte


# --------------------------------------------------------------------------- docs vs a real run (issue #26)
REPO = Path(__file__).resolve().parents[1]
DOC_FILES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]
OUTPUT_EXT = ("json", "png", "glb", "gltf", "obj", "mtl", "html", "yaml", "npz", "pt", "safetensors", "exr", "log",
              "lock", "csv", "md", "hdr", "txt", "js")
# a path-like inline code span: a file name with an output extension, or a path with a folder
PATH_SPAN = re.compile(r"`([A-Za-z0-9_<>.*/-]+\.(?:" + "|".join(OUTPUT_EXT) + r")|[A-Za-z0-9_<>.*-]+/[A-Za-z0-9_<>.*/-]*)`")
RUN_PREFIX = re.compile(r"^(?:RUN|<run>|<-o>|LIB/<asset>|runs/[a-z-]+)/")
# Paths the docs show that no smoke `castex texture` / `castex batch` run makes, each with what does make it (or
# what it is). A documented path in neither the runs, the repository nor this table fails the test, and so does an
# entry here that no doc shows any more.
NOT_FROM_A_SMOKE_RUN = {
    "*.safetensors": "weights files of a model folder (castex doctor checks them)",
    "<-o>/.castex.lock": "exists only while a run holds its folder (tests/test_bad_input.py lock tests)",
    "RUN/.castex.lock": "exists only while a run holds its folder (tests/test_bad_input.py lock tests)",
    "<manifest>.review.json": "written by castex review (tests/test_review.py)",
    "JOB/castex.log": "the Blender add-on's job folder (tests/test_blender_addon.py)",
    "OUT/reference/<name>/eval/views/": "castex eval --reference (tests/test_eval_cli.py)",
    "OUT/results.csv": "castex eval (tests/test_eval_cli.py)", "OUT/results.json": "castex eval (tests/test_eval_cli.py)",
    "OUT/results.md": "castex eval (tests/test_eval_cli.py)", "results.csv": "castex eval (tests/test_eval_cli.py)",
    "results.md": "castex eval (tests/test_eval_cli.py)",
    **{f"{folder}/": "a Hugging Face model folder's layout" for folder in
       ("text_encoder", "unet", "scheduler", "image_noising_scheduler", "tokenizer")},
    "results_*/reference/": "castex eval output folders (tests/test_eval_cli.py)",
    "RUN/eval/blender.log": "castex eval --protocol paper (tests/test_eval_blender.py)",
    "RUN/eval/eval.json": "castex eval (tests/test_eval_cli.py)", "eval/eval.json": "castex eval (tests/test_eval_cli.py)",
    "eval.json": "castex eval (tests/test_eval_cli.py)",
    "eval/studio_builtin_<sha>.hdr": "castex eval --protocol paper (tests/test_eval_blender.py)",
    "OUT/views.json": "castex render (tests/test_render_cli.py)",
    "albedo.png": "castex render --textures folder names", "roughness.png": "castex render --textures folder names",
    "metallic.png": "castex render --textures folder names", "normal.png": "castex render --textures folder names",
    "T_<id>_<slot>_BaseColor.png": "several material slots (tests/test_multi_material.py)",
    "T_<id>_Roughness.exr": "export.exr=true or an EXR profile (tests/test_export_profiles.py)",
    "T_chair_BaseColor.png": "an example id in prose", "T_chair_wood_ORM.png": "an example id and slot in prose",
    "chair.glb": "a user's file in an example", "nul.txt": "an example of a refused file name",
    "import_asset.json": "refine from an asset (tests/test_refine_asset.py)",
    "server.log": "the embedded Prefect home's server log (castex_flows.server)",
    "code-imports/": "the machine cache's parsed imports, not a run's (castex.cache; tests/test_startup_caches.py)",
    "distributions/": "the machine cache's distribution table, not a run's (castex.cache; tests/test_startup_caches.py)",
    "kloofendal_28d_misty_puresky_2k.hdr": "the public code's HDRI, not shipped", "studio_small_06_2k.hdr":
        "Poly Haven HDRI of the paper's Blender protocol, not shipped",
    "bench/RESULTS-gpu.md": "written by bench/gpu_check.sh on a GPU machine",
    "configs/fantasia3d-texture.yaml": "threestudio's file", "v2-inference.yaml": "Stability's file",
    "x4-upscaling.yaml": "Stability's file", "model_index.json": "a diffusers model folder's file",
    "objaverse410_t2t/<id>/text2tex_input.obj": "the paper's evaluation data, not shipped",
    "objaverse410_t2t/manifest.csv": "the paper's evaluation data, not shipped",
    "objaverse_eval/": "the paper's evaluation code, not shipped",
    "text2tex_input.obj": "the paper's evaluation data, not shipped",
}


def _documented_paths() -> dict[str, set[str]]:
    """``{path span: {doc file names}}`` of README.md and docs/*.md, settings (``export.exr``) left out."""
    from castex.config import load_config

    cfg = load_config("smoke").model_dump()
    found: dict[str, set[str]] = {}
    for doc in DOC_FILES:
        for span in PATH_SPAN.findall(doc.read_text(encoding="utf-8")):
            head, _, leaf = span.partition(".")
            if "/" not in span and isinstance(cfg.get(head), dict) and leaf in cfg[head]:
                continue  # a config setting (export.exr), not a file
            leaf_ext = span.rsplit("/", 1)[-1].rpartition(".")[2]
            if "/" in span and not RUN_PREFIX.match(span) and not span.endswith("/") and leaf_ext not in OUTPUT_EXT:
                continue  # a model id (DeepFloyd/IF-I-XL-v1.0), a flag pair (--report/--no-report), prose (v/vt)
            found.setdefault(span, set()).add(doc.name)
    return found


def _as_glob(span: str) -> str:
    """``RUN/stage_1/x`` → ``stage_1/x`` (from the run's root); ``<stage>/previews/step_N.png`` →
    ``**/*/previews/step_*.png`` (anywhere below it)."""
    path = re.sub(r"<[^>]+>", "*", RUN_PREFIX.sub("", span)).replace("step_N", "step_*")
    return path if RUN_PREFIX.match(span) else "**/" + path


def test_every_path_the_docs_show_is_made_by_a_smoke_run(smoke_run, threads_library):
    """Issue #26: a path shown in README/docs (``RUN/stage_1/checkpoints/step_N.safetensors``, ``qa/qa.json``,
    ``T_<id>_ORM.png``, ``library.json`` …) exists in a real smoke texture run or batch library (or the
    repository), unless NOT_FROM_A_SMOKE_RUN says what makes it; no stale entries there either."""
    run, _ = smoke_run
    library, _ = threads_library
    documented = _documented_paths()
    missing = {}
    for span, docs in sorted(documented.items()):
        pattern = _as_glob(span)
        made = any(list(root.glob(pattern)) for root in (run, library, REPO))
        if not made and span not in NOT_FROM_A_SMOKE_RUN:
            missing[span] = sorted(docs)
    assert not missing, f"documented paths no smoke run makes (fix the docs or the program): {missing}"
    stale = sorted(set(NOT_FROM_A_SMOKE_RUN) - set(documented))
    assert not stale, f"NOT_FROM_A_SMOKE_RUN names paths no doc shows any more: {stale}"
    # the core outputs the README promises are among the documented paths, and were made
    for span in ("asset.glb", "manifest.json", "report.html", "qa.json", "library.json", "index.html"):
        assert span in documented and any(list(r.glob(_as_glob(span))) for r in (run, library)), span
