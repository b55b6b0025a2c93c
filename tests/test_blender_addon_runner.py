"""The add-on's bpy-free half (integrations/blender/castex_blender/runner.py) and its CLI/make hooks, fast."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

import pytest
from cli_helpers import run_cli

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def runner():
    path = REPO / "integrations" / "blender" / "castex_blender" / "runner.py"
    spec = importlib.util.spec_from_file_location("castex_blender_runner", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_cli_args_carry_every_panel_choice(runner, tmp_path):
    s = runner.Settings(prompt="a crate", preset="smoke", mode="texture", texture_size=512, seed=7,
                        maps=("albedo", "normal"), export_profile="blender", overrides=("stage_1.steps=3",))
    args = s.cli_args(tmp_path / "x.glb", tmp_path / "run")
    assert args[:7] == ["texture", str(tmp_path / "x.glb"), "a crate", "-o", str(tmp_path / "run"), "--preset", "smoke"]
    sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    assert sets == ["unwrap.mode=keep", "seed=7", "export.profile=blender", "texture.size=512",
                    "stage_1.train_maps=[kd, normal]", "stage_2.train_maps=[kd, normal]", "stage_1.steps=3"]
    refine = runner.Settings(prompt="p", mode="refine", texture_size=256, maps=("roughness",))
    sets = refine.set_overrides()
    assert "texture.resize_inputs=true" in sets and "stage_2.train_maps=[roughness]" in sets
    assert not any(v.startswith("stage_1.") for v in sets)


def test_castex_accepts_the_overrides_the_addon_writes(runner, tmp_path):
    """castex itself resolves the add-on's --set strings (`castex config show` exits 0 and reflects them)."""
    s = runner.Settings(prompt="p", preset="smoke", seed=3, maps=("albedo", "metallic"), texture_size=128)
    argv = [sys.executable, "-m", "castex.cli", "config", "show", "--preset", "smoke"]
    for v in s.set_overrides():
        argv += ["--set", v]
    out = run_cli(argv[3:], cwd=REPO, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0, out.stderr
    import yaml

    cfg = yaml.safe_load(out.stdout)
    assert cfg["seed"] == 3 and cfg["texture"]["size"] == 128 and cfg["unwrap"]["mode"] == "keep"
    assert cfg["stage_1"]["train_maps"] == ["kd", "metallic"] == cfg["stage_2"]["train_maps"]


def test_no_maps_is_refused(runner, tmp_path):
    with pytest.raises(runner.JobError, match="maps to train"):
        runner.Settings(prompt="p", maps=()).cli_args(tmp_path / "a.glb", tmp_path / "r")


@pytest.mark.parametrize("profile", ["unreal", "unity-urp", "unity-hdrp", "my-studio"])
def test_a_profile_the_addon_cannot_apply_is_refused_before_the_run(runner, tmp_path, profile):
    """unreal / unity-* pack roughness and metallic (ORM, mask maps): refused when the job is built, in one line,
    naming the profiles that work; the built-in profiles that write every map are accepted."""
    with pytest.raises(runner.JobError, match=rf"^error: export profile '{profile}': .* choose gltf or blender"):
        runner.Settings(prompt="p", export_profile=profile).cli_args(tmp_path / "x.glb", tmp_path / "run")
    for ok in runner.APPLIED_PROFILES:
        runner.Settings(prompt="p", export_profile=ok).cli_args(tmp_path / "x.glb", tmp_path / "run")


def test_applied_profiles_write_every_map_the_addon_needs_and_the_others_do_not(runner):
    """The add-on's list against castex's own profiles: a profile is in APPLIED_PROFILES exactly when its files
    hold separate albedo, roughness, metallic and normal maps (castex_blender.apply.NEEDED)."""
    import castex.plugins  # noqa: F401  registers the built-in profiles
    from castex.export.profiles import get_profile
    from castex.plugins import names

    needed = {"albedo", "roughness", "metallic", "normal"}
    writes_all = {n for n in names("export_profile") if needed <= {f.key for f in get_profile(n).files}}
    assert writes_all == set(runner.APPLIED_PROFILES)


def test_job_key_changes_with_any_input(runner):
    a = runner.Settings(prompt="a crate")
    assert a.key("0" * 64) == runner.Settings(prompt="a crate").key("0" * 64)
    assert a.key("0" * 64) != a.key("1" * 64)
    assert a.key("0" * 64) != runner.Settings(prompt="a crate", seed=1).key("0" * 64)


def test_progress_reads_tqdm_bars_and_progress_log_lines(runner):
    p = runner.Progress()
    p.feed("stage_1:   0%|          | 0/12 [00:00<?, ?it/s]\rstage_1:  42%|████▏     | 5/12 [00:02<00:04]\r")
    assert (p.stage, p.step, p.total) == ("stage_1", 5, 12) and p.first_step == {"stage_1": 0}
    assert p.fraction() == pytest.approx(0.5 * 5 / 12)
    p.feed("12:00:01 INFO castex.optimize stage_2: resuming from checkpoint at step 4/8\n"
           "stage_2 step 6/8 (75%) loss 1.2 t 300 ETA 0m02s\n")
    assert p.resumed == {"stage_2": 4} and (p.stage, p.step) == ("stage_2", 6)
    assert p.fraction() == pytest.approx(0.5 + 0.5 * 6 / 8)
    assert runner.error_line("noise\nerror: prompt: is empty; give one\n") == "error: prompt: is empty; give one"


def test_find_castex(runner, tmp_path, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(runner.JobError, match="no `castex` on PATH"):
        runner.find_castex("")
    venv = tmp_path / "venv"
    (venv / "bin").mkdir(parents=True)
    exe = venv / "bin" / "castex"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(0o755)
    assert runner.find_castex(str(venv)) == [str(exe)] == runner.find_castex(str(exe))
    with pytest.raises(runner.JobError, match="does not exist"):
        runner.find_castex(str(tmp_path / "missing"))


def test_config_presets_lists_the_registry():
    from castex.config import available_presets

    out = run_cli(["config", "presets"], cwd=REPO, timeout=60, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert out.returncode == 0 and out.stdout.split() == available_presets()
    assert "smoke" in out.stdout.split()


def test_make_blender_addon_builds_the_zip():
    from test_make import _dry_run

    assert _dry_run("blender-addon") == ["python -m castex.integrations.blender build -o dist"]


class _FlakyPrefectAPI:
    """A local HTTP server standing in for a Prefect API: the deployment lookup answers 200; create_flow_run
    answers ``busy`` 503s (the first with ``Retry-After``) and then 201 with a flow run."""

    def __init__(self, busy: int, retry_after: str | None = None):
        import http.server
        import json
        import threading

        self.requests: list[str] = []
        api = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def _answer(self, code: int, body: dict | None = None, headers: dict | None = None) -> None:
                data = json.dumps(body or {}).encode()
                self.send_response(code)
                for key, value in (headers or {}).items():
                    self.send_header(key, value)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):
                api.requests.append(f"GET {self.path}")
                self._answer(200, {"id": "dep-1"})

            def do_POST(self):
                self.rfile.read(int(self.headers["Content-Length"]))
                api.requests.append(f"POST {self.path}")
                n = sum(r.startswith("POST") for r in api.requests)
                if n <= busy:
                    extra = {"Retry-After": retry_after} if retry_after is not None and n == 1 else {}
                    self._answer(503, {"detail": "database is locked"}, extra)
                else:
                    self._answer(201, {"id": "run-1", "name": "crimson-cow"})

            def log_message(self, *args):
                pass

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/api"
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


@pytest.mark.parametrize("busy, retry_after, waits", [
    (0, None, []),
    (2, None, [0.5, 1.0]),
    (3, "3", [3.0, 1.0, 2.0]),  # the server's Retry-After replaces the first wait
    (1, "600", [10.0]),  # capped: the add-on waits on Blender's main thread
])
def test_prefect_job_retries_a_busy_servers_503_as_prefects_client_does(runner, monkeypatch, busy, retry_after, waits):
    """A Prefect server on SQLite answers 503 while its database is locked (seen: the add-on's Prefect-mode test
    failed on create_flow_run's 503 under a loaded suite): the add-on tries again after 0.5, 1, 2, 4 s, or the
    Retry-After, and the run is created once the server answers."""
    slept: list[float] = []
    monkeypatch.setattr(runner.time, "sleep", slept.append)
    api = _FlakyPrefectAPI(busy, retry_after)
    try:
        job = runner.PrefectJob(api.url, "texture_asset/texture-asset", {"prompt": "a cow"})
    finally:
        api.close()
    assert (job.flow_run_id, job.flow_run_name) == ("run-1", "crimson-cow")
    assert slept == waits
    assert api.requests == ["GET /api/deployments/name/texture_asset/texture-asset"] + \
        ["POST /api/deployments/dep-1/create_flow_run"] * (busy + 1)


def test_prefect_job_names_the_answer_after_its_last_retry(runner, monkeypatch):
    """Still 503 after the 4 retries (7.5 s of waits): one error line that names the call, the code and the retries."""
    slept: list[float] = []
    monkeypatch.setattr(runner.time, "sleep", slept.append)
    api = _FlakyPrefectAPI(busy=99)
    try:
        with pytest.raises(runner.JobError) as err:
            runner.PrefectJob(api.url, "texture_asset/texture-asset", {"prompt": "a cow"})
    finally:
        api.close()
    assert slept == [0.5, 1.0, 2.0, 4.0]
    assert str(err.value) == (f"error: Prefect server: {api.url}/deployments/dep-1/create_flow_run answered 503 "
                              "(also after 4 retries); check the server")
    assert sum(r.startswith("POST") for r in api.requests) == 5
