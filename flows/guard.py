"""The flow-run command of castex's deployments: ``python -m castex_flows.guard`` (prefect.yaml's
``job_variables.command``), run by a Prefect process worker instead of ``python -m prefect.engine``.

Why: a SIGTERM to the worker itself (``kill <worker pid>``, a machine shutting down) makes Prefect 3.9's
process worker cancel its flow-run task, and the cleanup of that task (anyio's ``Process.aclose`` under
cancellation) SIGKILLs the flow-run process at once: the stage never reaches its step boundary, no
manifest is written and the flow run stays Running on the server. So this guard is the process the
worker starts (and kills), and Prefect's real engine runs as *its* child in a session of its own, where
the worker's kill does not reach it:

- a SIGTERM/SIGINT to the guard (a Prefect cancel, Ctrl-C in the worker's terminal) is forwarded to the
  engine, and the guard waits for it, so the worker still sees the run end when it really ends;
- when the guard dies (the worker's SIGKILL), the engine sends itself SIGTERM: castex stops at the next
  step boundary with a checkpoint (castex.interrupt), writes ``manifest.json`` and reports the Cancelled
  state to the server itself;
- the engine writes its stdout/stderr to two files under ``$PREFECT_HOME/castex-flow-runs/`` that the
  guard copies to its own output (the worker's console); a pipe would break (EPIPE) when the guard dies
  mid-run. The files are removed after a run the guard saw to its end and kept when it did not.

A signal that reaches the engine directly as well (systemd stops the whole service cgroup) is not
delivered twice: the engine side skips the forwarded copy when castex already saw one. Stdlib only and
no castex import in either process: the engine must import castex from wherever the deployment's pull
step puts it (a checkout, a git clone), not from here.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLL_S = 0.1  # how often the guard copies the engine's output and checks whether it ended

# Runs in the engine process (``python -c``): a thread turns the guard's bytes (signal numbers) and the
# end of the guard (EOF on the pipe) into signals to this process, then Prefect's engine runs as __main__.
ENGINE_BOOT = r"""
import os, runpy, signal, sys, threading
fd = int(sys.argv.pop(1))

def watch():
    forwarded = 0
    while True:
        try:
            data = os.read(fd, 1)
        except OSError:
            data = b""
        stop = sys.modules.get("castex.interrupt")
        seen = stop is not None and stop.requested()
        if not data:  # the guard is gone (the worker killed it): stop as if SIGTERM had come here
            if not forwarded and not seen:
                os.kill(os.getpid(), signal.SIGTERM)
            return
        if forwarded or not seen:  # the first forwarded copy of a signal castex already had is skipped
            os.kill(os.getpid(), data[0])
        forwarded += 1

threading.Thread(target=watch, name="castex-guard", daemon=True).start()
sys.path[0] = os.getcwd()  # as `python -m` has it (not "", which would follow a pull step's chdir)
module = sys.argv.pop(1)
runpy.run_module(module, run_name="__main__", alter_sys=True)
"""


def output_folder() -> Path:
    """Where the engine's output files go: ``$PREFECT_HOME/castex-flow-runs`` (Prefect's default home
    ``~/.prefect``), else the temp folder."""
    folder = Path(os.environ.get("PREFECT_HOME") or "~/.prefect").expanduser() / "castex-flow-runs"
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return folder
    except OSError:
        return Path(tempfile.gettempdir())


def parent_ignores_sigint(pid: int | None = None) -> bool:
    """Whether the worker (this process's parent) ignores SIGINT, from ``/proc/PID/status`` (False where
    that cannot be read). Prefect's worker answers a SIGTERM with a SIGINT to itself; a worker that ignores
    SIGINT (started with ``&`` by a non-interactive shell, which sets SIGINT to SIG_IGN for it, or from a
    process that ignored it: the disposition is inherited) then neither stops nor kills this guard, and
    the flow run goes on to its end."""
    try:
        status = Path(f"/proc/{os.getppid() if pid is None else pid}/status").read_text()
        mask = int(next(line.split()[1] for line in status.splitlines() if line.startswith("SigIgn:")), 16)
    except (OSError, StopIteration, ValueError, IndexError):
        return False
    return bool(mask >> (signal.SIGINT - 1) & 1)


def _copy(source, sink) -> object:
    """Copy what ``source`` gained since the last call to ``sink``; a sink that broke (the worker is gone)
    becomes None, and the engine's output stays only in its file."""
    while chunk := source.read(1 << 16):
        if sink is None:
            continue
        try:
            sink.write(chunk)
            sink.flush()
        except OSError:
            sink = None
    return sink


def main(argv: list[str] | None = None) -> int:
    """``python -m castex_flows.guard [MODULE [ARG…]]``: run ``python -m MODULE ARG…`` (default
    ``prefect.engine``) guarded as the module docstring says; returns (or ends by) the engine's status."""
    argv = list(sys.argv[1:] if argv is None else argv) or ["prefect.engine"]
    if sys.platform == "win32":  # no sessions or pass_fds: run the engine as Prefect would
        return subprocess.call([sys.executable, "-m", *argv])
    run_id = os.environ.get("PREFECT__FLOW_RUN_ID", "flow-run")
    folder = output_folder()
    out_fd, out_path = tempfile.mkstemp(prefix=f"{run_id}-", suffix=".out", dir=folder)
    err_fd, err_path = tempfile.mkstemp(prefix=f"{run_id}-", suffix=".err", dir=folder)
    read_end, write_end = os.pipe()

    def forward(signum, _frame):
        try:
            os.write(write_end, bytes([signum]))
        except OSError:  # the engine already ended
            pass

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, forward)
    engine = subprocess.Popen([sys.executable, "-c", ENGINE_BOOT, str(read_end), *argv],
                              stdin=subprocess.DEVNULL, stdout=out_fd, stderr=err_fd, pass_fds=(read_end,),
                              start_new_session=True)
    for fd in (read_end, out_fd, err_fd):
        os.close(fd)
    print(f"castex guard: flow run {run_id}: engine PID {engine.pid} (own session; SIGTERM/SIGINT here are "
          f"forwarded to it; it stops at the next step boundary if this process is killed); output {out_path} "
          f"{err_path}", file=sys.stderr, flush=True)
    if parent_ignores_sigint():
        print(f"castex guard: warning: the worker (PID {os.getppid()}) ignores SIGINT, so a SIGTERM to it stops "
              "neither the worker nor this flow run (Prefect's worker turns SIGTERM into SIGINT to itself); start "
              "the worker with SIGINT at its default (not with `&` from a script without `set -m`), or cancel "
              "the run (`prefect flow-run cancel ID`)", file=sys.stderr, flush=True)
    sinks = [sys.stdout.buffer, sys.stderr.buffer]
    with open(out_path, "rb") as out, open(err_path, "rb") as err:
        while True:
            ended = engine.poll() is not None
            sinks = [_copy(out, sinks[0]), _copy(err, sinks[1])]
            if ended:
                break
            time.sleep(POLL_S)
    if all(sinks):  # everything reached the worker: the files are not needed
        for path in (out_path, err_path):
            os.unlink(path)
    code = engine.returncode
    if code < 0:  # ended by a signal: end the same way, so the worker reports what Prefect would
        if -code in (signal.SIGTERM, signal.SIGINT):
            signal.signal(-code, signal.SIG_DFL)
        os.kill(os.getpid(), -code)
        time.sleep(1)  # the signal ends this process here
        return 128 - code
    return code


if __name__ == "__main__":
    sys.exit(main())
