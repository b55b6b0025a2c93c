"""Running the real `castex` console entry point from tests."""

from __future__ import annotations

import os
import subprocess
import sys


def cli_env() -> dict[str, str]:
    """The test environment: the session's private PREFECT_HOME is the embedded Prefect home of every
    CLI run, as a user's one embedded home is (castex_flows.env)."""
    return dict(os.environ)


def castex_cli(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    """``castex ARGS...`` in a fresh process; returns the completed process (stdout/stderr captured)."""
    return subprocess.run([sys.executable, "-m", "castex.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=cli_env())
