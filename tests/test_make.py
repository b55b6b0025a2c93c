"""The two README commands, read with `make -n` (what make would run, without running it)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]


def _dry_run(target: str, python: str | None = "python", **env_changes: str | None) -> list[str]:
    if shutil.which("make") is None:
        from conftest import _missing_tool

        _missing_tool("make (Debian make)")
    # CI runs the suite under `make test`: a make inside it would inherit MAKELEVEL/MAKEFLAGS and print
    # "Entering directory" lines, so the dry run gets a clean environment and no directory lines (nor a
    # PYTEST_WORKERS override: the tests read the Makefile's own default)
    env = {k: v for k, v in os.environ.items()
           if k not in ("MAKELEVEL", "MAKEFLAGS", "MFLAGS", "MAKEOVERRIDES", "VIRTUAL_ENV", "PYTHON", "PYTEST_WORKERS")}
    for key, value in env_changes.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    args = ["make", "--no-print-directory", "-n", target] + ([f"PYTHON={python}"] if python else [])
    proc = subprocess.run(args, cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    return [line.strip() for line in proc.stdout.splitlines() if line.strip()]


def test_make_demo_is_pip_only_and_textures_spot_with_smoke():
    lines = _dry_run("demo")
    assert lines[0] == "python -m pip install -q -e ."
    assert lines[1] == 'python -m castex.cli texture examples/spot/spot.obj "a cow" -o runs/spot-smoke --preset smoke'
    joined = "\n".join(lines)
    for forbidden in ("setup.sh", "apt", "npm", "bpy", "sudo", "[test]"):
        assert forbidden not in joined, f"make demo must not need {forbidden}"


def test_make_test_sets_up_then_requires_every_tool():
    lines = _dry_run("test")
    assert lines == ["PYTHON=python bash scripts/setup.sh",
                     "python -m pytest -q --require-tools -n 3 --dist loadgroup --no-loadscope-reorder"]


def test_make_picks_the_venv_python_then_python_then_python3(tmp_path):
    """Debian/Ubuntu have only python3: `make demo` must not die on `python: No such file or directory`."""
    assert _dry_run("demo", python=None, VIRTUAL_ENV="/opt/venv")[0] == "/opt/venv/bin/python -m pip install -q -e ."
    only_python3 = tmp_path / "bin"
    only_python3.mkdir()
    for tool in ("make", "sh", "python3"):
        (only_python3 / tool).symlink_to(shutil.which(tool))
    assert _dry_run("demo", python=None, PATH=str(only_python3))[0] == "python3 -m pip install -q -e ."


def _setup_dry_run(tmp_path, as_nobody: bool) -> subprocess.CompletedProcess:
    """scripts/setup.sh --dry-run with libllvm19 reported missing (a stub dpkg), as root or as user nobody."""
    import tempfile

    # outside pytest's tmp tree (mode 700 for root), so that user nobody can run the stub
    stub = Path(tempfile.mkdtemp(prefix="castex-setup-stub-"))
    stub.chmod(0o755)
    (stub / "dpkg").write_text("#!/bin/sh\nexit 1\n")
    (stub / "dpkg").chmod(0o755)
    # no pip stamp (scripts/setup.sh skips pip where `make test` installed this checkout into PYTHON already)
    env = {"PATH": f"{stub}:/usr/bin:/bin", "HOME": str(tmp_path / "home"), "PYTHON": sys.executable,
           "CASTEX_SETUP_STAMP": str(tmp_path / "no-stamp")}
    prefix = ["setpriv", "--reuid", "65534", "--regid", "65534", "--clear-groups"] if as_nobody else []
    if as_nobody:
        env.update(HOME="/nonexistent", PYTHON="/usr/bin/python3")
    try:
        return subprocess.run(prefix + ["bash", "scripts/setup.sh", "--dry-run"], cwd=REPO, env=env,
                              capture_output=True, text=True, timeout=60)
    finally:
        shutil.rmtree(stub)


def test_setup_as_a_normal_user_skips_only_the_root_step_and_says_what_to_run(tmp_path):
    if os.geteuid() != 0:
        proc = _setup_dry_run(tmp_path, as_nobody=False)  # already a normal user
    else:
        if shutil.which("setpriv") is None:
            from conftest import _missing_tool

            _missing_tool("setpriv (util-linux)")
        proc = _setup_dry_run(tmp_path, as_nobody=True)
    assert proc.returncode == 0, proc.stderr
    assert "skipping the system packages (needs root)" in proc.stderr
    assert "apt-get install -y --no-install-recommends libllvm19" in proc.stderr
    assert "+ apt-get" not in proc.stdout and "sudo" not in proc.stdout
    # the user-level steps still run (pip into the chosen Python, bpy venv)
    assert '-m pip install -q -e .[test]' in proc.stdout
    assert "bpy==5.0.1" in proc.stdout


def test_setup_as_root_installs_the_system_packages(tmp_path):
    if os.geteuid() != 0:
        import pytest

        pytest.skip("needs root (CI runs as root)")  # castex: not a missing tool
    proc = _setup_dry_run(tmp_path, as_nobody=False)
    assert proc.returncode == 0, proc.stderr
    assert "+ apt-get update -qq" in proc.stdout
    assert "+ apt-get install -y -qq --no-install-recommends libllvm19" in proc.stdout


def test_ci_runs_exactly_make_test():
    script = (REPO / ".ci" / "run").read_text()
    commands = [ln for ln in script.splitlines() if ln.strip() and not ln.startswith("#")]
    assert commands[-1] == "make test"
    assert "CI" not in " ".join(commands[:-1])


def test_setup_skips_pip_only_when_this_checkout_is_installed_from_the_same_pyproject(tmp_path):
    """pip's resolver cost ≈ 28 CPU-s on every `make test`: scripts/setup.sh skips it when the stamp holds this
    pyproject.toml's sha256 and an isolated interpreter imports castex from this checkout with every requirement
    met; any other stamp, or none, runs pip (dry run: the `+ ... pip install` line is printed or not)."""
    import hashlib

    stamp = tmp_path / "stamp"
    env = {**os.environ, "PYTHON": sys.executable, "CASTEX_SETUP_STAMP": str(stamp)}

    def pip_line() -> bool:
        proc = subprocess.run(["bash", "scripts/setup.sh", "--dry-run"], cwd=REPO, env=env, capture_output=True,
                              text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return "-m pip install -q -e .[test]" in proc.stdout

    assert pip_line()  # no stamp
    stamp.write_text("0" * 64 + "\n")
    assert pip_line()  # another pyproject.toml's
    assert stamp.read_text() == "0" * 64 + "\n"  # a dry run writes no stamp
    stamp.write_text(hashlib.sha256((REPO / "pyproject.toml").read_bytes()).hexdigest() + "\n")
    # `make test` installed this checkout (editable) into this interpreter; a developer's may point elsewhere
    probe = subprocess.run([sys.executable, "-I", "-c", "import importlib.util; print(importlib.util.find_spec('castex').origin)"],
                           capture_output=True, text=True, cwd=tmp_path, check=True)
    installed_here = Path(probe.stdout.strip()).resolve() == (REPO / "castex" / "__init__.py").resolve()
    assert pip_line() is not installed_here
