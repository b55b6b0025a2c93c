"""castex's Blender extension (integrations/blender/castex_blender), driven in a real headless bpy 5.0.

One bpy session (tests/blender_addon_session.py, run by the bpy venv's Python with PYTHONPATH
stripped) installs the extension from the zip `python -m castex.integrations.blender build`
writes and runs the operator `castex.texture_selected` synchronously (its test hook) on a
moved/rotated/scaled, bevelled cube and on a two-material cube, next to an unselected
bystander. castex runs as a real subprocess: this environment's castex CLI behind a small
`castex` wrapper script (the only place our PYTHONPATH goes; the run itself is forked from the
tests' CLI fork server, see castex_wrapper), with the `smoke` preset and the tiny models. Known answers: Blender's own state read back after each press, castex's exit
status, its run folder's manifest and stage reports.

To keep the suite fast the cube's run is the cancelled one resumed, and the cached press reuses
the two-material run: two smoke runs in all (plus one in the Prefect test).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

from cli_helpers import FORK_CPU, fork_server, run_cli
from prefect_helpers import REPO

pytestmark = pytest.mark.slow
SESSION = Path(__file__).with_name("blender_addon_session.py")
# the smoke preset, shortened where the add-on does not care (stage I keeps 8 steps and its checkpoint
# every 4: the cancel test stops it after step 5); previews and the qa stage are not what is tested here
FAST = ["stage_1.steps=8", "stage_1.views_per_step=1", "stage_2.steps=2", "stage_2.views_per_step=1", "stage_2.resolution=64",
        "texture.size=64", "export.turntable=false", "export.contact_sheet=false", "qa.enabled=false"]
MAPS = {"castex albedo": "sRGB", "castex roughness": "Non-Color", "castex metallic": "Non-Color",
        "castex normal": "Non-Color"}


@pytest.fixture(scope="session")
def addon_zip(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("addon-dist")
    proc = subprocess.run([sys.executable, "-m", "castex.integrations.blender", "build", "-o", str(out)],
                          capture_output=True, text=True, timeout=120, cwd=REPO,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stderr
    return Path(proc.stdout.strip())


@pytest.fixture(scope="module")
def prefect_api():
    """The real Prefect API server this pytest process's CLI runs report to (prefect_helpers.CliServer: the
    app `prefect server start` serves, without its UI): castex's runs report there (no embedded server per
    run, which costs tens of seconds on a loaded machine) and the Prefect-mode test deploys to it. Not a
    `prefect server start` of this module's own: that one cost ≈ 25 CPU-s to start (measured, loaded box)."""
    from prefect_helpers import cli_server

    return cli_server()


def castex_wrapper(root: Path, tiny_cache: Path, api_url: str) -> Path:
    """A `castex` executable: this test environment's CLI with this checkout on its PYTHONPATH.

    It is `python -m castex.cli` forked from this pytest process's CLI fork server (cli_helpers, bench/forkserver.py
    `run`: the wrapper's process stays the one the add-on started, waits for the run, passes SIGINT on and exits
    with its status; a SIGKILL of it kills the run's tree), not a fresh interpreter that imports torch, Prefect,
    diffusers, ... again (≈ 4 CPU-s a castex process; a refusal of the server makes it that real exec). The forked
    runs' CPU seconds are counted as cli_helpers counts its own (:func:`count_forked_cpu`)."""
    path = root / "bin" / "castex"
    path.parent.mkdir(parents=True, exist_ok=True)
    if os.environ.get("CASTEX_TEST_FORK", "1") != "0" and sys.platform.startswith("linux"):  # as cli_helpers.run_cli
        run = (f"'{REPO / 'bench' / 'forkserver.py'}' run --cpu-log '{root / 'forked.jsonl'}' '{fork_server().path}' "
               "castex.cli")
    else:
        run = "-m castex.cli"
    path.write_text(f"#!/bin/sh\nexport PYTHONPATH='{REPO}'\nexport CASTEX_CACHE='{tiny_cache}'\n"
                    f"export PREFECT_API_URL='{api_url}'\n"
                    f"exec '{sys.executable}' {run} \"$@\"\n")
    path.chmod(0o755)
    return path


def count_forked_cpu(root: Path) -> list[dict]:
    """The castex runs of ``root``'s wrapper (forked or not); their forked CPU seconds go to cli_helpers.FORK_CPU."""
    log = root / "forked.jsonl"
    runs = [json.loads(line) for line in log.read_text().splitlines()] if log.is_file() else []
    FORK_CPU[0] += sum(r["cpu"] for r in runs)
    return runs


def run_session(bpy_python: Path, addon_zip: Path, root: Path, actions: list[dict], timeout: float = 1500) -> dict:
    """Run the bpy session on ``actions``; → its report (install results + one entry per action)."""
    job = {"zip": str(addon_zip), "report": str(root / "report.json"), "actions": actions}
    (root / "job.json").write_text(json.dumps(job))
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["BLENDER_USER_RESOURCES"] = str(root / "blender-user")  # a fresh Blender user folder: no add-on installed
    with open(root / "bpy.log", "wb") as log:
        proc = subprocess.run([str(bpy_python), str(SESSION), str(root / "job.json")], stdout=log,
                              stderr=subprocess.STDOUT, env=env, timeout=timeout)
    tail = (root / "bpy.log").read_text(errors="replace")[-3000:]
    assert proc.returncode == 0 and (root / "report.json").is_file(), tail
    report = json.loads((root / "report.json").read_text())
    assert "crash" not in report, report["crash"] + tail
    return report


@pytest.fixture(scope="module")
def session(tmp_path_factory, bpy_python, addon_zip, tiny_cache, prefect_api) -> dict:
    root = tmp_path_factory.mktemp("blender-addon")
    castex = castex_wrapper(root, tiny_cache, prefect_api.url)
    cache = root / "jobs"
    common = {"castex": str(castex), "cache": str(cache), "overrides": FAST}
    actions = [
        {**common, "scene": "cube", "prompt": ""},  # 0: castex refuses the empty prompt
        {**common, "scene": "keep", "prompt": "a wooden crate", "castex": str(root / "no" / "castex")},  # 1
        {**common, "scene": "keep", "prompt": "a wooden crate", "cancel_at": 5},  # 2: cancelled in stage I
        {**common, "scene": "keep", "prompt": "a wooden crate"},  # 3: resumes, applied
        {**common, "scene": "two_material", "prompt": "a red and blue box", "render": str(root / "render.png")},  # 4
        {**common, "scene": "restore", "prompt": "a red and blue box"},  # 5: the same inputs again: cached
    ]
    report = run_session(bpy_python, addon_zip, root, actions)
    report["root"] = root
    report["castex_runs"] = count_forked_cpu(root)
    return report


def test_build_zip_is_an_extension(addon_zip):
    with zipfile.ZipFile(addon_zip) as zf:
        names = set(zf.namelist())
        manifest = zf.read("blender_manifest.toml").decode()
    assert {"blender_manifest.toml", "__init__.py", "runner.py", "apply.py"} <= names
    assert 'id = "castex_blender"' in manifest and 'blender_version_min = "4.2.0"' in manifest
    again = subprocess.run([sys.executable, "-m", "castex.integrations.blender", "build", "-o",
                            str(addon_zip.parent / "again")], capture_output=True, text=True, cwd=REPO,
                           env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=120)
    assert Path(again.stdout.strip()).read_bytes() == addon_zip.read_bytes()  # reproducible


def test_the_builder_imports_no_torch():
    code = "import sys, castex.integrations.blender as b; print('torch' in sys.modules, 'bpy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=60,
                         env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.stdout.split() == ["False", "False"], out.stderr


def test_installs_registers_and_reenables_cleanly(session):
    inst = session["install"]
    assert inst["install"] == ["FINISHED"] and inst["enabled_after_install"]
    on = {"operator": True, "panel": True, "scene_props": True, "enabled": True}
    assert inst["registered"] == on
    assert inst["after_disable"] == {k: False for k in on}
    assert inst["after_enable"] == on
    assert session["blender"].startswith("5.0")


def test_panel_lists_castex_presets_and_profiles(session):
    from castex.config import available_presets

    first = session["actions"][0]
    assert first["preset_items"] == available_presets()  # from `castex config presets`, not a list in the add-on
    assert set(first["profile_items"]) == {"gltf", "blender"}  # the profiles whose maps go back into a material


def _unchanged(action: dict) -> None:
    assert action["after"] == action["before"]


def test_empty_prompt_is_castexs_error_and_changes_nothing(session):
    a = session["actions"][0]
    assert a["result"] == ["RuntimeError"]
    assert "error: prompt: is empty" in a["report"], a["report"]  # castex's own one-line message
    assert a["last"]["exit_code"] == 2
    assert "Traceback" not in a["report"]
    _unchanged(a)


def test_missing_castex_executable_is_an_error_report(session):
    a = session["actions"][1]
    assert a["result"] == ["RuntimeError"]
    assert "error: castex executable:" in a["report"] and "does not exist" in a["report"], a["report"]
    _unchanged(a)


def test_cancel_stops_castex_within_5_s_and_changes_nothing(session):
    a = session["actions"][2]
    assert a["result"] == ["CANCELLED"], a.get("report")
    last = a["last"]
    assert last["exit_code"] == 130 and last["status"] == "cancelled"
    assert last["cancel_seconds"] < 5.0, last
    _unchanged(a)
    run = Path(last["run_dir"])
    assert sorted((run / "stage_1" / "checkpoints").glob("step_*")), "castex kept no checkpoint"


def _slots(action: dict) -> list[dict]:
    return action["after"]["Target"]["slots"]


def _check_applied(action: dict, originals: list[str]) -> None:
    before, after = action["before"], action["after"]
    assert action["result"] == ["FINISHED"], action.get("report")
    for key in ("matrix_world", "vertices", "polygons", "uv_sha", "uv_layers", "material_indices", "modifiers"):
        assert after["Target"][key] == before["Target"][key], key
    assert after["Bystander"] == before["Bystander"]  # other objects untouched
    slots = _slots(action)
    assert len(slots) == len(originals)
    for slot, original in zip(slots, originals):
        assert slot["principled"] == 1 and slot["normal_map"] == 1
        assert {name: space for name, space, _, _ in slot["images"]} == MAPS
        assert all(packed for *_, packed in slot["images"])
        assert slot["backup"] == original and slot["backup_exists"]
        assert original in after["_materials"]
    assert len({s["name"] for s in slots}) == len(slots)  # one material per slot


def test_cube_rerun_resumes_stage_1_and_applies_in_place(session):
    cancelled, a = session["actions"][2], session["actions"][3]
    assert a["last"]["job_dir"] == cancelled["last"]["job_dir"]  # same inputs → the same job folder
    _check_applied(a, ["Material"])
    run = Path(a["last"]["run_dir"])
    stage_1 = json.loads((run / "stage_1" / "stage_1.json").read_text())
    assert stage_1["resumed_from_step"] and stage_1["resumed_from_step"] >= 4, stage_1["resumed_from_step"]
    assert a["last"]["first_step"]["stage_1"] >= stage_1["resumed_from_step"]  # the bar restarted there, not at 0
    manifest = json.loads((run / "manifest.json").read_text())
    assert manifest["stages"]["stage_1"]["status"] == "completed"


def test_two_material_object_gets_one_material_per_slot(session):
    a = session["actions"][4]
    _check_applied(a, ["Red", "Blue"])
    red, blue = (s["albedo_mean"] for s in _slots(a))
    assert red != blue  # two texture sets, not one map shared
    render = Path(a["render"])
    assert render.is_file() and render.stat().st_size > 10_000


def test_second_press_with_same_inputs_is_served_from_castexs_cache(session):
    first, again = session["actions"][4], session["actions"][5]
    assert again["before"]["Target"]["slots"][0]["name"] == "Red"  # the backups were put back
    assert again["last"]["job_dir"] == first["last"]["job_dir"]
    _check_applied(again, ["Red", "Blue"])
    manifest = json.loads((Path(again["last"]["run_dir"]) / "manifest.json").read_text())
    assert {v["status"] for v in manifest["stages"].values()} == {"cached"}, manifest["stages"]


def test_prefect_mode_runs_on_a_server_and_worker_and_applies(tmp_path, session, bpy_python, addon_zip, tiny_cache,
                                                             prefect_api):
    """The add-on's Prefect mode against a real Prefect API server (a separate process: the app `prefect
    server start` serves), prefect.yaml's texture-asset deployment and a process worker: the flow run
    appears on the server, completes, and is applied.
    It shares the session's job folders: the same cube and prompt may be served from castex's cache."""
    from prefect_helpers import start, stop

    server = prefect_api
    worker = None
    try:
        env = server.client_env(CASTEX_HOME=str(REPO), CASTEX_CACHE=str(tiny_cache),
                                CASTEX_MANIFEST=str(tmp_path / "unused.csv"), CASTEX_LIBRARY_OUT=str(tmp_path / "lib"))
        prefect = [sys.executable, "-m", "prefect", "--no-prompt"]
        for cmd in (["work-pool", "create", "castex-pool", "--type", "process"], ["deploy", "--name", "texture-asset"]):
            # `python -m prefect ...` forked from the CLI fork server (cli_helpers.run_cli), not a fresh interpreter
            proc = run_cli(["--no-prompt", *cmd], env=env, cwd=REPO, timeout=300, module="prefect")
            assert proc.returncode == 0, proc.stdout + proc.stderr
        worker = start([*prefect, "worker", "start", "--pool", "castex-pool", "--type", "process", "--limit", "1"],
                       env, tmp_path / "worker.log")
        action = {"scene": "cube", "prompt": "a wooden crate",
                  "castex": str(castex_wrapper(tmp_path, tiny_cache, server.url)),
                  "cache": str(session["root"] / "jobs"), "overrides": FAST, "run_via": "PREFECT",
                  "prefect_api_url": server.url}
        report = run_session(bpy_python, addon_zip, tmp_path, [action])
        count_forked_cpu(tmp_path)
        a = report["actions"][0]
        worker_log = (tmp_path / "worker.log").read_text(errors="replace")[-3000:]
        assert a["result"] == ["FINISHED"], (a.get("report"), worker_log)
        run = server.get(f"/flow_runs/{a['last']['flow_run_id']}")
        assert run["state_type"] == "COMPLETED"
        assert run["parameters"]["mesh"].endswith("Target.glb") and run["parameters"]["prompt"] == "a wooden crate"
        assert "unwrap.mode=keep" in run["parameters"]["overrides"]
        _check_applied(a, ["Material"])
        assert Path(a["last"]["run_dir"], "manifest.json").is_file()
    finally:
        if worker is not None:
            stop(worker)
