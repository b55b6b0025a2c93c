"""Stage timeouts end to end (issue #24): `orchestration.stage_timeout_s` against a real Prefect server.

Known answers: the server's own task-run state (Prefect names a task past its `timeout_seconds`
``TimedOut``, type FAILED), the manifest's one-line reason, the files a finished stage writes (its
report, maps and stage record: none may exist for the stopped stage), and the checkpoint step the rerun
with a bigger timeout says it resumed from (``stage_1.json``'s ``resumed_from_step``).
"""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from prefect_helpers import MINI
from cli_helpers import run_cli

pytestmark = pytest.mark.slow


def texture(server, spot_obj: Path, out: Path, tiny_cache: Path, sets: list[str]) -> subprocess.CompletedProcess:
    return run_cli(["texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "smoke",
                    *[a for kv in sets for a in ("--set", kv)]], env=server.client_env(CASTEX_CACHE=str(tiny_cache)),
                   timeout=1500)


def test_a_stage_past_its_timeout_is_timed_out_and_a_bigger_timeout_resumes(prefect_server, spot_obj, tiny_cache,
                                                                             tmp_path):
    out = tmp_path / "slow"
    steps = MINI + ["stage_1.steps=300", "stage_1.checkpoint_every=1", "qa.enabled=false"]  # qa: not the point
    # The limit must fall after the first step and before the last. 300 steps take 24 s where CI measured 0.08 s
    # a step. The stage's set-up before step 1 counts inside its limit (under 1 s on a quiet box, more than 6 s
    # on a loaded one: CI at stop 31); a limit that falls inside it stops the stage "at step 0" with nothing to
    # keep. Then the next try gives the stage the time that try's set-up took (the server's run time of the
    # stopped task) plus 4 s of steps, resuming the same folder (load, unwrap cached).
    limits = [6.0]
    for _ in range(4):
        limit = limits[-1]
        first = texture(prefect_server, spot_obj, out, tiny_cache, steps + [f"orchestration.stage_timeout_s.stage_1={limit:g}"])
        assert first.returncode == 1, first.stdout[-2000:] + first.stderr[-3000:]
        run = max((r for r in prefect_server.flow_runs() if (r.get("parameters") or {}).get("out") == str(out)),
                  key=lambda r: r["created"])  # this try's
        stage_1 = [t for t in prefect_server.task_runs([run["id"]]) if t["task_key"].startswith("castex-stage_1-")]
        manifest = json.loads((out / "manifest.json").read_text())
        reason = manifest["stages"]["stage_1"]["error"]
        if " at step 0 of " not in reason:
            break
        assert "(checkpoint kept)" in reason and not list((out / "stage_1" / "checkpoints").glob("step_*.json")), reason
        limits.append(round(stage_1[0]["total_run_time"] + 4, 1))
    assert run["state_type"] == "FAILED", run["state"]
    assert [(t["state_type"], t["state_name"]) for t in stage_1] == [("FAILED", "TimedOut")], stage_1
    assert manifest["status"] == "failed", manifest["status"]
    record = manifest["stages"]["stage_1"]
    assert record["status"] == "failed" and record["state"] == "TimedOut", record
    assert "\n" not in reason and "orchestration.stage_timeout_s.stage_1" in reason and f"{limit:g} s" in reason and " at step " in reason, reason
    assert "stage_1" in first.stderr and "orchestration.stage_timeout_s.stage_1" in first.stderr, first.stderr[-2000:]
    # nothing of the stopped stage looks finished: no report, no maps, no stage record; nothing after it ran
    assert not (out / "stage_1" / "stage_1.json").exists() and not (out / "stage_1" / "maps.pt").exists()
    assert not (out / ".castex" / "stages" / "stage_1.json").exists()
    assert not any(n in manifest["stages"] for n in ("stage_2", "export")), list(manifest["stages"])
    ckpts = sorted(int(p.stem.split("_")[1]) for p in (out / "stage_1" / "checkpoints").glob("step_*.json"))
    assert ckpts and 1 <= ckpts[-1] < 300, (ckpts, limits, reason)

    again = texture(prefect_server, spot_obj, out, tiny_cache, steps + ["orchestration.stage_timeout_s.stage_1=3000"])
    assert again.returncode == 0, again.stdout[-2000:] + again.stderr[-3000:]
    report = json.loads((out / "stage_1" / "stage_1.json").read_text())
    assert report.get("resumed_from_step") == ckpts[-1], report.get("resumed_from_step")
    done = json.loads((out / "manifest.json").read_text())
    assert done["status"] == "ok" and done["stages"]["stage_1"]["status"] == "completed", done["stages"]["stage_1"]
    print(f"API evidence (timeout): stage_1 {stage_1[0]['state_name']}; {reason}; resumed from step {ckpts[-1]}")
