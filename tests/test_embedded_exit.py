"""The end of a CLI run on castex's embedded Prefect server (issue #24/#26, noticed at stop 28).

Known answer: Prefect's own error line for a log record it could not send, ``--- Error logging to
API ---``. A failed batch logs its failure through Prefect's API log worker and then exits; the embedded
server used to be stopped (an ``atexit`` handler) before that worker's last records were flushed, so the
run ended with that line and ``All connection attempts failed``. The server now stops only after
Prefect's queues drained (castex_flows.server).
"""

from __future__ import annotations

import os

from cli_helpers import run_cli
from prefect_helpers import REPO, seed_home


def test_a_failed_batch_on_the_embedded_server_ends_without_log_errors(tmp_path):
    (tmp_path / "broken.obj").write_text("v 0 0 0\nv 1 0 0\nthis is not an obj line at all\nf 1 2 9\n")
    manifest = tmp_path / "assets.csv"
    manifest.write_text("id,mesh,prompt\nbroken,broken.obj,a broken thing\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_PROFILE")}
    # a user's embedded home after their first run: its database migrated (prefect_helpers.TEMPLATE_DB, ≈ 8 CPU-s
    # less); a first run's migration on a new home is test_flows' and test_prefect_dask's (the session's home)
    env.update(CASTEX_PREFECT_HOME=str(seed_home(tmp_path / "embedded")), PYTHONPATH=str(REPO))
    proc = run_cli(["batch", str(manifest), "-o", str(tmp_path / "lib"), "--preset", "smoke"], cwd=tmp_path, env=env,
                   timeout=1200)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 1, text[-3000:]
    assert (tmp_path / "embedded" / "server.log").exists(), "the run did not use the embedded server"
    assert "failed" in proc.stdout and "broken" in proc.stdout, proc.stdout
    assert "Error logging to API" not in text and "All connection attempts failed" not in text, text[-3000:]
