"""SIGTERM to the Prefect worker itself (issue #24), not a Prefect cancel: a preempted or stopped machine.

A real `prefect worker start --type process` runs the texture-asset deployment (prefect.yaml's flow-run
command `python -m castex_flows.guard`); during stage I the test sends SIGTERM to the worker's PID only.
Prefect 3.9.8's worker then SIGKILLs the process it started (anyio's Process.aclose under cancellation),
which is the guard; Prefect's engine, the guard's child in its own session, survives, sends itself SIGTERM,
stops at the next step boundary with a checkpoint and reports its state. Known answers: the checkpoint on
disk is off the checkpoint_every grid (written at the stop), the manifest says `cancelled` with the one
line naming that step, the server's final state is Cancelled, and the rerun's `resumed_from_step` is it.
"""

from __future__ import annotations

import json
import os
import re
import signal
import sys
import time

import pytest

from prefect_helpers import MINI, base_env, start, stop
from test_prefect_server import _deploy_all, _deploy_env, _sets
from cli_helpers import run_cli

pytestmark = pytest.mark.slow


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_sigterm_to_the_worker_checkpoints_at_the_next_step_and_the_rerun_resumes(prefect_server, spot_obj,
                                                                                   tiny_cache, tmp_path):
    server = prefect_server
    env = _deploy_env(server, tiny_cache, tmp_path / "m.csv", tmp_path / "lib")
    _deploy_all(server, env)
    prefect = [sys.executable, "-m", "prefect", "--no-prompt"]
    out = tmp_path / "terminated"
    steps = MINI + ["stage_1.steps=150", "stage_1.checkpoint_every=50"]  # the smoke preset says 4: a stop at step 21 must still keep step 21
    steps += ["stage_2.enabled=false", "qa.enabled=false"]  # the resume of stage I is the point: the rerun ends with its export
    params = {"mesh": str(spot_obj), "prompt": "a cow", "out": str(out), "preset": "smoke", "overrides": steps}
    # A worker that ignores SIGINT (inherited: pytest run with `&` from a non-interactive shell) would turn the
    # SIGTERM into an ignored SIGINT and neither stop nor kill the guard; start it with SIGINT at its default
    # (exec resets a handled signal to SIG_DFL, an ignored one stays ignored), as a service manager does.
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        worker = start([*prefect, "worker", "start", "--pool", "castex-pool", "--type", "process", "--limit", "1"],
                       env, tmp_path / "worker.log")
    finally:
        signal.signal(signal.SIGINT, before)
    engine = None  # the flow-run engine's PID, from the guard's first line in the worker's log
    try:
        dep = server.get("/deployments/name/texture_asset/texture-asset")
        run = server.post(f"/deployments/{dep['id']}/create_flow_run", {"parameters": params})
        deadline = time.time() + 600
        while time.time() < deadline and not any("stage_1 step" in e["message"] for e in server.logs([run["id"]])):
            assert worker.poll() is None, (tmp_path / "worker.log").read_text(errors="replace")[-3000:]
            time.sleep(0.5)
        os.kill(worker.pid, signal.SIGTERM)  # the worker process only, not its group
        worker.wait(300)
        log = (tmp_path / "worker.log").read_text(errors="replace")
        found = re.search(r"castex guard: flow run \S+: engine PID (\d+)", log)
        assert found, log[-3000:]
        engine = int(found.group(1))
        assert "ignores SIGINT" not in log, log[-3000:]
        deadline = time.time() + 300  # the engine outlives the worker: it stops at a step boundary, then exits
        while _alive(engine) and time.time() < deadline:
            time.sleep(0.5)
        assert not _alive(engine), f"engine {engine} still running 300 s after the worker's SIGTERM"
    finally:
        stop(worker)
        if engine is not None and _alive(engine):
            os.kill(engine, signal.SIGKILL)
    log = (tmp_path / "worker.log").read_text(errors="replace")
    ckpts = sorted(int(p.stem.split("_")[1]) for p in (out / "stage_1" / "checkpoints").glob("step_*.json"))
    assert ckpts and 1 <= ckpts[-1] < 150 and all(c % 50 == 0 for c in ckpts[:-1]), ckpts  # + where it stopped
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "cancelled", (manifest.get("status"), log[-3000:])
    reason = manifest["interrupted"]
    assert "\n" not in reason and f"stopped by SIGTERM after step {ckpts[-1]} of 150" in reason, reason
    final = server.get(f"/flow_runs/{run['id']}")  # the engine reported it before it exited
    assert final["state_type"] == "CANCELLED", (final["state"], log[-3000:])

    user = tmp_path / "user-prefect"
    user.mkdir()
    (user / "profiles.toml").write_text(f'active = "t"\n\n[profiles.t]\nPREFECT_API_URL = "{server.url}"\n')
    again = run_cli(["texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "smoke", *_sets(steps)],
                    env=base_env(PREFECT_HOME=str(user), CASTEX_CACHE=str(tiny_cache)), timeout=900)
    assert again.returncode == 0, again.stdout + again.stderr
    report = json.loads((out / "stage_1" / "stage_1.json").read_text())
    assert report.get("resumed_from_step") == ckpts[-1], report.get("resumed_from_step")
    print(f"API evidence (worker SIGTERM): {final['state_type']} ({final['state']['message']}), checkpoint at step "
          f"{ckpts[-1]}, resumed from it; manifest: {reason}")
