"""castex's own embedded Prefect API server: one per castex process, never outliving it.

Prefect's ephemeral mode starts its API server as a child in castex's process
group, so a terminal's Ctrl-C (SIGINT to the whole group) kills the server
first and castex then hangs on a dead API. Instead castex starts the same
uvicorn app itself:

- in a new session (``start_new_session=True``): terminal signals reach castex
  only, which stops at a safe point and then stops the server;
- with a parent-death signal (Linux ``prctl(PR_SET_PDEATHSIG, SIGTERM)``): if
  castex dies without cleaning up (SIGKILL, OOM killer), the kernel terminates
  the server too — no orphan;
- on a free localhost port, stopped by ``atexit``.

``castex_flows.env.configure`` calls :func:`start_embedded_server` when the user has
no Prefect API configured (``PREFECT_API_URL`` unset).
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from castex.errors import CastexError

# A cold start takes seconds on an idle machine but was measured over 90 s on the shared 2-core test box at
# load ~20 (the old default): 300 s, and the error names the variable and the server's log.
STARTUP_TIMEOUT_S = float(os.environ.get("CASTEX_PREFECT_STARTUP_TIMEOUT_S", "300"))
PR_SET_PDEATHSIG = 1

_server: dict = {}  # {"process": Popen, "url": str, "home": Path}


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _healthy(url: str) -> bool:
    try:
        with urllib.request.urlopen(f"{url}/health", timeout=2) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError, ValueError):
        return False


def start_embedded_server(home: Path) -> str:
    """Start (once per process) a Prefect API server with its database under ``home`` → its API URL."""
    if _server and _server["process"].poll() is None:
        return _server["url"]
    home = Path(home)
    home.mkdir(parents=True, exist_ok=True)
    prefect_dir = Path(importlib.util.find_spec("prefect").origin).parent
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1",
           "PREFECT__SERVER_FINAL": "1", "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    log = open(home / "server.log", "ab")
    for _ in range(3):  # the port can be taken between choosing and binding it: uvicorn then exits with 3
        port = _free_port()
        url = f"http://127.0.0.1:{port}/api"
        process = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--app-dir", str(prefect_dir.parent), "--factory",
             "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(port),
             "--log-level", "error", "--lifespan", "on"],
            env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=log,
            start_new_session=True, preexec_fn=_die_with_parent,
        )
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while time.monotonic() < deadline and process.poll() is None:
            if _healthy(url):
                _server.update(process=process, url=url, home=home)
                atexit.register(stop_embedded_server)
                log.close()
                return url
            time.sleep(0.1)
        if process.poll() != 3:
            break
    _terminate(process)
    log.close()
    raise CastexError(f"the embedded Prefect server did not start within {STARTUP_TIMEOUT_S:.0f} s", path=home / "server.log",
                      hint="see that log; on a busy machine raise CASTEX_PREFECT_STARTUP_TIMEOUT_S; "
                           "or point PREFECT_API_URL at a running Prefect server")


def _terminate(process: subprocess.Popen, grace_s: float = 1.0) -> None:
    """SIGTERM, then SIGKILL after ``grace_s``: castex's exit must not wait on the server's graceful shutdown
    (its database is SQLite with transactions; task results live in the run folder, not in the server)."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def _drain_prefect_queues(timeout_s: float = 10.0) -> None:
    """Send what Prefect still queues for the API (log records, events) while the server still runs.

    Prefect drains these queues from ``threading``'s exit hook, which a normal interpreter exit runs
    before ``atexit``; but ``castex.cli.main`` runs ``atexit`` itself and leaves with ``os._exit``, and
    ``logging.shutdown`` (an earlier ``atexit`` handler, so it runs after this one) then flushed the
    records to a stopped server: ``--- Error logging to API --- All connection attempts failed`` at
    the end of a failed batch. Only the workers this process already imported are drained.
    """
    for module, name in (("prefect.logging.handlers", "APILogWorker"), ("prefect.events.worker", "EventsWorker")):
        worker = getattr(sys.modules.get(module), name, None)
        if worker is None:
            continue
        try:
            worker.drain_all(timeout=timeout_s)
        except Exception:  # noqa: BLE001 - an exit path: a queue that cannot drain must not block the stop
            pass


def stop_embedded_server() -> None:
    """Stop the server this process started (no-op if none), after Prefect's queued logs and events reached it."""
    process = _server.pop("process", None)
    _server.clear()
    if process is not None:
        if process.poll() is None:
            _drain_prefect_queues()
        _terminate(process)


def embedded_server_pid() -> int | None:
    """The running embedded server's pid (tests check that it is gone after castex exits)."""
    process = _server.get("process")
    return process.pid if process is not None and process.poll() is None else None
