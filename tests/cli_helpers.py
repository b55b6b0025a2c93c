"""Running the real `castex` console entry point from tests."""

from __future__ import annotations

import os
import subprocess
import sys


def cli_env() -> dict[str, str]:
    """The test environment minus the session's PREFECT_HOME: each run root gets its own Prefect home."""
    return {k: v for k, v in os.environ.items() if k != "PREFECT_HOME"}


def castex_cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """``castex ARGS...`` in a fresh process; returns the completed process (stdout/stderr captured)."""
    return subprocess.run([sys.executable, "-m", "castex.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=cli_env())
