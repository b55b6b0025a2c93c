"""SIGTERM to the Prefect worker itself (issue #24), not a Prefect cancel: a preempted or stopped machine.

A real `prefect worker start --type process` runs the texture-asset deployment; during stage I the test
sends SIGTERM to the worker's PID only. Prefect's worker turns it into its own shutdown and terminates the
flow-run process (SIGTERM), whose stage stops at the next step boundary with a checkpoint. Known answers:
the checkpoint steps on disk (one not on the checkpoint_every grid: written at the stop), the manifest's
`cancelled`, the server's final state, and the `resumed_from_step` the rerun reports.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from prefect_helpers import MINI, base_env, start, stop
from test_prefect_server import _deploy_all, _deploy_env, _sets

pytestmark = pytest.mark.slow

# Measured (prefect 3.9.8, this box): the worker turns SIGTERM into its own SIGINT and cancels its flow-run
# task; Prefect's process cleanup terminates the child (SIGTERM) and then awaits it under that cancellation,
# where anyio's Process.aclose closes the asyncio transport, i.e. SIGKILLs the child at once. castex's stage
# had just checkpointed (step 16 of 150) but the process died before the manifest and the Cancelled state:
# no manifest.json, the flow run stays RUNNING on the server. Documented in docs/prefect.md; a Prefect cancel
# (tests/test_prefect_server.py) is the way that keeps everything.
KNOWN_GAP = ("SIGTERM to a Prefect process worker SIGKILLs its flow-run process right after SIGTERM "
             "(anyio Process.aclose under cancellation): no manifest, run left RUNNING")


@pytest.mark.xfail(strict=True, reason=KNOWN_GAP, raises=(FileNotFoundError, AssertionError))
def test_sigterm_to_the_worker_checkpoints_at_the_next_step_and_the_rerun_resumes(prefect_server, spot_obj,
                                                                                   tiny_cache, tmp_path):
    server = prefect_server
    env = _deploy_env(server, tiny_cache, tmp_path / "m.csv", tmp_path / "lib")
    _deploy_all(server, env)
    prefect = [sys.executable, "-m", "prefect", "--no-prompt"]
    out = tmp_path / "terminated"
    steps = MINI + ["stage_1.steps=150"]  # checkpoint_every stays 50: a stop at step 20 must still keep step 20
    params = {"mesh": str(spot_obj), "prompt": "a cow", "out": str(out), "preset": "smoke", "overrides": steps}
    worker = start([*prefect, "worker", "start", "--pool", "castex-pool", "--type", "process", "--limit", "1"],
                   env, tmp_path / "worker.log")
    try:
        dep = server.get("/deployments/name/texture_asset/texture-asset")
        run = server.post(f"/deployments/{dep['id']}/create_flow_run", {"parameters": params})
        deadline = time.time() + 600
        while time.time() < deadline and not any("stage_1 step" in e["message"] for e in server.logs([run["id"]])):
            assert worker.poll() is None, (tmp_path / "worker.log").read_text(errors="replace")[-3000:]
            time.sleep(0.5)
        os.kill(worker.pid, signal.SIGTERM)  # the worker process only, not its group
        worker.wait(300)
    finally:
        stop(worker)
    log = (tmp_path / "worker.log").read_text(errors="replace")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["status"] == "cancelled", (manifest.get("status"), log[-3000:])
    ckpts = sorted(int(p.stem.split("_")[1]) for p in (out / "stage_1" / "checkpoints").glob("step_*.json"))
    assert ckpts and ckpts[-1] % 50 != 0 and 1 <= ckpts[-1] < 150, ckpts  # kept where it stopped
    deadline = time.time() + 120
    while (final := server.get(f"/flow_runs/{run['id']}"))["state_type"] in ("RUNNING", "PENDING") and \
            time.time() < deadline:
        time.sleep(1)
    assert final["state_type"] in ("CANCELLED", "CRASHED"), (final["state"], log[-3000:])

    user = tmp_path / "user-prefect"
    user.mkdir()
    (user / "profiles.toml").write_text(f'active = "t"\n\n[profiles.t]\nPREFECT_API_URL = "{server.url}"\n')
    again = subprocess.run([sys.executable, "-m", "castex.cli", "texture", str(spot_obj), "a cow", "-o", str(out),
                            "--preset", "smoke", *_sets(steps)],
                           env=base_env(PREFECT_HOME=str(user), CASTEX_CACHE=str(tiny_cache)),
                           capture_output=True, text=True, timeout=900)
    assert again.returncode == 0, again.stdout + again.stderr
    report = json.loads((out / "stage_1" / "stage_1.json").read_text())
    assert report.get("resumed_from_step") == ckpts[-1], report.get("resumed_from_step")
    print(f"API evidence (worker SIGTERM): {final['state_type']}, checkpoint at step {ckpts[-1]}, resumed from it")
