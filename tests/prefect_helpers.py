"""A real Prefect server (and worker) for tests, and a thin REST client to check what reached it.

Processes are started in their own session and stopped by process group (their PID), never by name.
"""

from __future__ import annotations

import importlib.metadata
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from contextlib import closing
from pathlib import Path
from typing import Any

import httpx

REPO = Path(__file__).resolve().parents[1]
# The fastest whole-DAG settings: the smoke preset with fewer steps, views and pixels, no previews.
MINI = ["stage_1.steps=3", "stage_2.steps=2", "stage_1.views_per_step=1", "stage_2.views_per_step=1",
        "stage_2.resolution=64", "texture.size=64", "export.turntable=false", "export.contact_sheet=false"]


def free_port() -> int:
    with closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def base_env(**extra: str) -> dict[str, str]:
    """The test environment without any Prefect API or home: each caller says which it wants."""
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "PREFECT_HOME", "PREFECT_PROFILE")}
    env.update(PYTHONPATH=os.pathsep.join([str(REPO), env.get("PYTHONPATH", "")]).rstrip(os.pathsep),
               PREFECT_SERVER_ANALYTICS_ENABLED="false")
    env.update(extra)
    return env


# ONE HTTP client for this process's REST calls to the test servers: ``httpx.get``/``post`` build a Client per call,
# and each Client an SSL context that loads certifi's CA bundle, http:// URL or not (≈ 0.2 CPU-s a call on the
# slow 2-core box; a server's health poll every 0.2-0.5 s for its 10-40 s start-up then burned half a core).
# httpx's Client is safe to share between threads; its keep-alive connections also spare the servers a handshake.
HTTP = httpx.Client()


def healthy(url: str, proc: subprocess.Popen, timeout: float, interval: float) -> bool:
    """Poll ``url``/health until it answers 200 (True), ``proc`` exits or ``timeout`` s pass (False)."""
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        try:
            if HTTP.get(f"{url}/health", timeout=2).status_code == 200:
                return True
        except httpx.HTTPError:
            pass
        time.sleep(interval)
    return False


# A new Prefect home's first server start runs every Alembic migration of Prefect's SQLite schema and registers
# its block types: ≈ 8 of its ≈ 16 CPU-s (measured, loaded 2-core box: 16.3 fresh, 7.9 on the same home again).
# A test server's home is new each session, but its empty database is the same file each time for one Prefect
# version: the first server that migrates one leaves a copy here, later ones start from it (Prefect then finds the
# schema at head and migrates nothing). Never used for homes whose database creation a test checks (the
# session's PREFECT_HOME, castex's embedded homes in test_flows). test_prefect_dask's dask run seeds its embedded
# home and checks that its flow runs are in that database.
# The block types in it come from Prefect and its installed collections (prefect.collections entry points:
# prefect-dask): their versions are in the name too, so an upgrade of either makes a new template.
_COLLECTIONS = "-".join(sorted(f"{ep.dist.name}{ep.dist.version}" for ep in
                               importlib.metadata.entry_points(group="prefect.collections") if ep.dist))
TEMPLATE_DB = Path(tempfile.gettempdir()) / (f"castex-prefect-template-{importlib.metadata.version('prefect')}"
                                             f"{'-' + _COLLECTIONS if _COLLECTIONS else ''}-uid{os.getuid()}.db")
# A server on a home seeded from the template skips the block registration (its block types are in the template,
# registered by the server that made it): with the memo off, Prefect neither imports the collections to hash
# the block registry nor upserts every block type and schema. ≈ 1.4 CPU-s of a `prefect server start`'s
# ≈ 6.7, ≈ 0.8 of a CliServer's ≈ 6.5 (measured, NOTE-services.md).
SKIP_BLOCK_REGISTRATION = {"PREFECT_MEMOIZE_BLOCK_AUTO_REGISTRATION": "false",
                           "PREFECT_API_BLOCKS_REGISTER_ON_START": "false"}


def seed_home(home: Path) -> Path:
    """``home`` with a copy of the migrated, empty template database in it (if one was made); returns ``home``."""
    home.mkdir(parents=True, exist_ok=True)
    if TEMPLATE_DB.is_file() and not (home / "prefect.db").exists():
        with sqlite3.connect(TEMPLATE_DB) as src, sqlite3.connect(home / "prefect.db") as dst:
            src.backup(dst)
        (home / ".castex-seeded").touch()  # seeded(): its block types are registered
    return home


def seeded(home: Path) -> dict[str, str]:
    """The block-registration settings for a server on ``home``: skipped where seed_home copied the template in."""
    return SKIP_BLOCK_REGISTRATION if (home / ".castex-seeded").is_file() else {}


def save_template(home: Path) -> None:
    """Keep ``home``'s database as the template, once per machine and Prefect version: call it when a server
    that started on a new home answers its health check (migrated, block types registered, nothing run yet)."""
    if TEMPLATE_DB.is_file() or not (home / "prefect.db").is_file():
        return
    part = TEMPLATE_DB.with_name(f"{TEMPLATE_DB.name}.{os.getpid()}.part")
    with sqlite3.connect(home / "prefect.db") as src, sqlite3.connect(part) as dst:
        src.backup(dst)  # a consistent copy of a live SQLite database (its WAL included)
    os.replace(part, TEMPLATE_DB)  # atomic: another pytest process reads the whole file or none


# Prefect server loop services that no test on a test server relies on, off there (castex's own embedded server,
# castex_flows.server, keeps Prefect's defaults: a user's automations and schedules are theirs). Idle, a test
# `prefect server start` burns ≈ 2.0 CPU-s a minute with every service on and ≈ 1.4 with these off (measured,
# NOTE-services.md); the rest is Prefect's docket worker polling (250 ms, not a setting). Kept on because a test
# relies on it: cancellation_cleanup and cleanup_reconciler (a cancel from the API reaches the worker:
# test_prefect_server's cancel test, the SIGTERM tests), repossessor (the leases of the castex-gpu tag concurrency
# limit, test_prefect_server's library test), task_run_recorder (every test that reads /task_runs), the event
# persister (cheap idle; the events feed the UI shows). A test about one of these services turns it back on.
SERVICES_OFF = {
    # creates runs from deployment schedules: prefect.yaml's nightly cron (02:00 UTC). Every test run is created
    # through the API (create_flow_run / a CLI run); no test waits for or counts a scheduled run
    "PREFECT_SERVER_SERVICES_SCHEDULER_ENABLED": "false",
    # renames a Scheduled run that has not started 15 s after its time "Late": still a SCHEDULED state, which a
    # worker picks up the same; no test reads the name
    "PREFECT_SERVER_SERVICES_LATE_RUNS_ENABLED": "false",
    # fails a paused run past its timeout: castex never pauses or suspends a run
    "PREFECT_SERVER_SERVICES_PAUSE_EXPIRATIONS_ENABLED": "false",
    # marks silent workers offline and their pools / deployments not ready: no test reads those statuses, and a
    # deployment run is created and picked up whatever they say
    "PREFECT_SERVER_SERVICES_FOREMAN_ENABLED": "false",
    # automations (proactive every 5 s, reactive, their actions): no test creates one
    "PREFECT_SERVER_SERVICES_TRIGGERS_ENABLED": "false",
}


def start(cmd: list[str], env: dict[str, str], log: Path, cwd: Path = REPO) -> subprocess.Popen:
    handle = open(log, "wb")
    return subprocess.Popen(cmd, env=env, cwd=cwd, stdout=handle, stderr=subprocess.STDOUT, start_new_session=True)


def stop(proc: subprocess.Popen, timeout: float = 20) -> None:
    """SIGTERM the process group of ``proc`` (its PID), then SIGKILL if it lingers."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout)
    except ProcessLookupError:
        pass


class PrefectServer:
    """``prefect server start`` on a free localhost port with its home in ``home``."""

    def __init__(self, home: Path, log_dir: Path):
        self.home = seed_home(home)  # its tests list the runs they made: an empty migrated database (TEMPLATE_DB)
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}/api"
        self.env = base_env(PREFECT_HOME=str(home), PREFECT_SERVER_LOGGING_LEVEL="WARNING", **SERVICES_OFF,
                            **seeded(self.home))
        self.proc = start([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                           "--port", str(self.port)], self.env, log_dir / "server.log")
        self.log = log_dir / "server.log"
        self._wait_healthy()

    def _wait_healthy(self, timeout: float = 240) -> None:
        if healthy(self.url, self.proc, timeout, interval=0.5):
            save_template(self.home)
            return
        if self.proc.poll() is not None:
            raise RuntimeError(f"prefect server exited: {self.log.read_text(errors='replace')[-3000:]}")
        raise RuntimeError(f"prefect server not healthy after {timeout} s: {self.log.read_text(errors='replace')[-3000:]}")

    def client_env(self, **extra: str) -> dict[str, str]:
        """An environment whose Prefect API is this server (PREFECT_API_URL set)."""
        return base_env(PREFECT_API_URL=self.url, PREFECT_HOME=str(self.home), **extra)

    def post(self, path: str, body: dict | None = None, tries: int = 6) -> Any:
        for attempt in range(tries):  # SQLite under a loaded CI machine answers 503 ("database is locked")
            r = HTTP.post(f"{self.url}{path}", json=body or {}, timeout=60)
            if r.status_code != 503 or attempt == tries - 1:
                break
            time.sleep(2.0 * (attempt + 1))
        r.raise_for_status()
        return r.json()

    def get(self, path: str) -> Any:
        r = HTTP.get(f"{self.url}{path}", timeout=30)
        r.raise_for_status()
        return r.json()

    def flow_runs(self) -> list[dict]:
        return self.post("/flow_runs/filter", {"limit": 200})

    def task_runs(self, flow_run_ids: list[str]) -> list[dict]:
        return self.post("/task_runs/filter", {"flow_runs": {"id": {"any_": flow_run_ids}}, "limit": 200})

    def artifacts(self) -> list[dict]:
        return self.post("/artifacts/filter", {"limit": 200})

    def logs(self, flow_run_ids: list[str]) -> list[dict]:
        out, offset = [], 0
        while True:
            page = self.post("/logs/filter", {"logs": {"flow_run_id": {"any_": flow_run_ids}},
                                              "limit": 200, "offset": offset})
            out += page
            if len(page) < 200:
                return out
            offset += 200

    def stop(self) -> None:
        stop(self.proc)


def upstream_names(task_runs: list[dict]) -> dict[str, set[str]]:
    """``{task name: names of the task runs its inputs name}`` — the run graph the Prefect UI draws."""
    by_id = {t["id"]: t["task_key"].split("-")[1] if t["task_key"].startswith("castex-") else t["name"]
             for t in task_runs}
    return {by_id[t["id"]]: {by_id[i["id"]] for inputs in t["task_inputs"].values() for i in inputs
                             if i.get("input_type") == "task_run" and i["id"] in by_id} for t in task_runs}


def overlaps(a: dict, b: dict) -> bool:
    """Whether two finished runs' [start_time, end_time] intervals overlap (ISO timestamps from the API)."""
    from datetime import datetime

    def span(r):
        return datetime.fromisoformat(r["start_time"]), datetime.fromisoformat(r["end_time"])

    (a0, a1), (b0, b1) = span(a), span(b)
    return a0 < b1 and b0 < a1


def _die_with_parent() -> None:  # runs in the child between fork and exec: no orphan if pytest is killed
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


class CliServer:
    """The Prefect API server that this pytest process's ``castex`` CLI runs report to (tests/cli_helpers.py).

    Each ``castex`` process otherwise starts its own embedded server (≈ 10 CPU-s of its ≈ 29 CPU-s fixed
    cost, measured); the suite starts ≈ 55. The same uvicorn app castex embeds (castex_flows.server), no UI,
    with its own home: never the session's PREFECT_HOME, whose ``prefect.db`` the embedded-mode tests check.
    Kept apart from the ``prefect_server`` fixture's server, whose tests list *all* its flow runs.
    Started at most once per pytest process (xdist worker), stopped at exit.
    """

    def __init__(self) -> None:
        import importlib.util

        self.home = seed_home(Path(tempfile.mkdtemp(prefix="castex-test-cli-server-")))
        prefect_dir = Path(importlib.util.find_spec("prefect").origin).parent
        # the flags castex's embedded server runs with (castex_flows.server): the same server, minus the process
        env = base_env(PREFECT_HOME=str(self.home), PREFECT_UI_ENABLED="0", PREFECT__SERVER_EPHEMERAL="1",
                       PREFECT__SERVER_FINAL="1", PREFECT_SERVER_LOGGING_LEVEL="WARNING", **SERVICES_OFF,
                       **seeded(self.home))
        self.log = self.home / "server.log"
        for _ in range(3):  # the port can be taken between choosing and binding it (uvicorn exits 3)
            self.port = free_port()
            self.url = f"http://127.0.0.1:{self.port}/api"
            with open(self.log, "ab") as handle:
                self.proc = subprocess.Popen(
                    [sys.executable, "-m", "uvicorn", "--app-dir", str(prefect_dir.parent), "--factory",
                     "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(self.port),
                     "--log-level", "error", "--lifespan", "on"], env=env, cwd=self.home, stdin=subprocess.DEVNULL,
                    stdout=handle, stderr=subprocess.STDOUT, start_new_session=True, preexec_fn=_die_with_parent)
            if healthy(self.url, self.proc, 400, interval=0.2):
                save_template(self.home)
                return
            if self.proc.poll() != 3:
                break
        stop(self.proc)
        raise RuntimeError(f"the tests' CLI Prefect server did not start: {self.log.read_text(errors='replace')[-3000:]}")

    def client_env(self, **extra: str) -> dict[str, str]:
        """An environment whose Prefect API is this server, with a client home of its own (not the server's)."""
        return base_env(PREFECT_API_URL=self.url, PREFECT_HOME=str(self.home / "client"), **extra)

    get = PrefectServer.get  # the same REST reads as the `prefect server start` one

    def stop(self) -> None:
        stop(self.proc, timeout=5)


_cli_server: list[CliServer] = []


def cli_server() -> CliServer:
    """This process's :class:`CliServer`, started on first use (a dead one is replaced)."""
    import atexit

    if not _cli_server or _cli_server[0].proc.poll() is not None:
        _cli_server[:] = [CliServer()]
        atexit.register(_cli_server[0].stop)
    return _cli_server[0]
