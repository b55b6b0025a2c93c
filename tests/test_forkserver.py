"""bench/forkserver.py, the fork server behind tests/cli_helpers.run_cli: a forked child must be what
``python -m MODULE ARGS`` is. Known answer: the same command run both ways (fork, and ``CASTEX_TEST_FORK=0``'s
real exec) gives the same exit status, stdout, stderr and files; the child sees the caller's environment and
cwd, not the server's; a timeout leaves nothing of the run alive; the server refuses to fork with a thread
running or castex imported. Cheap: small probe modules, the servers here preload (almost) nothing, and the
castex commands are ones that never import torch. Prefect, which the CLI server preloads: a child sees what a
fresh import of Prefect gives in the child's own environment, cwd and files (settings, profile, home, logging, a
flow run's API), not the server's."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from cli_helpers import forkserver, run_cli
from prefect_helpers import HTTP, cli_server

PROBE = textwrap.dedent('''
    import atexit, ctypes, json, os, sys
    atexit.register(lambda: print("atexit ran", file=sys.stderr))
    mode = sys.argv[1]
    libc = ctypes.CDLL(None)
    libc.getenv.restype = ctypes.c_char_p
    libc_env = libc.getenv(b"FK_SET")
    print(json.dumps({"argv": sys.argv, "cwd": os.getcwd(), "path0": sys.path[0], "name": __name__,
                      "main": sys.modules["__main__"].__file__, "set": os.environ.get("FK_SET"),
                      "gone": os.environ.get("FK_GONE"), "libc": libc_env and libc_env.decode(),
                      "castex": "castex" in sys.modules}))
    with open("written.txt", "w") as fh:
        fh.write("relative to the cwd\\n")
    print("to stderr", file=sys.stderr)
    if mode == "boom":
        raise RuntimeError("boom")
    if mode == "message":
        sys.exit("a message")
    if mode == "code":
        sys.exit(3)
    if mode == "signal":
        sys.stdout.flush()
        os.kill(os.getpid(), 15)
    if mode == "stdin":
        print(sys.stdin.read().upper())
''')


@pytest.fixture
def probe_dir(tmp_path):
    (tmp_path / "fkprobe.py").write_text(PROBE)
    return tmp_path


def _both(monkeypatch, args, **kw):
    """The same run forked and exec'd (a fresh folder each: files written are compared too)."""
    got = {}
    for how in ("fork", "exec"):
        monkeypatch.setenv("CASTEX_TEST_FORK", "1" if how == "fork" else "0")
        got[how] = run_cli(args, **kw)
    return got["fork"], got["exec"]


@pytest.mark.parametrize("mode,rc", [("ok", 0), ("boom", 1), ("message", 1), ("code", 3), ("signal", -15),
                                     ("stdin", 0)])
def test_fork_and_exec_give_the_same_run(probe_dir, monkeypatch, mode, rc):
    """Exit status (SystemExit codes, an uncaught exception: its traceback from ``<frozen runpy>`` on, a
    signal), stdout, stderr (atexit output included), sys.argv, sys.path[0], ``__main__``, files written
    relative to the cwd: identical between the forked child and ``python -m fkprobe``."""
    fork, exe = _both(monkeypatch, [mode], module="fkprobe", cwd=probe_dir, input="some input")
    assert exe.returncode == rc, exe.stderr
    assert (fork.returncode, fork.stdout, fork.stderr) == (exe.returncode, exe.stdout, exe.stderr)
    assert fork.args == exe.args == [sys.executable, "-m", "fkprobe", mode]
    assert (probe_dir / "written.txt").read_text() == "relative to the cwd\n"
    if mode == "boom":
        assert "<frozen runpy>" in fork.stderr and "RuntimeError: boom\natexit ran\n" in fork.stderr
        assert "forkserver" not in fork.stderr  # the server's frames are not in the traceback
    if mode == "stdin":
        assert "SOME INPUT" in fork.stdout


def test_castex_commands_fork_as_they_exec(monkeypatch, tmp_path):
    """``castex config show --preset paper`` (exit 0, the YAML) and a refused bad input (exit 2, its one
    error line, nothing on stdout): the same both ways."""
    show_f, show_e = _both(monkeypatch, ["config", "show", "--preset", "paper"])
    assert show_e.returncode == 0 and "stage_1" in show_e.stdout
    assert (show_f.returncode, show_f.stdout, show_f.stderr) == (show_e.returncode, show_e.stdout, show_e.stderr)
    bad_f, bad_e = _both(monkeypatch, ["config", "show", "--preset", str(tmp_path / "missing.yaml")])
    assert bad_e.returncode == 2 and bad_e.stderr.startswith("error:") and bad_e.stdout == ""
    assert (bad_f.returncode, bad_f.stdout, bad_f.stderr) == (bad_e.returncode, bad_e.stdout, bad_e.stderr)


@pytest.fixture
def bare_server(probe_dir):
    """A server started with FK_GONE set and nothing preloaded (cheap), stopped (and reaped) after."""
    env = {**os.environ, "FK_GONE": "server's", "PYTHONPATH": str(probe_dir)}
    server = forkserver.ForkServer(preload=(), env=env)
    yield server
    assert server.close() == 0


def _run(server, probe_dir, env, mode="ok", timeout=60):
    return forkserver.run_completed(server, "fkprobe", [mode], env=env, cwd=str(probe_dir), timeout=timeout)


def test_the_child_has_the_callers_environment_and_cwd(bare_server, probe_dir):
    """``os.environ`` replaced wholesale (a variable the server has but the caller unset is gone; one the
    caller set is there, for libc's getenv too); the cwd is the caller's, not the server's."""
    import json

    env = {k: v for k, v in bare_server.env.items() if k != "FK_GONE"}
    env["FK_SET"] = "caller's"
    proc = _run(bare_server, probe_dir, env)
    assert proc.stdout, proc.stderr
    seen = json.loads(proc.stdout.splitlines()[0])
    assert proc.returncode == 0, proc.stderr
    assert (seen["set"], seen["libc"], seen["gone"]) == ("caller's", "caller's", None)
    assert seen["cwd"] == seen["path0"] == str(probe_dir) != bare_server.dir
    assert not seen["castex"] and seen["name"] == "__main__" and seen["main"] == str(probe_dir / "fkprobe.py")
    assert bare_server.cpu_s > 0 and bare_server.runs == 1  # the child's rusage came back


def test_a_timeout_kills_the_child_and_its_descendants(bare_server, probe_dir):
    """Past the caller's timeout: TimeoutExpired as from subprocess.run, and the child's own child — in a
    session of its own, as castex's embedded Prefect server is — is gone too."""
    (probe_dir / "fkspawn.py").write_text(textwrap.dedent('''
        import subprocess, sys, time
        child = subprocess.Popen(["sleep", "300"], start_new_session=True)
        print(child.pid, flush=True)
        time.sleep(300)
    '''))
    started = time.monotonic()
    with pytest.raises(subprocess.TimeoutExpired) as info:
        forkserver.run_completed(bare_server, "fkspawn", [], env=bare_server.env, cwd=str(probe_dir), timeout=3)
    assert time.monotonic() - started < 60
    grandchild = int(info.value.output.split()[0])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(grandchild):
        time.sleep(0.1)
    assert not _alive(grandchild)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _wait_or_say_why(proc: subprocess.Popen, run_pid: int, timeout: float) -> int:
    """``proc.wait(timeout)``; past it, a failure that shows the run's signal state. (How the cause below was found:
    a suite started by `nohup ... &` ignored SIGINT, the fork server inherited that, and the run slept on.)"""
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        try:
            status = Path(f"/proc/{run_pid}/status").read_text()
            state = [ln for ln in status.splitlines() if ln.split(":")[0] in ("State", "SigQ", "SigPnd", "ShdPnd",
                                                                               "SigBlk", "SigIgn", "SigCgt")]
            wchan = Path(f"/proc/{run_pid}/wchan").read_text()
        except OSError as exc:
            state, wchan = [f"the run {run_pid} is gone ({exc})"], ""
        proc.kill()
        pytest.fail(f"the run client did not end in {timeout} s; the run {run_pid}: {state} wchan={wchan!r}")


@pytest.mark.parametrize("preload,why", [("castex", "imported castex"), ("fkthread", "2 threads"),
                                         ("fkviaprefect", "imported prefect")])
def test_the_server_refuses_to_fork_with_castex_imported_or_a_thread(probe_dir, preload, why):
    """A server that imported castex (a child would run the server's copy), runs a second thread (a child
    would inherit its locks) or imported Prefect other than through its PREFECT_PRELOAD handling (a child would
    see the server's settings) answers every request with a refusal instead of forking."""
    (probe_dir / "fkthread.py").write_text("import threading, time\n"
                                           "threading.Thread(target=time.sleep, args=(600,), daemon=True).start()\n")
    (probe_dir / "fkviaprefect.py").write_text("import prefect.context\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(probe_dir), os.environ.get("PYTHONPATH", "")])}
    server = forkserver.ForkServer(preload=(preload,), env=env)
    try:
        assert server.preloaded == [preload] and why in server.refusal and not server.can_run(env)
        with pytest.raises(forkserver.ForkRefused, match=why):
            _run(server, probe_dir, env)
        assert server.runs == 0
    finally:
        server.close()


def test_an_interpreter_start_variable_makes_it_a_real_exec(bare_server):
    """OMP_NUM_THREADS (libgomp reads it when torch loads) or PYTHONHASHSEED differing from the server's: the
    client must not fork (the child could not see its own value)."""
    assert bare_server.can_run(dict(bare_server.env, FK_SET="anything", PYTHONPATH="/elsewhere"))
    assert not bare_server.can_run(dict(bare_server.env, OMP_NUM_THREADS="7"))
    assert not bare_server.can_run(dict(bare_server.env, PYTHONHASHSEED="1"))


def _forks_with_the_value_its_imports_set(probe_dir: Path, preload: str, variable: str, value: str) -> None:
    """A server that preloaded ``preload`` (whose import sets ``variable`` to ``value`` where it is unset, as
    READ_WHEN_USED says): a run without the variable or with that value forks and the child has it, as its own
    import would have set it; a run with another value is refused (its import would have used that one)."""
    import json

    (probe_dir / "fkshow.py").write_text(f"import json, os\nprint(json.dumps(os.environ.get({variable!r})))\n")
    env = {k: v for k, v in os.environ.items() if k != variable}
    env["PYTHONPATH"] = str(probe_dir)
    server = forkserver.ForkServer(preload=(preload,), env=env)
    try:
        for run_env in (env, dict(env, **{variable: value})):
            assert server.can_run(run_env)
            proc = forkserver.run_completed(server, "fkshow", [], env=run_env, cwd=str(probe_dir), timeout=60)
            assert proc.returncode == 0 and json.loads(proc.stdout) == value, proc.stderr
        with pytest.raises(forkserver.ForkRefused, match="a variable its imports used"):
            forkserver.run_completed(server, "fkshow", [], env=dict(env, **{variable: "/elsewhere"}),
                                     cwd=str(probe_dir), timeout=60)
        assert server.runs == 2
    finally:
        assert server.close() == 0


def test_the_inductor_cache_dir_an_import_set_is_the_childs_unless_it_has_another(probe_dir):
    """torch._dynamo's import writes TORCHINDUCTOR_CACHE_DIR into os.environ (READ_WHEN_USED; here a probe module
    does the same)."""
    (probe_dir / "fkcache.py").write_text("import os\nos.environ.setdefault('TORCHINDUCTOR_CACHE_DIR', '/tmp/fk-a')\n")
    _forks_with_the_value_its_imports_set(probe_dir, "fkcache", "TORCHINDUCTOR_CACHE_DIR", "/tmp/fk-a")


def test_a_test_process_that_imported_openimageio_still_forks(probe_dir):
    """OpenImageIO's __init__ sets OpenImageIO_ROOT (its own folder) where it is unset, so a test process that
    imported it (as test_flows' loss-curve check does) has it and the server, which preloads it, did not: the real
    library, the same rule."""
    import OpenImageIO  # noqa: F401 - in this process too

    _forks_with_the_value_its_imports_set(probe_dir, "OpenImageIO", "OpenImageIO_ROOT", os.environ["OpenImageIO_ROOT"])


def test_a_server_that_preloaded_huggingface_counts_home_and_hf_variables(bare_server):
    """huggingface_hub, diffusers and transformers derive constants from HOME, HF_HOME, XDG_CACHE_HOME ... when
    they import (e.g. huggingface_hub.constants.HF_HUB_CACHE): a server that preloaded one must not fork a child
    whose values differ (its copy would keep the server's cache folder). A server that did not (the bare one
    here, the Prefect-only one below, which forks a child with its own HOME) still forks it."""
    changed = [{"HOME": "/elsewhere"}, {"HF_HOME": "/hf"}, {"XDG_CACHE_HOME": "/xdg"}, {"TRANSFORMERS_VERBOSITY": "info"}]
    hf = forkserver.ForkServer(preload=("huggingface_hub.constants",), env=bare_server.env)
    try:
        assert hf.refusal is None and hf.can_run(dict(hf.env, FK_SET="anything"))
        for extra in changed:
            assert not hf.can_run(dict(hf.env, **extra)), extra
            assert bare_server.can_run(dict(bare_server.env, **extra)), extra
    finally:
        assert hf.close() == 0


# What Prefect sees, printed twice: after `import prefect` (settings, profile, home; castex's own first Prefect
# import is `import prefect.context`, in embedded mode) and after `from prefect import flow` (prefect.main: logging
# configured from the PREFECT_LOGGING_* settings), plus log lines in a format set only in the child's environment.
PREFECT_PROBE = textwrap.dedent('''
    import json, logging, os, sys
    os.environ.setdefault("PREFECT_LOGGING_EXTRA_LOGGERS", "fkextra")  # castex too sets defaults, then imports
    before = sorted(m for m in sys.modules if m.split(".")[0] == "prefect")
    import prefect
    import prefect.context
    import prefect.logging.configuration
    import prefect.settings.constants
    import prefect.settings.sources
    from prefect.settings import get_current_settings

    def state():
        s = get_current_settings()
        loggers = {n: [lg.level, lg.propagate, lg.disabled, sorted(f"{type(h).__name__}:{h.level}" for h in lg.handlers),
                       sorted(type(f).__name__ for f in lg.filters)]
                   for n, lg in [("", logging.getLogger()), *logging.root.manager.loggerDict.items()]
                   if isinstance(lg, logging.Logger) and n.split(".")[0] in ("", "prefect", "fkextra")}
        return {"api_url": s.api.url, "home": str(s.home), "home_is_dir": s.home.is_dir(), "retries": s.tasks.default_retries,
                "profile": prefect.context.get_settings_context().profile.name, "logging_level": s.logging.level,
                "extra_loggers": s.logging.extra_loggers, "persist": s.results.persist_by_default,
                "profiles_path": str(s.profiles_path), "telemetry_checked": prefect._internal.analytics._telemetry_initialized,
                "default_home": [str(prefect.settings.constants.DEFAULT_PREFECT_HOME),
                                 str(prefect.settings.sources.DEFAULT_PREFECT_HOME)],
                "logging_configured": sorted(prefect.logging.configuration.PROCESS_LOGGING_CONFIG), "loggers": loggers}

    print(json.dumps({"prefect_modules_before_import": before, **state()}, sort_keys=True, default=str))
    from prefect import flow
    print(json.dumps(state(), sort_keys=True, default=str))
    prefect.logging.get_logger("fkprobe").warning("a prefect warning")
    logging.getLogger("fkextra").warning("an extra logger's warning")
    if sys.argv[1:] == ["flow"]:
        @flow(name="fkprefect-flow", persist_result=False)
        def probe_flow():
            return 42
        done = probe_flow(return_state=True)
        print(json.dumps({"flow_run": str(done.state_details.flow_run_id), "result": done.result()}))
''')


@pytest.fixture(scope="module")
def prefect_server(tmp_path_factory):
    """A server that preloaded Prefect (only it: cheap) in an environment with Prefect settings of its own, which
    no child here has: an API on a dead port, its own PREFECT_HOME and profiles file, logging at ERROR."""
    folder = tmp_path_factory.mktemp("fkserver")
    (folder / "profiles.toml").write_text('active = "server"\n[profiles.server]\nPREFECT_TASKS_DEFAULT_RETRIES = "9"\n')
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env.update(PREFECT_API_URL="http://127.0.0.1:9/api", PREFECT_HOME=str(folder / "home"), PREFECT_LOGGING_LEVEL="ERROR",
               PREFECT_PROFILES_PATH=str(folder / "profiles.toml"), PREFECT_RESULTS_PERSIST_BY_DEFAULT="false")
    server = forkserver.ForkServer(preload=forkserver.PREFECT_PRELOAD, env=env)
    assert server.refusal is None and server.preloaded == list(forkserver.PREFECT_PRELOAD)
    yield server
    assert server.close() == 0


def _prefect_env(server, folder, **extra):
    """The child's Prefect environment, only in the child: settings, a profile file, a home, HOME, and a
    ``.env`` plus ``pyproject.toml [tool.prefect]`` in its cwd (Prefect reads both from the cwd)."""
    (folder / "fkprefect.py").write_text(PREFECT_PROBE)
    (folder / ".env").write_text("PREFECT_RESULTS_PERSIST_BY_DEFAULT=true\n")
    (folder / "pyproject.toml").write_text("[tool.prefect]\n")
    (folder / "profiles.toml").write_text('active = "fkprof"\n[profiles.fkprof]\nPREFECT_TASKS_DEFAULT_RETRIES = "4"\n')
    env = {k: v for k, v in server.env.items() if not k.startswith("PREFECT_")}
    env.update(PYTHONPATH=str(folder), PREFECT_API_URL="http://127.0.0.1:8/api", PREFECT_HOME=str(folder / "home"),
               PREFECT_PROFILES_PATH=str(folder / "profiles.toml"), PREFECT_LOGGING_LEVEL="DEBUG",
               HOME=str(folder / "user"), PREFECT_LOGGING_FORMATTERS_STANDARD_FORMAT="%(levelname)s|%(name)s|%(message)s")
    env.update(extra)
    return env


def _prefect_both(server, folder, env, args=()):
    """The probe forked from ``server`` and exec'd, each with a PREFECT_HOME that does not exist yet."""
    import json
    import shutil

    got = []
    for how in ("fork", "exec"):
        shutil.rmtree(folder / "home", ignore_errors=True)
        if how == "fork":
            proc = forkserver.run_completed(server, "fkprefect", list(args), env=env, cwd=str(folder), timeout=600)
        else:
            proc = subprocess.run([sys.executable, "-m", "fkprefect", *args], env=env, cwd=folder, capture_output=True,
                                  text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        got.append((proc, [json.loads(line) for line in proc.stdout.splitlines()]))
    return got


def _same_loggers(fork: dict, exe: dict) -> None:
    """Every logger the exec'd probe has, configured alike; the fork has, in addition, only loggers that modules
    it has not imported yet created in the server (their import creates them in a fresh process), each in a new
    logger's state (no level or handler, propagating, enabled): the one difference left, by design."""
    assert {n: fork[n] for n in exe} == exe
    for name in set(fork) - set(exe):
        assert fork[name][:4] == [0, True, False, []], (name, fork[name])


@pytest.mark.parametrize("extra,warning", [({}, None), ({"PREFECT_PROFILE": "nope"}, "WARNING: Active profile 'nope'")])
def test_prefect_in_a_forked_child_reads_the_childs_environment(prefect_server, tmp_path, extra, warning):
    """Known answer: what the child's environment, cwd and files say (the API URL, PREFECT_HOME — created by the
    import —, the active profile of PREFECT_PROFILES_PATH and its setting, ``.env``'s setting, DEBUG logging and
    its console format, HOME's default home, a missing profile's warning), seen identically by an exec'd
    ``python -m`` and by the forked child, whose server imported Prefect with different values of each.
    Fails with a naive preload (the server's root settings context, profile, logging configuration)."""
    env = _prefect_env(prefect_server, tmp_path, **extra)
    (fork, (f1, f2)), (exe, (e1, e2)) = _prefect_both(prefect_server, tmp_path, env)
    profile, retries = ("fkprof", 4) if not extra else ("ephemeral", 0)
    assert (e1["api_url"], e1["home"], e1["home_is_dir"], e1["profile"], e1["retries"], e1["persist"]) == \
        ("http://127.0.0.1:8/api", str(tmp_path / "home"), True, profile, retries, True)
    assert e1["default_home"] == [str(tmp_path / "user" / ".prefect")] * 2 and e1["prefect_modules_before_import"] == []
    assert e1["logging_configured"] == [] and e2["logging_configured"] and e2["logging_level"] == "DEBUG"
    assert "fkextra" in e2["loggers"] and e2["extra_loggers"] == ["fkextra"]
    for f, e in ((f1, e1), (f2, e2)):
        _same_loggers(f.pop("loggers"), e.pop("loggers"))
        assert f == e
    assert "WARNING|prefect.fkprobe|a prefect warning" in exe.stderr
    assert f"DEBUG|prefect.profiles|Using profile {profile!r}" in exe.stderr
    assert (warning in exe.stderr) if warning else "WARNING: Active" not in exe.stderr
    assert fork.stderr == exe.stderr and fork.stdout.splitlines()[2:] == exe.stdout.splitlines()[2:]


def test_a_forked_flow_run_lands_on_the_childs_api(prefect_server, tmp_path):
    """A flow run by a child whose PREFECT_API_URL (only in its environment) names this process's CLI Prefect
    server is on that server (GET /flow_runs/ID), forked as exec'd; the server's own URL is a dead port."""
    env = _prefect_env(prefect_server, tmp_path, PREFECT_API_URL=cli_server().url,
                       PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW="ignore")
    for proc, lines in _prefect_both(prefect_server, tmp_path, env, ["flow"]):
        assert lines[-1]["result"] == 42, proc.stderr
        run = HTTP.get(f"{cli_server().url}/flow_runs/{lines[-1]['flow_run']}", timeout=30)
        assert run.status_code == 200 and run.json()["state_type"] == "COMPLETED"
        flow = HTTP.get(f"{cli_server().url}/flows/{run.json()['flow_id']}", timeout=30)
        assert flow.json()["name"] == "fkprefect-flow"


@contextlib.contextmanager
def _caller_signals(sigint) -> Iterator[None]:
    """This (main-thread) test process's SIGINT set to ``sigint`` while the block starts processes: an exec hands
    SIG_IGN on and resets a handler to the default. The suite may run with SIGINT ignored (`nohup make test &` from
    a shell without job control: POSIX ignores SIGINT and SIGQUIT in its background jobs)."""
    old = signal.signal(signal.SIGINT, sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


SIGNAL_STATE = textwrap.dedent('''
    import signal
    handlers = [signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)]
    print([getattr(h, "name", None) or h.__name__ for h in handlers])  # SIG_IGN / SIG_DFL / a function's name
''')


@pytest.mark.parametrize("caller", ["ignores SIGINT", "handles SIGINT"])
def test_a_forked_run_has_the_signal_dispositions_an_exec_by_its_caller_gives(bare_server, probe_dir, caller):
    """Known answer: ``python -m`` exec'd by the same caller. A caller that ignores SIGINT (a background job)
    gives an interpreter that ignores it; one that handles it, Python's KeyboardInterrupt handler; SIGTERM, SIGHUP
    and SIGQUIT as the caller has them, whatever the fork server inherited. The `run` client hands its caller's on.
    (Seen: the suite started by `nohup ... &` gave the server SIGINT ignored, and its forked runs ignored Ctrl-C.)"""
    (probe_dir / "fksigstate.py").write_text(SIGNAL_STATE)
    env = {k: v for k, v in bare_server.env.items() if k != "FK_GONE"}
    ignored = caller == "ignores SIGINT"
    with _caller_signals(signal.SIG_IGN if ignored else signal.default_int_handler):
        forked = forkserver.run_completed(bare_server, "fksigstate", [], env=env, cwd=str(probe_dir), timeout=60)
        execd = subprocess.run([sys.executable, "-m", "fksigstate"], env=env, cwd=str(probe_dir), capture_output=True,
                               text=True, timeout=60, check=False)
        client = subprocess.run([sys.executable, str(forkserver.__file__), "run", bare_server.path, "fksigstate"],
                                env=env, cwd=str(probe_dir), capture_output=True, text=True, timeout=60, check=False)
    assert (forked.returncode, execd.returncode, client.returncode) == (0, 0, 0), forked.stderr + client.stderr
    assert forked.stdout == execd.stdout == client.stdout  # the others: as the suite's own caller left them
    assert forked.stdout.startswith(f"['{'SIG_IGN' if ignored else 'default_int_handler'}', "), forked.stdout


def test_the_run_client_stands_in_for_the_process_it_forks(bare_server, probe_dir, tmp_path):
    """``forkserver.py run SOCKET MODULE ARGS`` (the Blender add-on test's `castex` wrapper): to its caller it is
    ``python -m MODULE ARGS``: the same exit status and output; SIGINT sent to it reaches the run (which handles
    it: exit 130); a SIGKILL of it kills the run; with an environment the server refuses, a real exec (its own
    pid runs the module). Each run's CPU seconds go to --cpu-log, marked forked or not."""
    import json
    import signal

    (probe_dir / "fksig.py").write_text(textwrap.dedent('''
        import os, sys, time
        try:
            print(os.getpid(), flush=True)
            time.sleep(60)
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            sys.exit(130)
    '''))
    log = tmp_path / "cpu.jsonl"
    client = [sys.executable, str(forkserver.__file__), "run", "--cpu-log", str(log), bare_server.path]
    env = {k: v for k, v in bare_server.env.items() if k != "FK_GONE"}
    for mode, rc in (("code", 3), ("signal", -15)):
        got = subprocess.run([*client, "fkprobe", mode], env=env, cwd=probe_dir, capture_output=True, text=True,
                             timeout=60, check=False)
        want = subprocess.run([sys.executable, "-m", "fkprobe", mode], env=env, cwd=probe_dir, capture_output=True,
                              text=True, timeout=60, check=False)
        assert (got.returncode, got.stdout, got.stderr) == (want.returncode, want.stdout, want.stderr) == \
            (rc, want.stdout, want.stderr), got.stderr

    def start(extra=None):
        with _caller_signals(signal.default_int_handler):  # a terminal's foreground job: Ctrl-C is not ignored
            proc = subprocess.Popen([*client, "fksig"], env={**env, **(extra or {})}, cwd=probe_dir,
                                    stdout=subprocess.PIPE, text=True, start_new_session=True)
        return proc, int(proc.stdout.readline())

    proc, pid = start()
    assert pid != proc.pid  # forked by the server
    proc.send_signal(signal.SIGINT)
    assert _wait_or_say_why(proc, pid, 30) == 130 and proc.stdout.read() == "interrupted\n"
    proc, pid = start()
    os.killpg(proc.pid, signal.SIGKILL)  # what the add-on does last (its LocalJob.kill)
    assert proc.wait(30) == -9
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and _alive(pid):
        time.sleep(0.1)
    assert not _alive(pid)
    proc, pid = start({"OMP_NUM_THREADS": "7"})  # a variable only a fresh interpreter reads: refused → exec
    assert pid == proc.pid
    proc.send_signal(signal.SIGINT)
    assert proc.wait(30) == 130
    runs = [json.loads(line) for line in log.read_text().splitlines()]
    # (the SIGKILLed client wrote nothing)
    assert [(r["forked"], r["rc"]) for r in runs] == [(True, 3), (True, -15), (True, 130), (False, None)]
    assert all(r["cpu"] > 0 for r in runs[:3])
