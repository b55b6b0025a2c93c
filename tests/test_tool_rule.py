"""The missing-tool rule of tests/conftest.py: skip + one summary line, or fail under --require-tools.

Runs pytest in a scratch folder holding a copy of this conftest and one test
whose tool is missing, so the real hooks are exercised end to end.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")
TEST = '''
from conftest import _missing_tool

def test_needs_frobnicator():
    _missing_tool("frobnicator 9")

def test_plain():
    assert True
'''


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "test_scratch.py").write_text(TEST)
    return tmp_path


def _pytest(folder: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rN", *args],
                          cwd=folder, capture_output=True, text=True, timeout=120)


def test_plain_pytest_skips_and_says_what_it_skipped(scratch):
    proc = _pytest(scratch)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "1 passed, 1 skipped" in proc.stdout
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("castex: skipped")]
    assert lines == ["castex: skipped 1 tests needing tools that are not installed: frobnicator 9 (1) "
                     "-- `make test` installs them and fails instead (pytest --require-tools)"], proc.stdout


def test_require_tools_turns_the_skip_into_a_failure(scratch):
    proc = _pytest(scratch, "--require-tools")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "1 failed, 1 passed" in proc.stdout
    assert "frobnicator 9 is not installed" in proc.stdout
    assert "castex: skipped" not in proc.stdout


HARDWARE_TEST = '''
import pytest

@pytest.mark.requires_cuda
def test_needs_a_gpu():
    assert True

def test_plain():
    assert True
'''


def test_missing_hardware_skips_even_under_require_tools_and_is_reported_apart(tmp_path):
    """`requires_cuda` (conftest): no CUDA → skipped as "hardware not present", also with --require-tools
    (no set-up installs a GPU), in its own summary line, never counted as a missing tool; with CUDA it runs."""
    import torch

    shutil.copy(CONFTEST, tmp_path / "conftest.py")
    (tmp_path / "test_hw.py").write_text(HARDWARE_TEST)
    proc = _pytest(tmp_path, "--require-tools", "-rs")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    if torch.cuda.is_available():
        assert "2 passed" in proc.stdout and "hardware not present" not in proc.stdout
        return
    assert "1 passed, 1 skipped" in proc.stdout and "hardware not present: a CUDA device" in proc.stdout
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("castex: skipped")]
    assert lines == ["castex: skipped 1 tests for hardware not present here: a CUDA device "
                     "(not a missing tool; they run where it is)"], proc.stdout
