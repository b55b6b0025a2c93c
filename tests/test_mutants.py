"""bench/mutants.py in CI: every named bug (SDS core, renderer, camera, unwrap, export, import,
eval; issues #14, #23), injected into a copy of the repository, makes the known-answer tests
covering its module fail. Each mutant runs only its own small selection with `pytest -x`."""

from __future__ import annotations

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
