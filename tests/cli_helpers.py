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

A run to completion (:func:`castex_cli`, :func:`run_cli`) is a child forked from ONE fork server per pytest
process (bench/forkserver.py): the server imported torch, numpy, scipy, trimesh, pydantic, typer, Prefect, ...
once, so a child skips that fixed cost (several CPU-s) and imports only castex and what it needs, from its own
sys.path (Prefect's import-time reads of the environment, cwd and files are re-run in the child when it imports
Prefect: it sees its own PREFECT_API_URL, PREFECT_HOME, profile, logging settings); it gets the caller's environment (replaced wholesale), cwd, stdin/stdout/stderr and exit status as
``python -m castex.cli ARGS`` would (tests/test_forkserver.py checks fork against exec). The server is started
on first use, a direct child of this process (its CPU and its children's count in ours once it is reaped, at
exit); :data:`FORK_CPU` sums the children's CPU seconds meanwhile (the cpuprof plugin adds it). A real exec is
kept where the process itself is the point (refusal before torch and within 2 s, imports, signals that a
process handles, Popen; test_flows' SIGKILL test forks: SIGKILL is not handled, the server kills the tree) and
for an environment whose interpreter-start variables differ from the server's (forkserver.STARTUP_PREFIXES,
HF_STARTUP_PREFIXES when it preloaded diffusers/transformers), or when the server refuses the run.
``CASTEX_TEST_FORK=0`` makes every run here a real exec (``python -m castex.cli``), e.g. to compare;
``CASTEX_TEST_FORK_LOG=FILE`` writes which runs forked and why the others did not.
"""

from __future__ import annotations

import atexit
import importlib.util
import os
import resource
import subprocess
import sys
import threading
from pathlib import Path

from prefect_helpers import cli_server

_spec = importlib.util.spec_from_file_location("forkserver",
                                               Path(__file__).resolve().parents[1] / "bench" / "forkserver.py")
forkserver = sys.modules.setdefault("forkserver", importlib.util.module_from_spec(_spec))
if not hasattr(forkserver, "ForkServer"):
    _spec.loader.exec_module(forkserver)
_SERVER: list = []  # this process's fork server, started on first use
_LOCK = threading.Lock()
FORK_CPU = [0.0]  # CPU seconds of the forked runs so far (the server's children: not in our RUSAGE_CHILDREN yet)


def child_cpu() -> float:
    """User + sys CPU seconds of this process's reaped children so far (a real exec's, once it has exited; not a
    forked run's: that is the fork server's child)."""
    use = resource.getrusage(resource.RUSAGE_CHILDREN)
    return use.ru_utime + use.ru_stime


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


def castex_cli(*args: str, timeout: float = 900, embedded: bool = False,
               fork: bool = True) -> subprocess.CompletedProcess:
    """``castex ARGS...`` run to completion (forked, see the module docstring; ``fork=False``: a real exec, for
    a run timed as a user's, whose fixed cost is part of what is measured); returns the completed process
    (stdout/stderr captured) as ``subprocess.run([sys.executable, "-m", "castex.cli", ...])`` would."""
    return run_cli(list(args), env=cli_env(embedded), timeout=timeout, fork=fork)


def fork_server():
    """This process's fork server (bench/forkserver.py), started on first use (a dead one is replaced)."""
    with _LOCK:
        if not _SERVER or _SERVER[0].proc.poll() is not None:
            _SERVER[:] = [forkserver.ForkServer()]
            atexit.register(_SERVER[0].close)
            if _SERVER[0].refusal:  # e.g. a preloaded library started a thread: every run here is a real exec
                print(f"cli_helpers: {_SERVER[0].refusal}; castex runs are real execs", file=sys.stderr)
        return _SERVER[0]


def _log_fork_decision(server, env: dict[str, str]) -> None:
    """One line per run into ``$CASTEX_TEST_FORK_LOG``: ``fork`` or ``exec``, the test, and for an exec the variables
    that differ from the server's (a variable the tests' own process gained later made every run an exec, twice)."""
    ours, theirs = (dict(forkserver.startup_signature(e, server.preload)) for e in (server.env, env))
    differ = sorted(k for k in ours.keys() | theirs.keys() if ours.get(k) != theirs.get(k))
    how = "fork" if server.can_run(env) else "exec"
    with open(os.environ["CASTEX_TEST_FORK_LOG"], "a", encoding="utf-8") as fh:
        fh.write(f"{how}\t{os.environ.get('PYTEST_CURRENT_TEST', '?')}\t{server.refusal or ''}\t{','.join(differ)}\n")


def run_cli(args: list[str], *, env: dict[str, str] | None = None, cwd: str | os.PathLike | None = None,
            timeout: float | None = None, text: bool = True, input: str | bytes | None = None,
            module: str = "castex.cli", fork: bool = True) -> subprocess.CompletedProcess:
    """``subprocess.run([sys.executable, "-m", MODULE, *args], capture_output=True, text=text, env=env,
    cwd=cwd, timeout=timeout, input=input)``: the same CompletedProcess / TimeoutExpired, from a forked child
    unless ``fork`` is false, ``CASTEX_TEST_FORK=0`` or ``env`` changes what only a fresh interpreter reads."""
    env = dict(os.environ if env is None else env)
    cwd = None if cwd is None else os.fspath(cwd)
    if fork and os.environ.get("CASTEX_TEST_FORK", "1") != "0" and sys.platform.startswith("linux"):
        server = fork_server()
        if os.environ.get("CASTEX_TEST_FORK_LOG"):
            _log_fork_decision(server, env)
        if server.can_run(env):
            before = server.cpu_s
            try:
                return forkserver.run_completed(server, module, args, env=env, cwd=cwd, timeout=timeout, text=text,
                                                input=input)
            except forkserver.ForkRefused:  # nothing ran (e.g. a variable the server's imports used differs)
                pass
            finally:
                FORK_CPU[0] += server.cpu_s - before
    return subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=text, env=env, cwd=cwd,
                          timeout=timeout, input=input)
