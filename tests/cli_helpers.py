"""Running the real `castex` console entry point from tests.

CLI runs report to ONE Prefect server per pytest process (:func:`prefect_helpers.cli_server`), as a user's
runs do once ``PREFECT_API_URL`` names a server: each ``castex`` process then skips starting its own
embedded server (≈ 10 of its ≈ 29 CPU-s fixed cost). The embedded server itself — its start, its home and
``prefect.db``, surviving Ctrl-C long enough to checkpoint, its exit order, settings files that replace it —
is exercised by the tests that ask for ``cli_env(embedded=True)`` or build their own environment without
``PREFECT_API_URL``:
  test_flows.py (the module smoke run, its cached rerun and stage-2 rerun: issue #5's "< 3 min" is a user's
  run), test_bad_input.py::test_sigint_lock_resume_and_a_long_prompt and ::test_real_batch_fifo_row_and_ctrl_c
  (Ctrl-C, no server left behind), test_embedded_exit.py, test_prefect_settings_cli.py, test_prefect_env.py,
  test_prefect_dask.py::test_dask_address_with_a_real_scheduler_and_two_workers (one embedded home, no
  database per run folder), test_doctor.py::test_cli_doctor_json (doctor's embedded-mode line).
"""

from __future__ import annotations

import os
import subprocess
import sys

from prefect_helpers import cli_server


def cli_env(embedded: bool = False) -> dict[str, str]:
    """The test environment: the session's private PREFECT_HOME (Prefect's client home; with ``embedded``
    also the embedded server's home, as a user's one embedded home is: castex_flows.env) and, unless
    ``embedded``, PREFECT_API_URL = this process's shared CLI server."""
    env = dict(os.environ)
    if embedded:
        env.pop("PREFECT_API_URL", None)
    else:
        env["PREFECT_API_URL"] = cli_server().url
    return env


def castex_cli(*args: str, timeout: float = 900, embedded: bool = False) -> subprocess.CompletedProcess:
    """``castex ARGS...`` in a fresh process; returns the completed process (stdout/stderr captured)."""
    return subprocess.run([sys.executable, "-m", "castex.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=cli_env(embedded))
