"""bench/mutants.py in CI: every named bug (SDS core, renderer, camera, unwrap, export, import,
eval; issues #14, #23), injected into a copy of the repository, makes the known-answer tests
covering its module fail. Each mutant runs only its own small selection with `pytest -x`."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_every_mutant_is_killed_by_its_known_answer_tests():
    proc = subprocess.run([sys.executable, str(REPO / "bench" / "mutants.py"), "--no-write"], cwd=REPO,
                          capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert "every mutant killed: yes" in proc.stdout
    assert "survived" not in proc.stdout.split("| mutant |")[-1]


def _load_mutants():
    spec = importlib.util.spec_from_file_location("castex_bench_mutants", REPO / "bench" / "mutants.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (dataclasses look their module up)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("tests, status", [("def test_passes():\n    assert 1 + 1 == 2\n", 0),
                                           ("def test_passes():\n    pass\n\n\ndef test_fails():\n    assert 1 + 1 == 3\n", 1)],
                         ids=["passing", "failing"])
def test_a_run_ending_at_its_summary_keeps_pytests_exit_status_and_failed_lines(tmp_path, tests, status):
    """GC_PLUGIN ends a mutant's pytest run right after the terminal summary (os._exit, skipping unconfigure,
    atexit and the final collection). Known answer: pytest's own exit status (0 passed, 1 failed), the summary's
    `FAILED` line run_subset reads, and proof that the run did end early (an atexit handler never ran)."""
    plugin = tmp_path / "plugin"
    plugin.mkdir()
    (plugin / "castex_mutant_gc.py").write_text(_load_mutants().GC_PLUGIN)
    project = tmp_path / "project"
    project.mkdir()
    marker = tmp_path / "atexit-ran"
    (project / "conftest.py").write_text(f"import atexit\natexit.register(open, {str(marker)!r}, 'w')\n")
    (project / "test_one.py").write_text(tests)
    env = {**os.environ, "PYTHONPATH": str(plugin), "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1"}
    env.pop("PYTEST_ADDOPTS", None)
    proc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-rf", "-p", "no:cacheprovider",
                           "-p", "castex_mutant_gc"], cwd=project, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == status, proc.stdout + proc.stderr
    assert ("FAILED test_one.py::test_fails" in proc.stdout) == (status == 1), proc.stdout
    assert ("1 failed, 1 passed" if status else "1 passed") in proc.stdout
    assert not marker.exists()  # ended at the summary: no atexit handler ran
