"""Prefect's settings files, out of process (issue #24): a real `castex texture` in a project folder
holding only `.env`, `prefect.toml` or `pyproject.toml [tool.prefect]` sends its run to the server that
file names, and starts no embedded server; `castex doctor` asks Prefect only when such a source exists.

Known answers: the session's real `prefect server start` (its REST API lists the flow runs it got, with
their `out` parameter), castex's embedded home (created only when castex starts its own server), and
Python's own import log (`-X importtime`: whether `prefect` was imported at all).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from prefect_helpers import MINI, base_env
from cli_helpers import child_cpu, run_cli

SOURCES = {
    ".env": lambda url: f"PREFECT_API_URL={url}\n",
    "prefect.toml": lambda url: f'[api]\nurl = "{url}"\n',
    "pyproject.toml": lambda url: f'[project]\nname = "mine"\n\n[tool.prefect.api]\nurl = "{url}"\n',
}


def user_env(root: Path) -> dict[str, str]:
    """No PREFECT_API_URL, a fresh Prefect home (no profiles.toml) and castex's embedded home under ``root``."""
    env = base_env(PREFECT_HOME=str(root / "user-prefect-home"), CASTEX_PREFECT_HOME=str(root / "embedded"))
    assert "PREFECT_API_URL" not in env and "PREFECT_PROFILE" not in env
    return env


def project_with(root: Path, source: str, url: str) -> Path:
    project = root / f"project-{source.strip('.')}"
    project.mkdir()
    (project / source).write_text(SOURCES[source](url))
    assert [p.name for p in project.iterdir()] == [source]  # the folder holds only that file
    return project


def runs_for(server, out: Path) -> list[dict]:
    return [r for r in server.flow_runs() if (r.get("parameters") or {}).get("out") == str(out)]


def test_settings_files_send_a_cli_run_to_their_server(prefect_server, spot_obj, tmp_path):
    out = tmp_path / "runs" / "spot"
    env = user_env(tmp_path)
    overrides = [a for kv in MINI for a in ("--set", kv)]
    for n, source in enumerate(SOURCES, start=1):  # the 2nd and 3rd runs reuse the 1st's stages (Cached)
        project = project_with(tmp_path, source, prefect_server.url)
        proc = run_cli(["texture", str(spot_obj), "a cow", "-o", str(out), "--preset", "smoke", *overrides],
                       cwd=project, env=env, timeout=1500)
        assert proc.returncode == 0, (source, proc.stdout[-2000:], proc.stderr[-8000:])
        got = runs_for(prefect_server, out)
        assert len(got) == n, (source, [r["name"] for r in got])
        assert {r["state_type"] for r in got} == {"COMPLETED"}, (source, got)
        assert not (tmp_path / "embedded").exists(), f"{source}: castex started its embedded server"
        assert "embedded" not in proc.stderr.lower(), (source, proc.stderr[-2000:])


def doctor(cwd: Path, env: dict[str, str]) -> tuple[dict, list[str], float]:
    """`castex doctor --json` in ``cwd`` → (its JSON, the top-level modules it imported, its CPU seconds)."""
    before = child_cpu()
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "castex.cli", "doctor", "--json", "-o",
                           str(cwd / "runs")], cwd=cwd, env=env, capture_output=True, text=True, timeout=300)
    cpu = child_cpu() - before
    assert proc.returncode in (0, 1), proc.stdout + proc.stderr[-3000:]
    modules = [line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")]
    return json.loads(proc.stdout), modules, cpu


def test_doctor_imports_prefect_only_when_a_settings_source_exists(prefect_server, tmp_path):
    env = user_env(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    doc, modules, cpu = doctor(empty, env)
    line = next(c for c in doc["checks"] if c["check"] == "prefect")
    assert line["detail"].startswith("embedded server"), line
    assert "prefect" not in modules and "prefect.settings" not in modules
    project = project_with(tmp_path, ".env", prefect_server.url)
    doc, modules, cpu_with_prefect = doctor(project, env)
    line = next(c for c in doc["checks"] if c["check"] == "prefect")
    assert line["detail"].startswith(f"server {prefect_server.url}"), line  # Prefect read the .env
    assert "prefect" in modules
    print(f"doctor CPU: {cpu:.2f} s without a settings source, {cpu_with_prefect:.2f} s with one")
    # CPU, not wall (wall is the neighbours' load), and relative to the same doctor that does import Prefect, run
    # right after: the CPU a process costs differs by about 2x between this project's 2-core boxes (2.5-2.9 s at load
    # 13 on one, 5.2-5.9 s on a quiet other), the ratio much less: 0.59 there, 0.67-0.69 here (5.18 / 7.47, 5.92 /
    # 8.78 s). A doctor that imports Prefect without a settings source costs what the second run does (ratio ≈ 1)
    assert cpu < 0.85 * cpu_with_prefect, f"doctor used {cpu:.1f} s CPU, {cpu_with_prefect:.1f} s importing Prefect"
