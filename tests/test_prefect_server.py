"""castex on a real Prefect server: the user's profile is honoured, and prefect.yaml deploys and runs.

Known answers come from the server's own REST API (flow/task run names and
states, artifacts, logs) and from the files the runs wrote. The server
(`prefect server start`) and the process worker are real processes started
here on a free localhost port and stopped by PID (process group).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from prefect_helpers import MINI, REPO, PrefectServer, overlaps, start, stop, upstream_names
from cli_helpers import run_cli

pytestmark = pytest.mark.slow


@pytest.fixture
def server(prefect_server):
    return prefect_server  # one server per test session (tests/conftest.py)


def _sets(values: list[str]) -> list[str]:
    return [arg for v in values for arg in ("--set", v)]


class SharedWorker:
    """ONE `prefect worker start --type process` for this module's deployment runs (each test used to start
    its own: ≈ 4 CPU-s each, and a poll before its first run). Started on first use, after that test's
    `_deploy_all` created the pool, in an empty folder: the git_clone test's entrypoint can then only come
    from the clone. The tests run one flow run at a time and each reads its own part of the log. The
    SIGTERM test (test_prefect_worker_sigterm.py) stops its worker, so it starts its own."""

    def __init__(self, root: Path):
        self.root, self.log, self.proc = root, root / "worker.log", None

    def __call__(self, env: dict[str, str]) -> tuple[subprocess.Popen, int]:
        """The worker (started with ``env`` if none runs) and the size of its log now: this test's part starts there."""
        if self.proc is None or self.proc.poll() is not None:
            work = self.root / "worker-cwd"
            work.mkdir(exist_ok=True)
            self.proc = start([sys.executable, "-m", "prefect", "--no-prompt", "worker", "start", "--pool",
                               "castex-pool", "--type", "process", "--limit", "1"], env, self.log, cwd=work)
        return self.proc, self.log.stat().st_size

    def since(self, offset: int) -> str:
        return self.log.read_bytes()[offset:].decode(errors="replace")


@pytest.fixture(scope="module")
def shared_worker(prefect_server, tmp_path_factory):
    worker = SharedWorker(tmp_path_factory.mktemp("prefect-worker"))
    yield worker
    if worker.proc is not None:
        stop(worker.proc)


def _profile_env(server: PrefectServer, tiny_cache: Path, tmp_path: Path) -> tuple[dict[str, str], Path]:
    """A user whose active Prefect profile (not the environment) names ``server``."""
    from prefect_helpers import base_env

    user_home = tmp_path / "user-prefect"
    user_home.mkdir()
    (user_home / "profiles.toml").write_text(
        f'active = "castex-test"\n\n[profiles.castex-test]\nPREFECT_API_URL = "{server.url}"\n')
    return base_env(PREFECT_HOME=str(user_home), CASTEX_CACHE=str(tiny_cache)), user_home


def test_texture_runs_on_the_server_named_in_the_users_profile(server, spot_obj, tiny_cache, tmp_path):
    """No PREFECT_API_URL in the environment: only the active profile of the user's profiles.toml names it."""
    env, user_home = _profile_env(server, tiny_cache, tmp_path)
    out = tmp_path / "spot"
    steps = MINI + ["stage_1.steps=10"]
    proc = run_cli(["texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "smoke", *_sets(steps)], env=env,
                   timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "INFO" not in proc.stderr, f"terminal floods with INFO lines:\n{proc.stderr[-2000:]}"
    assert not (user_home / "prefect.db").exists() and not (out / ".prefect" / "prefect.db").exists(), \
        "a server is configured: no embedded database may be created"

    runs = [r for r in server.flow_runs() if r["name"] == "spot · a cow"]
    assert len(runs) == 1, [r["name"] for r in server.flow_runs()]
    run = runs[0]
    assert run["state_type"] == "COMPLETED"
    names = {t["name"] for t in server.task_runs([run["id"]])}
    for stage in ("load", "preprocess", "unwrap", "encode_prompt", "prepare_light", "stage_1", "stage_2", "export"):
        assert f"{stage} · spot" in names, names
    keys = {a["key"] for a in server.artifacts() if a["flow_run_id"] == run["id"]}
    assert "castex-spot-summary" in keys, keys
    summary = next(a for a in server.artifacts() if a["key"] == "castex-spot-summary")
    assert "report.html" in summary["data"] and "| stage_1 |" in summary["data"]
    # issue #22: the asset's qa flags are in its summary (one row per flag, levels from qa/qa.json)
    from castex.qa import FLAGS as QA_FLAGS

    assert "| qa flag | level |" in summary["data"], summary["data"]
    qa_doc = json.loads((out / "qa" / "qa.json").read_text())
    assert all(f"| {flag} | {qa_doc['flags'][flag]} |" in summary["data"] for flag in QA_FLAGS), summary["data"]
    castex_logs = [entry for entry in server.logs([run["id"]]) if entry["name"].startswith("castex")]
    progress = [entry for entry in castex_logs if "stage_1 step" in entry["message"]]
    # 10 steps, one line per 10 %: exactly 10 progress lines from stage I (2 steps of stage II add 2 more)
    assert len(progress) == 10, [entry["message"] for entry in castex_logs]
    assert len(castex_logs) >= 12
    assert "ETA" in progress[0]["message"] and "loss" in progress[0]["message"]
    print(f"API evidence (CLI): {len(castex_logs)} castex log lines")

    # the parameters are the user's inputs (small, rerunnable from the UI), not the resolved config
    params = run["parameters"]
    assert params["mesh"] == str(spot_obj.resolve()) and params["preset"] == "smoke" and params["prompt"] == "a cow"
    # the CLI's --set list, a repeated key once with its last value (castex.api.overrides_from_strings)
    assert params["overrides"] == [o for o in MINI if not o.startswith("stage_1.steps=")] + ["stage_1.steps=10"]
    assert "config" not in params and len(json.dumps(params)) < 1024, params
    assert {"asset:spot", "preset:smoke", "pipeline:texture_asset", "device:cpu"} <= set(run["tags"]), run["tags"]
    config_art = [a for a in server.artifacts() if a["key"] == "castex-spot-config"]
    assert len(config_art) == 1 and "preset: smoke" in config_art[0]["data"] and "steps: 10" in config_art[0]["data"]
    assert [a["key"] for a in server.artifacts() if a["flow_run_id"] == run["id"]].count("castex-spot-summary") == 1

    # the run graph is castex.stages.dag's: every task run's inputs name exactly the runs of its upstream nodes
    from castex.config import load_config
    from castex.stages import dag

    task_runs = server.task_runs([run["id"]])
    nodes = dag.plan("texture_asset", load_config("smoke", steps), {"prompt": "a cow"}, {"mesh": spot_obj})
    expected = {n.stage.name: {src.split(".")[0] for src in n.sources.values() if not src.startswith("run.")}
                for n in nodes}
    assert upstream_names(task_runs) == expected, upstream_names(task_runs)
    assert len({t["task_key"] for t in task_runs}) == len(nodes)  # one task key per stage
    by = {t["name"].split(" · ")[0]: t for t in task_runs}
    # independent stages are submitted together: each was created (submitted to the task runner) before the
    # other finished. (Their run intervals also overlap when both do real work; here the machine cache can make
    # each a few milliseconds, so an overlap of the intervals themselves is not something the flow controls.)
    from datetime import datetime

    enc, light = by["encode_prompt"], by["prepare_light"]
    when = lambda r, k: datetime.fromisoformat(r[k])  # noqa: E731
    assert when(enc, "created") < when(light, "end_time") and when(light, "created") < when(enc, "end_time"), \
        (enc["created"], enc["start_time"], enc["end_time"], light["created"], light["start_time"], light["end_time"])
    assert "castex-gpu" in by["stage_1"]["tags"] and "castex-gpu" not in by["load"]["tags"]
    print("API evidence (CLI): task-run inputs", {k: sorted(v) for k, v in upstream_names(task_runs).items()})


def test_a_terminated_asset_run_ends_cancelled_not_running(server, spot_obj, tiny_cache, tmp_path):
    """SIGTERM (a preempted machine, `kill`) during stage I: castex stops at the next step boundary and the
    server says Cancelled (not Running forever); the CLI exits 130 and the manifest says interrupted."""
    env, _ = _profile_env(server, tiny_cache, tmp_path)
    out = tmp_path / "killed"
    child = start([sys.executable, "-m", "castex.cli", "texture", str(spot_obj), "a cow", "-o", str(out),
                   "--preset", "smoke", *_sets(MINI + ["stage_1.steps=400", "stage_1.checkpoint_every=1"])],
                  env, tmp_path / "killed.log")
    try:
        deadline = time.time() + 600
        while time.time() < deadline and not list((out / "stage_1" / "checkpoints").glob("step_*.json")):
            assert child.poll() is None, (tmp_path / "killed.log").read_text()
            time.sleep(0.2)
        os.kill(child.pid, signal.SIGTERM)
        child.wait(120)
    finally:
        stop(child)
    assert child.returncode == 130, (tmp_path / "killed.log").read_text()[-3000:]
    run = next(r for r in server.flow_runs() if r["name"] == "killed · a cow")
    assert run["state_type"] == "CANCELLED", run["state"]
    assert json.loads((out / "manifest.json").read_text())["status"] == "interrupted"


def _deploy_env(server: PrefectServer, tiny_cache: Path, manifest: Path, out: Path) -> dict[str, str]:
    return server.client_env(CASTEX_HOME=str(REPO), CASTEX_MANIFEST=str(manifest), CASTEX_LIBRARY_OUT=str(out),
                             CASTEX_CACHE=str(tiny_cache), PREFECT_WORKER_QUERY_SECONDS="2",
                             PREFECT_TASK_RUN_TAG_CONCURRENCY_SLOT_WAIT_SECONDS="1",
                             PATH=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))


def _wait_final(server: PrefectServer, run_id: str, timeout: float, watch: list[subprocess.Popen]) -> dict:
    deadline = time.time() + timeout
    while time.time() < deadline:
        run = server.get(f"/flow_runs/{run_id}")
        if run["state_type"] in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED"):
            return run
        for p in watch:
            assert p.poll() is None, f"{p.args} exited with {p.returncode}"
        time.sleep(1)
    raise AssertionError(f"flow run {run_id} not finished after {timeout} s: {run['state_type']}")


def test_prefect_yaml_deploys_and_a_worker_runs_the_library(server, shared_worker, spot_obj, tiny_cache, tmp_path):
    lib = tmp_path / "lib"
    lib.mkdir()
    (lib / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nthis is not an obj line at all\nf 1 2 9\n")
    manifest = lib / "nightly.csv"
    manifest.write_text(f"id,mesh,prompt\ncow,{spot_obj},a cow\ncow_red,{spot_obj},a red cow\nbroken,broken.obj,a broken thing\n")
    out = tmp_path / "library-out"
    env = _deploy_env(server, tiny_cache, manifest, out)
    _deploy_all(server, env)
    # "one GPU slot": the documented tag concurrency limit (docs/prefect.md), here with two assets at a time
    server.post("/concurrency_limits/", {"tag": "castex-gpu", "concurrency_limit": 1})
    worker, log_at = shared_worker(env)
    try:
        dep = server.get("/deployments/name/texture_library/nightly-library")
        run = server.post(f"/deployments/{dep['id']}/create_flow_run",
                          {"parameters": {"preset": "smoke", "overrides": MINI}})
        final = _wait_final(server, run["id"], 900, [worker])
    finally:
        httpx.delete(f"{server.url}/concurrency_limits/tag/castex-gpu", timeout=30)
    worker_log = shared_worker.since(log_at)
    assert final["state_type"] == "FAILED", (final["state"], worker_log[-3000:])
    assert "TypeError" not in worker_log and "Unexpected result" not in worker_log, worker_log[-3000:]
    assert final["state"]["message"].startswith("1 of 3 assets failed: broken:"), final["state"]["message"]
    assert final["name"].startswith("nightly · "), final["name"]

    summary = json.loads((out / "library.json").read_text())
    status = {a["id"]: a["status"] for a in summary["assets"]}
    assert status == {"cow": "ok", "cow_red": "ok", "broken": "failed"}
    for asset in ("cow", "cow_red"):
        assert (out / asset / "asset.glb").is_file() and (out / asset / "report.html").is_file()
    index = (out / "index.html").read_text()
    assert "cow_red" in index and "broken" in index

    runs = {r["name"]: r for r in server.flow_runs() if r.get("parent_task_run_id") or r["id"] == run["id"]}
    assert runs["cow · a cow"]["state_type"] == "COMPLETED"
    assert runs["cow_red · a red cow"]["state_type"] == "COMPLETED"
    assert runs["broken · a broken thing"]["state_type"] == "FAILED"
    keys = [a["key"] for a in server.artifacts() if a["flow_run_id"] in {r["id"] for r in runs.values()}]
    for asset in ("cow", "cow-red", "broken"):
        assert keys.count(f"castex-{asset}-summary") == 1, keys  # one summary per asset, failed or not
    broken = next(a for a in server.artifacts() if a["key"] == "castex-broken-summary")
    # refused by the pre-flight (castex.validate) before any stage: the error, and an empty stage table
    assert "castex · broken: failed" in broken["data"] and "could not read the file as OBJ" in broken["data"]
    assert "| stage | status |" in broken["data"], broken["data"]
    # the failed asset's task row is red like its subflow, the others green
    asset_tasks = {t["name"]: t for t in server.task_runs([run["id"]])}
    assert asset_tasks["asset · broken"]["state_type"] == "FAILED", asset_tasks["asset · broken"]["state"]
    assert asset_tasks["asset · cow"]["state_type"] == "COMPLETED"
    # castex-gpu limit 1: no two GPU-tagged stage runs of the two assets ever ran at the same time
    gpu = [t for t in server.task_runs([runs["cow · a cow"]["id"], runs["cow_red · a red cow"]["id"]])
           if "castex-gpu" in t["tags"] and t["state_type"] == "COMPLETED"]
    assert len(gpu) == 6, [t["name"] for t in gpu]  # encode_prompt, stage_1, stage_2 of each
    clashes = [(a["name"], b["name"]) for i, a in enumerate(gpu) for b in gpu[i + 1:] if overlaps(a, b)]
    assert not clashes, clashes
    library_runs = [runs["cow · a cow"], runs["cow_red · a red cow"]]
    assert overlaps(*library_runs), "the two assets did not run concurrently: the limit was not what kept them apart"
    print("API evidence (deployment): states", {n: r["state_type"] for n, r in runs.items()},
          "artifacts per asset", {a: keys.count(f"castex-{a}-summary") for a in ("cow", "cow-red", "broken")})
    table = next(a for a in server.artifacts() if a["key"] == "castex-nightly-library")
    rows = json.loads(table["data"]) if isinstance(table["data"], str) else table["data"]
    assert {r["id"]: r["status"] for r in rows} == status
    assert all(r["report"].endswith("report.html") for r in rows if r["status"] == "ok")
    # issue #22: the library table has a column per qa flag; filled for finished assets, empty for the failed one
    from castex.qa import FLAGS as QA_FLAGS

    for r in rows:
        levels = [r[f"qa_{flag}"] for flag in ("overall", *QA_FLAGS)]
        assert all(v in ("ok", "warn", "fail") for v in levels) if r["status"] == "ok" else set(levels) == {""}, r
    ids = [r["id"] for r in runs.values()]
    messages = [entry["message"] for entry in server.logs(ids) if entry["name"].startswith("castex")]
    assert any("stage_1 step 3/3" in m for m in messages), messages[:20]
    print(f"API evidence (deployment): {len(messages)} castex log lines")


def _deploy_all(server: PrefectServer, env: dict[str, str]) -> None:
    """The castex-pool work pool and every deployment of prefect.yaml (once per server)."""
    if {d["name"] for d in server.post("/deployments/filter", {"limit": 50})} >= {"nightly-library"}:
        return
    prefect = [sys.executable, "-m", "prefect", "--no-prompt"]
    pool = subprocess.run([*prefect, "work-pool", "create", "castex-pool", "--type", "process"], env=env, cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert pool.returncode == 0, pool.stdout + pool.stderr
    deploy = subprocess.run([*prefect, "deploy", "--all"], env=env, cwd=REPO, capture_output=True, text=True,
                            timeout=300)
    assert deploy.returncode == 0, deploy.stdout + deploy.stderr
    text = deploy.stdout + deploy.stderr
    assert "CASTEX_REFERENCE" not in text and "Warning" not in text, text
    deployments = {d["name"] for d in server.post("/deployments/filter", {"limit": 50})}
    assert deployments == {"nightly-library", "texture-asset", "evaluate-library"}, deployments


def _seconds(run: dict) -> float:
    from datetime import datetime

    return (datetime.fromisoformat(run["end_time"]) - datetime.fromisoformat(run["start_time"])).total_seconds()


def test_deploy_refuses_unset_variables_and_a_git_clone_deployment_runs_the_preflight(server, shared_worker, spot_obj,
                                                                                      tiny_cache, tmp_path):
    """`prefect deploy` names the unset variable; code cloned from a (local, bare) git repository runs;
    the default paper preset on a CPU worker is refused by the pre-flight: Failed, one line, < 5 s."""
    env = _deploy_env(server, tiny_cache, tmp_path / "m.csv", tmp_path / "lib")
    prefect = [sys.executable, "-m", "prefect", "--no-prompt"]
    unset = {k: v for k, v in env.items() if k != "CASTEX_MANIFEST"}
    refused = subprocess.run([*prefect, "deploy", "--name", "nightly-library"], env=unset, cwd=REPO,
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0 and "error: CASTEX_MANIFEST: not set" in refused.stdout + refused.stderr, \
        refused.stdout + refused.stderr
    refused = subprocess.run([*prefect, "deploy", "--prefect-file", "prefect.git.yaml", "--all"], env=env, cwd=REPO,
                             capture_output=True, text=True, timeout=300)
    assert refused.returncode != 0 and "error: CASTEX_GIT_URL: not set" in refused.stdout + refused.stderr

    bare = tmp_path / "castex.git"
    subprocess.run(["git", "clone", "--quiet", "--bare", str(REPO), str(bare)], check=True, timeout=300)
    env["CASTEX_GIT_URL"] = bare.as_uri()
    _deploy_all(server, env)
    deploy = subprocess.run([*prefect, "deploy", "--prefect-file", "prefect.git.yaml", "--all"], env=env, cwd=REPO,
                            capture_output=True, text=True, timeout=300)
    assert deploy.returncode == 0, deploy.stdout + deploy.stderr
    dep = server.get("/deployments/name/texture_asset/texture-asset-git")
    assert dep["pull_steps"][0]["prefect.deployments.steps.git_clone"]["repository"] == bare.as_uri()

    worker, log_at = shared_worker(env)  # runs in an empty folder (SharedWorker)
    assert not any((shared_worker.root / "worker-cwd").iterdir())
    run = server.post(f"/deployments/{dep['id']}/create_flow_run",
                      {"parameters": {"mesh": str(spot_obj), "prompt": "a cow", "out": str(tmp_path / "paper")}})
    final = _wait_final(server, run["id"], 600, [worker])
    log = shared_worker.since(log_at)
    assert final["state_type"] == "FAILED", (final["state"], log[-3000:])
    message = final["state"]["message"]
    assert message.startswith("render.device: no CUDA device") and "\n" not in message, message
    assert _seconds(final) < 5.0, f"pre-flight took {_seconds(final):.1f} s"
    assert server.task_runs([run["id"]]) == [], "no stage may start after a refused pre-flight"
    # the worker runs in an empty folder and the deployment's only pull step is git_clone: the entrypoint
    # flows/texture_asset.py (and the pre-flight message above) came from the clone of the bare repository
    print(f"API evidence (pre-flight): {final['state_type']} in {_seconds(final):.2f} s: {message}")


def test_a_prefect_cancel_checkpoints_at_the_next_step_and_the_rerun_resumes(server, shared_worker, spot_obj, tiny_cache,
                                                                             tmp_path):
    """Cancel from the API during stage I: the worker's SIGTERM stops it at the next step boundary with a
    checkpoint (not the last checkpoint_every one), manifest status `cancelled`, and the rerun resumes."""
    env = _deploy_env(server, tiny_cache, tmp_path / "m.csv", tmp_path / "lib")
    _deploy_all(server, env)
    out = tmp_path / "cancelled"
    steps = MINI + ["stage_1.steps=150", "stage_1.checkpoint_every=50"]  # the smoke preset says 4: a cancel at step 21 must still keep step 21
    steps += ["stage_2.enabled=false", "qa.enabled=false"]  # the resume of stage I is the point: the rerun ends with its export
    params = {"mesh": str(spot_obj), "prompt": "a cow", "out": str(out), "preset": "smoke", "overrides": steps}
    worker, log_at = shared_worker(env)
    dep = server.get("/deployments/name/texture_asset/texture-asset")
    run = server.post(f"/deployments/{dep['id']}/create_flow_run", {"parameters": params})
    deadline = time.time() + 600
    while time.time() < deadline:
        subflows = [run["id"]]
        if any("stage_1 step" in e["message"] for e in server.logs(subflows)):
            break
        assert worker.poll() is None
        time.sleep(0.5)
    server.post(f"/flow_runs/{run['id']}/set_state", {"state": {"type": "CANCELLING", "name": "Cancelling"},
                                                      "force": True})
    final = _wait_final(server, run["id"], 300, [worker])
    log = shared_worker.since(log_at)
    assert final["state_type"] == "CANCELLED", (final["state"], log[-3000:])
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "cancelled", manifest
    ckpts = sorted(int(p.stem.split("_")[1]) for p in (out / "stage_1" / "checkpoints").glob("step_*.json"))
    assert ckpts and 1 <= ckpts[-1] < 150 and all(c % 50 == 0 for c in ckpts[:-1]), ckpts  # + where it stopped
    assert f"after step {ckpts[-1]} of 150" in manifest.get("interrupted", ""), manifest  # the stop wrote it

    user = tmp_path / "user-prefect"
    user.mkdir()
    (user / "profiles.toml").write_text(f'active = "t"\n\n[profiles.t]\nPREFECT_API_URL = "{server.url}"\n')
    from prefect_helpers import base_env

    again = run_cli(["texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "smoke", *_sets(steps)],
                    env=base_env(PREFECT_HOME=str(user), CASTEX_CACHE=str(tiny_cache)), timeout=900)
    assert again.returncode == 0, again.stdout + again.stderr
    report = json.loads((out / "stage_1" / "stage_1.json").read_text())
    assert report.get("resumed_from_step") == ckpts[-1], report.get("resumed_from_step")
    assert json.loads((out / "manifest.json").read_text())["status"] != "cancelled"
    print(f"API evidence (cancel): {final['state_type']}, checkpoint at step {ckpts[-1]}, resumed from it")
