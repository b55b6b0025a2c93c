"""castex_flows.guard, the deployments' flow-run command (prefect.yaml job_variables.command), with a probe
in place of Prefect's engine (tests/guard_probe.py). Known answers: the signal the engine saw (SIGTERM when
the guard is SIGKILLed, the forwarded one otherwise), its own session, exactly one stop signal when a
signal reaches both guard and engine, the engine's exit status and output passed through, and the output
files removed after a run the guard saw end and kept after one it did not. The real worker case (a SIGTERM
to `prefect worker start`) is tests/test_prefect_worker_sigterm.py."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _start(tmp_path: Path) -> tuple[subprocess.Popen, int]:
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home"), "GUARD_PROBE_OUT": str(tmp_path / "seen.json"),
           "PREFECT__FLOW_RUN_ID": "run-1",
           "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
    guard = subprocess.Popen([sys.executable, "-m", "castex_flows.guard", "guard_probe"], env=env, cwd=tmp_path,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    first = guard.stderr.readline().decode()
    found = re.match(r"castex guard: flow run run-1: engine PID (\d+)", first)
    assert found, first
    assert guard.stdout.readline().decode().startswith("probe pid "), "the engine's output is relayed"
    return guard, int(found.group(1))


def _seen(tmp_path: Path, engine: int) -> dict:
    deadline = time.time() + 60
    while not (tmp_path / "seen.json").is_file() and time.time() < deadline:
        time.sleep(0.05)
    deadline = time.time() + 30
    while time.time() < deadline:
        try:
            os.kill(engine, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    return json.loads((tmp_path / "seen.json").read_text())


def _files(tmp_path: Path) -> list[Path]:
    return sorted((tmp_path / "home" / "castex-flow-runs").glob("run-1-*"), key=lambda f: f.suffix)  # .err, .out


def test_a_sigkilled_guard_leaves_the_engine_running_and_stopping_by_sigterm(tmp_path):
    guard, engine = _start(tmp_path)
    os.kill(guard.pid, signal.SIGKILL)  # what Prefect's worker does to its flow-run process on SIGTERM
    guard.wait(10)
    seen = _seen(tmp_path, engine)
    assert seen == {"stop": "probe: probe stopped by SIGTERM after step 1 of 1; checkpoint none", "second": False,
                    "sid": engine}, seen  # its own session: a signal to the worker's group does not reach it
    files = _files(tmp_path)
    assert [f.suffix for f in files] == [".err", ".out"] and "probe done" in files[1].read_text(), files


def test_a_signal_to_the_guard_is_forwarded_and_the_guard_ends_with_the_engine(tmp_path):
    guard, engine = _start(tmp_path)
    os.kill(guard.pid, signal.SIGINT)
    rest, _ = guard.communicate(timeout=60)
    assert guard.returncode == 3 and b"probe done" in rest, (guard.returncode, rest)
    assert _seen(tmp_path, engine)["stop"].startswith("probe: probe stopped by SIGINT")
    assert _files(tmp_path) == [], "everything reached the worker: no output files left"


def test_a_signal_that_reaches_guard_and_engine_stops_the_engine_once(tmp_path):
    """systemd stopping the service sends SIGTERM to every process of its cgroup, guard and engine alike."""
    guard, engine = _start(tmp_path)
    os.kill(engine, signal.SIGTERM)
    time.sleep(0.3)
    os.kill(guard.pid, signal.SIGTERM)
    guard.communicate(timeout=60)
    seen = _seen(tmp_path, engine)
    assert seen["second"] is False and seen["stop"].startswith("probe: probe stopped by SIGTERM"), seen
    assert guard.returncode == 3


def test_a_worker_that_ignores_sigint_gets_a_warning(tmp_path):
    """Prefect's worker answers SIGTERM with SIGINT to itself: ignored (a worker started with `&` by a
    non-interactive shell), nothing stops the run, so the guard says so on its stderr (the worker's console)."""
    env = {**os.environ, "PREFECT_HOME": str(tmp_path / "home"), "GUARD_PROBE_OUT": str(tmp_path / "seen.json"),
           "PREFECT__FLOW_RUN_ID": "run-1",
           "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests"), os.environ.get("PYTHONPATH", "")])}
    # sh ignores SIGINT and stays the guard's parent (the `; exit` keeps it from exec'ing the guard)
    worker = subprocess.Popen(["sh", "-c", 'trap "" INT; "$0" -m castex_flows.guard guard_probe; exit $?',
                               sys.executable], env=env, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              start_new_session=True)
    first = worker.stderr.readline().decode()
    found = re.match(r"castex guard: flow run run-1: engine PID (\d+)", first)
    assert found, first
    warning = worker.stderr.readline().decode()
    assert warning.startswith(f"castex guard: warning: the worker (PID {worker.pid}) ignores SIGINT"), warning
    assert worker.stdout.readline().decode().startswith("probe pid "), "the engine's output is relayed"
    os.kill(int(found.group(1)), signal.SIGTERM)
    worker.communicate(timeout=60)
    assert _seen(tmp_path, int(found.group(1)))["stop"].startswith("probe: probe stopped by SIGTERM")


def test_no_warning_for_a_worker_with_sigint_at_its_default(tmp_path):
    from castex_flows.guard import parent_ignores_sigint
    assert parent_ignores_sigint(os.getpid()) is (signal.getsignal(signal.SIGINT) is signal.SIG_IGN)
    assert parent_ignores_sigint(2 ** 22 + 7) is False  # no such process: no warning
