"""bench/forkserver.py, the fork server behind tests/cli_helpers.run_cli: a forked child must be what
``python -m MODULE ARGS`` is. Known answer: the same command run both ways (fork, and ``CASTEX_TEST_FORK=0``'s
real exec) gives the same exit status, stdout, stderr and files; the child sees the caller's environment and
cwd, not the server's; a timeout leaves nothing of the run alive; the server refuses to fork with a thread
running or castex imported. Cheap: small probe modules, the servers here preload (almost) nothing, and the
castex commands are ones that never import torch."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time

import pytest

from cli_helpers import forkserver, run_cli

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


@pytest.mark.parametrize("preload,why", [("castex", "imported castex"), ("fkthread", "2 threads")])
def test_the_server_refuses_to_fork_with_castex_imported_or_a_thread(probe_dir, preload, why):
    """A server that imported castex (a child would run the server's copy) or runs a second thread (a child
    would inherit its locks) answers every request with a refusal instead of forking."""
    (probe_dir / "fkthread.py").write_text("import threading, time\n"
                                           "threading.Thread(target=time.sleep, args=(600,), daemon=True).start()\n")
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
