"""A fork server: one interpreter imports the heavy third-party libraries once, then forks a child per run,
and the child becomes ``python -m MODULE ARGS`` (or ``python SCRIPT ARGS``) with the caller's environment, cwd,
stdin/stdout/stderr. Used by the tests' CLI runs (tests/cli_helpers.py), bench/mutants.py's pytest runs and, through
its ``run`` client (a process that stands in for the run: signals passed on, its exit status), the `castex`
executable that tests/test_blender_addon.py gives Blender.
bench/gpu_check.sh's CPU dry run keeps its own (bench/gpucheck_forkserver.py): its sections run this checkout,
so it preloads castex too, which this server refuses (measured: the dry run on this one 79.7 -> 88.2 CPU-s).

Why: every ``python -m castex.cli ...`` the tests start pays interpreter start plus importing torch, numpy,
scipy, trimesh, PIL, pydantic, typer, ... (several CPU-s) before any work; the suite starts well over 100.
A forked child finds those modules already imported; everything else (castex, castex_flows, flows, the
tests) it imports itself, from its own sys.path, exactly as a fresh interpreter would.

What a child gets, and how it matches ``python -m MODULE ARGS`` (tests/test_forkserver.py checks the ones a
test can tell apart):
- stdin/stdout/stderr: the caller's fds, passed over a unix socket (SCM_RIGHTS) and dup2'd onto 0/1/2;
- cwd, umask, ``os.environ`` replaced wholesale (libc's environment too: ``os.environ`` calls putenv);
- ``sys.path`` = [cwd, PYTHONPATH entries made absolute, the interpreter's own path], as ``python -m`` builds
  it; ``sys.argv`` / ``sys.orig_argv``; the module run by ``runpy._run_module_as_main``, the function
  ``python -m`` itself calls (so ``sys.modules["__main__"]`` is the module, and a traceback starts at
  ``<frozen runpy>`` as it does with exec);
- the exit status: SystemExit codes as the interpreter maps them, an uncaught exception's traceback on
  stderr (through ``sys.excepthook``) and status 1, a signal's death as ``-N``; then the interpreter's normal
  finalisation (atexit handlers, flushing), since the child returns to the top like a fresh one;
- a state that import-time code captured from the server's cwd or environment is reset where it exists
  (rich's ``_IMPORT_CWD``, multiprocessing's ``ORIGINAL_DIR``), numpy's legacy global RNG reseeded from the
  OS as a fresh import would; the server's SIGCHLD/SIGTERM handlers and wakeup fd are undone;
- the caller's ignored signals (of FORWARDED; exec keeps a SIG_IGN, so a shell's background job or nohup hands
  its ignored SIGINT/SIGQUIT/SIGHUP on), ignored; the others as a fresh interpreter sets them (SIGINT raises
  KeyboardInterrupt, the rest their default), whatever the server itself inherited;
- OpenBLAS's thread count as a fresh interpreter would start it (the server loads it with one thread: a pool
  of threads would forbid the fork), numpy's and scipy's both;
- the preloaded objects frozen (``gc.freeze``): a child's collections skip them instead of touching (and so
  copying) their pages, until its last atexit handler unfreezes them for the final collection;
- a parent-death signal (SIGKILL) if the server dies, and a process group of its own, so that a timeout
  (the caller's) kills the child's process group and every descendant (found through /proc; an embedded
  Prefect server in its own session included), as ``subprocess.run``'s timeout kills the child.

What is NOT per child, so the client runs a real exec instead (``ForkServer.can_run``): whatever the
interpreter, the dynamic loader, libgomp/OpenBLAS or the preloaded modules read from the environment when
they start or import (``STARTUP_PREFIXES``: PYTHON* but PYTHONPATH, OMP_*, LD_*, TORCH*, LANG/LC_*, TQDM_*,
FSSPEC_*, ...; found by importing each PRELOAD module under a recording ``os.environ``): a child whose
environment differs from the server's there would not see its own values. The hash seed is the server's.

Prefect (PREFECT_PRELOAD) is preloaded although its import reads the environment, the cwd's .env /
prefect.toml / pyproject.toml, the profiles file, HOME, argv and the terminal (prefect.context's root settings
context, prefect.main's logging set-up, analytics, plugins): the server imports it in a neutral environment
with its logging set-up skipped, and a child takes the prefect modules out of ``sys.modules`` until it imports
one, then puts back what that import would load and re-runs the statements that read those (PREFECT_INIT, in
their own module, file and line), so it sees what a fresh import in its own environment sees, when it imports
(castex sets Prefect's defaults just before). Left different, by design: loggers that prefect modules the
child has not imported yet created in the server exist (each as a new logger is: no level, no handler).

The server refuses to fork (each request; its ready line says so at start, and the client then runs real
execs) while it has more than one thread (a child
would inherit locks held by threads that do not exist in it) or once it has imported one of REFUSED
(castex or the tests: a child would run the server's copies, not its own), or Prefect when a PREFECT_INIT
statement is not found (another Prefect version: its import-time reads must be checked again).

    python bench/forkserver.py serve SOCKET PARENT_PID PRELOAD,... [REFUSED,...]   # ForkServer starts it

The server is a direct child of the client's process, dies with it (PR_SET_PDEATHSIG, and stdin's EOF when
the client closes it), reaps its children (and, as a child subreaper, their orphans) and reports each run's
rusage (os.wait4: the child and its waited-for descendants) so the client can count the CPU time.
"""

from __future__ import annotations

import gc
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

# Third-party modules a `castex` CLI process imports that were checked to read nothing at import that a child
# needs different (environment: only the STARTUP_PREFIXES names; cwd: rich and multiprocessing, reset in the
# child) and to start no thread (one thread after importing each, /proc/self/task).
CLI_PRELOAD = ("numpy", "numpy.random", "scipy.linalg", "scipy.ndimage", "scipy.spatial", "scipy.sparse",
               "scipy.optimize", "torch", "PIL.Image", "trimesh", "embreex", "xatlas", "OpenImageIO", "imageio",
               "pydantic", "pydantic_core", "pydantic_settings", "yaml", "click", "typer", "typer.main", "rich",
               "rich.console", "httpx", "anyio", "certifi", "griffe", "jinja2", "fsspec", "pathspec", "jsonschema",
               "referencing", "coolname", "pendulum", "websockets", "dotenv", "opentelemetry.trace", "h2",
               "prometheus_client", "dateutil", "cloudpickle", "sqlalchemy", "fastapi", "starlette", "uvicorn",
               "trio", "attr", "tqdm", "pygments", "networkx", "charset_normalizer", "pymeshlab", "annotated_types",
               "h11", "httpcore", "slugify", "typing_extensions", "jsonschema_specifications", "colorama", "asyncio",
               "email.message", "http.client", "unittest.mock", "zipfile", "sqlite3", "aiosqlite", "readchar", "toml",
               "humanize", "exceptiongroup", "sniffio", "amplitude", "torchgen",
               # imported by diffusers.utils (a fresh run's guidance: castex.guidance.deepfloyd/tiny): ≈ 1.5 CPU-s a
               # child otherwise pays (measured, NOTE-e2e.md). diffusers and transformers themselves are not
               # preloaded: huggingface_hub, accelerate and botocore read HOME at import, which a child may change
               # (test_forkserver's Prefect probe does)
               "torch._dynamo",
               # a fresh run's guidance (castex.guidance.tiny / deepfloyd / tiny_sd): ≈ 2.5 CPU-s a child otherwise
               # pays. They read HOME, HF_* and more at import: HF_STARTUP_PREFIXES, which a server that preloaded
               # them counts as startup variables (startup_signature)
               "diffusers", "transformers", "diffusers.models.unets.unet_2d_condition",
               "diffusers.models.autoencoders.autoencoder_kl", "diffusers.schedulers",
               "transformers.models.t5.modeling_t5", "transformers.models.clip.modeling_clip",
               "transformers.tokenization_utils_fast")
# Prefect: the modules a castex run imports (these pull in the other ~240 prefect.* of a cached MINI run). Prefect
# reads its settings and more when imported; what it captured is re-run in each child at its first `import prefect`
# (see PREFECT_INIT), so the preloaded copy is the one a fresh import of the child's environment would give.
PREFECT_PRELOAD = ("prefect.main", "prefect.artifacts", "prefect.flow_engine", "prefect.task_engine",
                   "prefect.task_runners", "prefect.results", "prefect.runtime.flow_run", "prefect.runtime.task_run",
                   "prefect.runtime.deployment", "prefect.logging.handlers", "prefect.events.worker",
                   "prefect.futures", "prefect.cache_policies", "prefect.states", "prefect.utilities.visualization")
CLI_PRELOAD = CLI_PRELOAD + PREFECT_PRELOAD
REFUSED = ("castex", "castex_flows", "flows", "tests", "conftest", "cli_helpers", "prefect_helpers")
# Every top-level statement of Prefect's modules that reads the environment, the cwd, files, argv or the terminal
# when Prefect is imported (found 2026-12-24, prefect 3.9.8: importing the run's prefect modules under a
# recording os.environ / open audit hook, and diffing every prefect module's globals and pydantic field defaults
# between two imports with different environments, HOME, cwd files): (module, statement as ast.unparse writes
# it, or its start), in the order a fresh import runs them. A child re-runs them, compiled at their own file and
# line, in their module's namespace, when it first imports prefect. The server's own import runs them in a
# neutral environment (no PREFECT_*, a throw-away PREFECT_HOME) and with setup_logging a no-op, so that no
# logging configuration is left for a child to undo. A statement not found (another Prefect version): the
# server does not preload Prefect (it refuses, and every run is a real exec).
PREFECT_INIT = (
    ("prefect.settings.constants", "DEFAULT_PREFECT_HOME = Path.home() / '.prefect'"),  # HOME
    ("prefect.settings.models.plugins", "_warn_on_deprecated_env_prefix()"),  # PREFECT_EXPERIMENTS_PLUGINS_*
    ("prefect.context", "GLOBAL_SETTINGS_CONTEXT: SettingsContext = root_settings_context()"),  # env, profiles,
    # .env/prefect.toml/pyproject.toml in the cwd, argv `--profile`, mkdir PREFECT_HOME, missing-profile warning
    ("prefect", "_initialize_sdk_analytics()"),  # DO_NOT_TRACK, CI detection, the terminal, the first-run notice
    ("prefect", "_initialize_plugins()"),  # plugins.enabled and their start-up hooks
    ("prefect.main", "prefect.logging.configuration.setup_logging()"),  # PREFECT_LOGGING_*, logging.yml
    ("prefect.main", "prefect.logging.get_logger('profiles').debug("),  # "Using profile ..." at DEBUG
)
# what PREFECT_INIT resets first, as a fresh interpreter has it (flags the server's import set)
PREFECT_FRESH = (("prefect._internal.analytics", "_telemetry_initialized", False),)
# environment names read at interpreter start / by the loader / by libgomp, OpenBLAS, MKL / by a preloaded
# module at import (checked 2026-12-24 by importing CLI_PRELOAD under a recording os.environ: every name read
# matches one of these, except HOME/PYTHONUSERBASE/_PYTHON_* that sysconfig reads for the user site, which does
# not exist here, and the whole environment that tqdm scans for TQDM_*): a child must have the server's values
STARTUP_PREFIXES = ("PYTHON", "OMP_", "GOMP_", "KMP_", "MKL_", "OPENBLAS", "BLIS_", "NPY_", "NUMPY_", "SCIPY_",
                    "PILLOW_", "TORCH", "PYTORCH", "FX_", "KINETO", "COMPILE_STROBELIGHT", "LD_", "MALLOC_",
                    "GLIBC_TUNABLES", "LANG", "LC_", "TYPER_", "_TYPER", "NETWORKX", "_NETWORKX", "GRIFFE_",
                    "COOLNAME_", "PENDULUM_", "PYDANTIC_", "OTEL_", "PROMETHEUS", "prometheus_multiproc_dir",
                    "FSSPEC_", "IMAGEIO_", "OpenImageIO", "OPENIMAGEIO", "TQDM_", "SOURCE_DATE_EPOCH",
                    # read when Prefect's modules import: httpx's module-level SSL contexts (prefect.blocks.webhook),
                    # APISettings.ssl_cert_file's default, websockets' limits (prefect.events.clients)
                    "SSL_CERT", "SSLKEYLOGFILE", "WEBSOCKETS_",
                    # read when torch._dynamo imports (inductor's user and temp dir, CI, compiler and its config,
                    # sympy's): checked the same way on 2026-12-24
                    "USER", "LOGNAME", "LNAME", "TMP", "TEMP", "CI", "CXX", "SYMPY_", "MPMATH_", "SAGE_", "INDUCTOR",
                    "AOT", "PT2_", "FAKE_", "LOG_", "PARTITIONER_", "CUTLASS_", "CUTEDSL_", "ENABLE_", "DUMP_AOTI",
                    "UNSAFE_")
# read when diffusers / transformers (huggingface_hub, accelerate, botocore, psutil, kernels) import, checked the same
# way on 2026-12-24 (diffusers' import_utils also scans the environment for COLAB_*): startup variables only of a
# server that preloaded one of HF_LIBS (test_forkserver's Prefect-only server forks a child with its own HOME)
HF_LIBS = ("diffusers", "transformers", "huggingface_hub", "accelerate")
HF_STARTUP_PREFIXES = ("HOME", "XDG_CACHE_HOME", "HF_", "HUGGINGFACE_", "DIFFUSERS_", "TRANSFORMERS_", "ACCELERATE_",
                       "AWS_", "BOTO", "USE_TF", "USE_TORCH", "USE_SAFETENSORS", "XLA_", "NPU_", "SM_HP_", "COLAB_",
                       "COLUMNS", "LINES", "CLAUDE_CONFIG_DIR", "DISABLE_TELEMETRY", "DO_NOT_TRACK",
                       "DISABLE_KERNEL_MAPPING", "EAGER_IMPORT", "OAUTH_", "OPENID_PROVIDER_URL", "PSUTIL_",
                       "SPACE_SIGNING_SECRET")
PER_CHILD = ("PYTHONPATH",)  # rebuilt in each child (sys.path)
# Not in the signature: torch._inductor's cache_dir() writes its default into os.environ the first time it is
# called, and importing torch._dynamo (preloaded) calls it, so a test process that imported diffusers has it and
# its server's environment had not: every later run in that process was a real exec. The server instead refuses a
# run whose value differs from the one its imports used (a child without it gets that value, as its import would
# have set it: set_by_imports). OpenImageIO_ROOT likewise: OpenImageIO's __init__ sets it (its own folder) where
# unset, so a test process that imported OpenImageIO itself (test_flows' loss-curve check) had it and every later
# run of that process was a real exec (measured: tests/test_flows.py's refine, editing, planted, third-party tests).
READ_WHEN_USED = ("TORCHINDUCTOR_CACHE_DIR", "OpenImageIO_ROOT")
PR_SET_PDEATHSIG, PR_SET_CHILD_SUBREAPER = 1, 36


def startup_signature(env: dict[str, str], preload=()) -> tuple:
    """The part of ``env`` that only a fresh interpreter would read (see the module docstring), for a server that
    preloaded ``preload`` (READ_WHEN_USED: see there)."""
    prefixes = STARTUP_PREFIXES + (HF_STARTUP_PREFIXES if any(n.split(".")[0] in HF_LIBS for n in preload) else ())
    return tuple(sorted((k, v) for k, v in env.items() if k.startswith(prefixes)
                        and k not in PER_CHILD + READ_WHEN_USED))


def _prctl(option: int, value: int) -> None:
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(option, value)


# --- the server ------------------------------------------------------------------------------------------

def _descendants(pid: int) -> list[int]:
    """Every live descendant of ``pid`` (any session or process group), from /proc's parent links."""
    children: dict[int, list[int]] = {}
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/stat", "rb") as fh:
                    ppid = int(fh.read().rsplit(b")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):  # it ended meanwhile
                continue
            children.setdefault(ppid, []).append(int(name))
    found, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), ()):
            found.append(child)
            todo.append(child)
    return found


def _kill_tree(pid: int) -> None:
    """SIGKILL ``pid``'s descendants, its process group and ``pid`` (a timeout: nothing of the run survives)."""
    for p in [*_descendants(pid), pid]:
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    try:
        os.killpg(pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):  # the group is gone (or was never made)
        pass


def refusal(refused: tuple[str, ...] = REFUSED) -> str | None:
    """Why this process must not fork a child now (None: it may)."""
    threads = len(os.listdir("/proc/self/task"))
    if threads != 1:
        return f"fork server: {threads} threads; a child would inherit locks held by threads it does not have"
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in refused)
    if leaked:
        return f"fork server: it imported {', '.join(leaked[:5])}; a child would run these, not its own"
    return None


def _serve(path: str, parent: int, preload: list[str], refused: tuple[str, ...] = REFUSED, watch_stdin: bool = True,
           serve_only_if_clean: bool = False):
    """The server loop. Returns None when the client is gone, or, in a forked child, ``(request, fds)``.
    ``watch_stdin``: stop at stdin's EOF (the Python client's pipe; a shell's background job has /dev/null,
    and stops the server with SIGTERM). ``serve_only_if_clean``: exit 3 without binding the socket when the
    preloading left a refusal (a shell client then runs fresh interpreters), else refuse each request."""
    _prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the client died before the line above took effect
        return None
    _prctl(PR_SET_CHILD_SUBREAPER, 1)  # a child's orphans come back to us: reaped, killable, counted
    # OpenBLAS (numpy's and scipy's) starts its thread pool when loaded, unless told to use one thread: a server
    # with threads must not fork. So it loads with one, and each child sets the count a fresh interpreter would
    # have started with (its environment's STARTUP_PREFIXES values are the server's, so the count is too).
    blas_threads = _blas_threads(os.environ)
    signature, before = startup_signature(dict(os.environ), preload), dict(os.environ)
    saved = os.environ.get("OPENBLAS_NUM_THREADS")
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    loaded = []
    prefect = [n for n in preload if n.split(".")[0] == "prefect"]
    for name in [n for n in preload if n not in prefect]:
        try:
            __import__(name)
            loaded.append(name)
        except Exception as exc:  # noqa: BLE001 - a child that needs it imports it itself and reports the error
            print(f"fork server: preloading {name} failed: {exc}", file=sys.stderr, flush=True)
    global _PREFECT_INIT_CODE
    if prefect:
        _PREFECT_INIT_CODE, why = _preload_prefect(prefect, loaded)
        if _PREFECT_INIT_CODE is None:
            print(f"fork server: {why}; Prefect is refused", file=sys.stderr, flush=True)
    if _PREFECT_INIT_CODE is None:  # Prefect imported otherwise (or failed): a child would see the server's
        refused = (*refused, "prefect")
    if saved is None:
        del os.environ["OPENBLAS_NUM_THREADS"]
    else:
        os.environ["OPENBLAS_NUM_THREADS"] = saved
    # the preloaded objects go to the GC's permanent generation: a child's collections never walk them, so they
    # never touch (and copy-on-write) their pages; the child unfreezes them at exit (see _child)
    gc.collect()
    gc.freeze()
    if serve_only_if_clean and refusal(refused) is not None:
        print(f"{refusal(refused)}: not serving", file=sys.stderr, flush=True)
        raise SystemExit(3)
    base_path = sys.path[1:]  # without this script's folder; the server's PYTHONPATH entries taken out below
    own = _pythonpath(os.environ.get("PYTHONPATH", ""), os.getcwd())
    base_path = [p for p in base_path if p not in own]
    # what importing set in os.environ (OpenImageIO: OpenImageIO_ROOT, if unset): a child's import would have
    set_by_imports = {k: v for k, v in os.environ.items() if before.get(k) != v}
    used_by_imports = {k: os.environ[k] for k in READ_WHEN_USED if k in os.environ}
    wake_r, wake_w = os.pipe()
    for fd in (wake_r, wake_w):
        os.set_blocking(fd, False)
    stopping = []
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path)
    listener.listen(64)
    sys.stdout.write(json.dumps({"ready": loaded, "pid": os.getpid(), "refusal": refusal(refused)}) + "\n")
    sys.stdout.flush()
    conns: dict[int, list] = {}  # fd → [socket, child pid or None]
    by_pid: dict[int, socket.socket] = {}
    own_fds = [listener, wake_r, wake_w]
    while True:
        if stopping:
            break
        ready, _, _ = select.select([0, listener, wake_r, *conns] if watch_stdin else [listener, wake_r, *conns], [], [])
        if 0 in ready and not os.read(0, 4096):  # the client closed its end: it is stopping (or gone)
            break
        if wake_r in ready:
            try:
                while os.read(wake_r, 4096):
                    pass
            except BlockingIOError:
                pass
        if listener in ready:
            conn, _ = listener.accept()
            conns[conn.fileno()] = [conn, None]
        for fd in [f for f in ready if f in conns]:
            conn, pid = conns[fd]
            try:
                msg, fds, _, _ = socket.recv_fds(conn, 1 << 22, 3)
            except OSError:
                msg, fds = b"", []
            if pid is not None:  # b"kill" (the caller's timeout) or b"" (the caller is gone)
                _kill_tree(pid)
                if not msg:
                    del conns[fd]
                    by_pid[pid] = None
                    conn.close()
                continue
            if not msg:
                del conns[fd]
                conn.close()
                continue
            req = json.loads(msg)
            why = refusal(refused)
            if why is None and startup_signature(req["env"], preload) != signature:
                why = ("fork server: the run's environment differs from the server's in variables only a fresh "
                       "interpreter reads (STARTUP_PREFIXES)")
            if why is None and any(req["env"].get(k, v) != v for k, v in used_by_imports.items()):
                why = "fork server: the run's environment differs from the server's in a variable its imports used"
            if why is not None or len(fds) != 3:
                for f in fds:
                    os.close(f)
                try:
                    conn.send(json.dumps({"error": why or "fork server: a request needs 3 fds"}).encode())
                except OSError:
                    pass
                del conns[fd]
                conn.close()
                continue
            sys.stdout.flush()
            sys.stderr.flush()
            pid = os.fork()
            if pid == 0:
                signal.set_wakeup_fd(-1)
                for s in (signal.SIGCHLD, signal.SIGTERM):
                    signal.signal(s, signal.SIG_DFL)
                for c, _ in conns.values():
                    c.close()
                for obj in own_fds:
                    obj.close() if isinstance(obj, socket.socket) else os.close(obj)
                req.update(base_path=base_path, blas_threads=blas_threads, set_by_imports=set_by_imports)
                return req, fds
            for f in fds:
                os.close(f)
            conns[fd][1] = pid
            by_pid[pid] = conn
            try:
                conn.send(json.dumps({"pid": pid}).encode())
            except OSError:  # the caller is gone already: so is its run
                _kill_tree(pid)
        while True:  # reap every child that ended (and orphans of theirs: we are their subreaper)
            try:
                pid, status, usage = os.wait4(-1, os.WNOHANG)
            except ChildProcessError:
                break
            if pid == 0:
                break
            conn = by_pid.pop(pid, None)
            if conn is None:
                continue
            try:
                conn.send(json.dumps({"rc": os.waitstatus_to_exitcode(status),
                                      "cpu": usage.ru_utime + usage.ru_stime}).encode())
            except OSError:
                pass
            conns.pop(conn.fileno(), None)
            conn.close()
    for pid in list(by_pid):  # stopping: nothing a run started outlives the server
        _kill_tree(pid)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            if os.wait4(-1, os.WNOHANG)[0] == 0:
                time.sleep(0.05)
        except ChildProcessError:
            break
    return None


_PREFECT_INIT_CODE: tuple | None = None  # the server's compiled PREFECT_INIT and import edges, for its children


def _preload_prefect(names: list[str], loaded: list[str]) -> tuple[list | None, str]:
    """Import Prefect's ``names`` in a neutral environment (no PREFECT_* variable, a throw-away PREFECT_HOME,
    logging left unconfigured), recording which module's import imports which, and compile PREFECT_INIT;
    returns ``((code, edges), "")`` or ``(None, why)``."""
    import ast
    import builtins
    import importlib.util
    import shutil

    saved = {k: v for k, v in os.environ.items() if k.startswith("PREFECT_")}
    for k in saved:
        del os.environ[k]
    home = tempfile.mkdtemp(prefix="forkserver-prefect-home-")
    os.environ["PREFECT_HOME"] = home
    try:
        edges: dict[str, set[str]] = {}
        real_import = builtins.__import__

        def recording_import(name, globals=None, locals=None, fromlist=(), level=0):
            """__import__, noting which module's import (the innermost module body running) imports what."""
            module = real_import(name, globals, locals, fromlist, level)
            frame = sys._getframe(1)
            while frame is not None and frame.f_code.co_name != "<module>":
                frame = frame.f_back
            if frame is not None:
                target = importlib.util.resolve_name("." * level + name, (globals or {}).get("__package__")) \
                    if level else name
                got = edges.setdefault(frame.f_globals.get("__name__"), set())
                got.add(target)
                got.update(f"{target}.{x}" for x in fromlist or () if f"{target}.{x}" in sys.modules)
            return module

        builtins.__import__ = recording_import
        try:
            import prefect.logging.configuration as configuration

            setup_logging = configuration.setup_logging
            configuration.setup_logging = lambda incremental=None: {}  # each child runs the real one (PREFECT_INIT)
            try:
                for name in names:
                    __import__(name)
                    loaded.append(name)
            finally:
                configuration.setup_logging = setup_logging
        finally:
            builtins.__import__ = real_import
        code = []
        for module, statement in PREFECT_INIT:
            path = getattr(sys.modules.get(module), "__file__", None)
            with open(path, encoding="utf-8") as fh:
                tree = ast.parse(fh.read(), path)
            found = [node for node in tree.body if ast.unparse(node) == statement
                     or (statement.endswith("(") and ast.unparse(node).startswith(statement))]
            if len(found) != 1:
                return None, f"{module}: {len(found)} top-level statements `{statement}` (1 expected)"
            targets = [t.id for node in found for t in getattr(node, "targets", [getattr(node, "target", None)])
                       if isinstance(t, ast.Name)]
            code.append((module, compile(ast.Module(body=found, type_ignores=[]), path, "exec"), targets))
        return (code, edges), ""
    except Exception as exc:  # noqa: BLE001 - then Prefect is refused and each run is a real exec
        return None, f"preloading Prefect failed: {exc!r}"
    finally:
        os.environ.pop("PREFECT_HOME", None)
        os.environ.update(saved)
        shutil.rmtree(home, ignore_errors=True)


class _PrefectImport:
    """In a child: the preloaded prefect modules are out of ``sys.modules`` (and their parents' attributes), as in a
    fresh interpreter, until the run imports one; this meta-path finder then puts back that module and what its
    import would have imported (the server recorded the import edges), and re-runs their PREFECT_INIT
    statements, in a fresh import's order, with the environment, cwd and files the run has at that moment
    (castex sets Prefect's defaults just before it imports Prefect; prefect.main's logging set-up comes after
    castex's own, as in a fresh process)."""

    def __init__(self, code: list, edges: dict[str, set[str]]):
        self.code, self.edges, self.replaced = code, edges, {}
        self.stash = {n: m for n, m in sys.modules.items() if n == "prefect" or n.startswith("prefect.")}
        self.specs = {n: m.__spec__ for n, m in self.stash.items()}
        for name, module in self.stash.items():
            del sys.modules[name]
            parent, _, child = name.rpartition(".")
            if parent in self.stash and vars(self.stash[parent]).get(child) is module:  # (not getattr: a module
                delattr(self.stash[parent], child)  # __getattr__ would import) the import system sets it again
        for name, attr, value in PREFECT_FRESH:
            setattr(self.stash[name], attr, value)
        sys.meta_path.insert(0, self)

    def find_spec(self, name, path=None, target=None):
        if name not in self.stash or name in sys.modules:
            return None
        import importlib.machinery

        spec = self.specs[name]
        return importlib.machinery.ModuleSpec(name, self, origin=spec.origin,
                                              is_package=spec.submodule_search_locations is not None)

    def create_module(self, spec):
        return self.stash[spec.name]

    def exec_module(self, module) -> None:
        name = module.__name__
        module.__spec__ = self.specs[name]  # the import system set ours
        todo, want = [name], set()
        while todo:  # what importing `name` imports: parents, then the recorded edges
            n = todo.pop()
            parts = n.split(".")
            for m in [".".join(parts[:i]) for i in range(1, len(parts) + 1)] + sorted(self.edges.get(n, ())):
                if m in self.stash and m not in want and (m == name or m not in sys.modules):
                    want.add(m)
                    todo.append(m)
        restored = [n for n in self.stash if n in want]  # the server's (a module follows its submodules)
        for n in restored:
            sys.modules[n] = self.stash.pop(n)
        for n in restored:
            parent, _, child = n.rpartition(".")
            if parent in sys.modules:
                setattr(sys.modules[parent], child, sys.modules[n])
            namespace = vars(sys.modules[n])
            for k, v in list(namespace.items()):  # objects an earlier statement replaced (`from X import Y`)
                if id(v) in self.replaced and self.replaced[id(v)][0] is v:
                    namespace[k] = self.replaced[id(v)][1]
        for module_name, code, targets in self.code:
            if module_name in want:
                namespace = vars(sys.modules[module_name])
                before = {t: namespace.pop(t) for t in targets if t in namespace}  # unset before it runs, as fresh
                exec(code, namespace)  # noqa: S102 - Prefect's own statement, at its own file and line
                for t, old in before.items():
                    if isinstance(old, (bool, int, float, str, bytes, tuple, type(None))):
                        continue  # only an object of its own is replaced by identity
                    self.replaced[id(old)] = (old, namespace.get(t))
                    for n in restored:
                        other = vars(sys.modules[n])
                        for k, v in list(other.items()):
                            if v is old:
                                other[k] = namespace.get(t)
        if not self.stash:
            sys.meta_path.remove(self)


def _pythonpath(value: str, cwd: str) -> list[str]:
    """PYTHONPATH's entries as sys.path holds them (site makes them absolute: an empty one is the cwd)."""
    return [os.path.abspath(os.path.join(cwd, p)) for p in value.split(os.pathsep)] if value else []


def _blas_threads(env) -> int:
    """The thread count OpenBLAS starts with in a fresh interpreter with ``env`` (its own rule)."""
    cpus = len(os.sched_getaffinity(0))
    for name in ("OPENBLAS_NUM_THREADS", "GOTO_NUM_THREADS", "OMP_NUM_THREADS"):
        if env.get(name, "").strip():
            try:
                value = int(env[name])
            except ValueError:
                value = 0
            return min(value, cpus) if value > 0 else cpus
    return cpus


def _set_blas_threads(n: int) -> None:
    """Set every loaded OpenBLAS's thread count (numpy and scipy each bundle one, with prefixed symbols)."""
    import ctypes

    with open("/proc/self/maps") as fh:
        libs = sorted({line.split()[-1] for line in fh if "openblas" in line.lower() and "/" in line})
    for path in libs:
        lib = ctypes.CDLL(path)
        for sym in ("openblas_set_num_threads", "openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                    "scipy_openblas_set_num_threads64_"):
            if hasattr(lib, sym):
                getattr(lib, sym)(n)
                break


def _child(req: dict, fds: list[int]) -> None:
    """In the forked child: become ``python -m MODULE ARGS`` (see the module docstring); never returns."""
    _prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    os.setpgid(0, 0)
    for i, fd in enumerate(fds):
        os.dup2(fd, i)  # dup2 clears close-on-exec: the run's own subprocesses inherit 0/1/2, as with exec
    for fd in fds:
        if fd > 2:
            os.close(fd)
    os.chdir(req["cwd"])
    os.umask(req["umask"])
    _set_signals_as_exec(req.get("ignored_signals", []))
    os.environ.clear()
    os.environ.update(req["env"])
    for name, value in req.get("set_by_imports", {}).items():  # as the import would have: only where unset
        if not os.environ.get(name):
            os.environ[name] = value
    cwd = os.getcwd()
    entries = []
    for p in _pythonpath(req["env"].get("PYTHONPATH", ""), cwd) + req["base_path"]:
        if p not in entries:
            entries.append(p)
    module, script, args = req.get("module"), req.get("script"), req["args"]
    if script is not None:  # `python SCRIPT ARGS`: the script's folder first on sys.path, then PYTHONPATH
        first = [] if sys.flags.safe_path else [os.path.dirname(os.path.abspath(script))]
        sys.argv = [script, *args]
        sys.orig_argv = [sys.executable, script, *args]
    else:  # `python -m MODULE ARGS`: the cwd first
        first = [] if sys.flags.safe_path else [cwd]
        sys.argv = ["-m", *args]  # runpy puts the module's file in argv[0], as for `python -m`
        sys.orig_argv = [sys.executable, "-m", module, *args]
    sys.path[:] = first + entries
    if "rich" in sys.modules:
        sys.modules["rich"]._IMPORT_CWD = os.path.abspath(cwd)
    if "multiprocessing.process" in sys.modules:
        sys.modules["multiprocessing.process"].ORIGINAL_DIR = os.path.abspath(cwd)
    # back into the collector at exit (the last atexit handler): the interpreter's final collection then frees
    # the preloaded objects in reference cycles as a fresh one would (nanobind reports any still alive as leaked)
    import atexit

    atexit.register(gc.unfreeze)
    if req.get("blas_threads", 1) != 1:
        _set_blas_threads(req["blas_threads"])
    if _PREFECT_INIT_CODE is not None and "prefect" in sys.modules:
        _PrefectImport(*_PREFECT_INIT_CODE)
    if "numpy.random" in sys.modules:
        sys.modules["numpy.random"].seed()  # fresh OS entropy, as importing numpy in a new process gives
    if sys.stdout is not None and os.isatty(1):  # the server's stdout is a pipe; a fresh one on a terminal
        sys.stdout.reconfigure(line_buffering=True)  # is line-buffered
    import runpy

    try:
        if script is not None:
            runpy.run_path(script, run_name="__main__")
        else:
            runpy._run_module_as_main(module)  # what `python -m` calls
    except SystemExit:
        raise
    except KeyboardInterrupt:
        raise  # the interpreter ends by SIGINT, as after an uncaught Ctrl-C
    except BaseException as exc:  # noqa: BLE001 - the interpreter's own handling, without this frame
        tb = exc.__traceback__.tb_next if exc.__traceback__ is not None else None
        exc.__traceback__ = tb  # the default hook prints the exception's own traceback, not its argument
        sys.last_type, sys.last_value, sys.last_traceback = type(exc), exc, tb
        sys.excepthook(type(exc), exc, tb)
        raise SystemExit(1) from None
    raise SystemExit(0)


def serve(path: str, parent: int, preload: list[str], refused: tuple[str, ...] = REFUSED, **options) -> int:
    """Run the server (see ``_serve``); in each forked child, become the run (never returns there)."""
    got = _serve(path, parent, preload, refused, **options)
    if got is None:
        return 0
    _child(*got)
    raise AssertionError("unreachable: _child ends the interpreter")


# the signals a terminal or a caller sends to a process it stops: passed on to the run (SIGKILL cannot be: the
# client's death closes its connection, and the server then kills the run's tree)
FORWARDED = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT, signal.SIGUSR1, signal.SIGUSR2)


def client(path: str, module: str, args: list[str], cpu_log: str | None = None) -> int:
    """``forkserver.py run [--cpu-log FILE] SOCKET MODULE ARGS...``: this process becomes ``python -m MODULE
    ARGS`` as far as its caller can tell, the run itself being a child forked by the server at SOCKET with this
    process's environment, cwd, umask and stdin/stdout/stderr. For a caller that starts a program by path (an
    executable wrapper script ``exec``s this), where ``run_completed`` cannot stand in: the FORWARDED signals
    this process gets go to the run, the run's exit status is this process's (a signal's death too: re-raised
    here), and this process's SIGKILL kills the run's tree. The server refuses, or is not there: a real exec of
    ``python -m MODULE ARGS`` instead (so nothing else differs). ``cpu_log``: a JSON line per run appended
    (module, rc, forked, the forked run's CPU seconds: they are the server's children's, not the caller's)."""
    pid: list[int] = []
    pending: list[int] = []
    ignored = _ignored_signals()  # the caller's, before forward() takes them over

    def forward(signum, _frame) -> None:
        if not pid:
            pending.append(signum)
            return
        try:
            os.kill(pid[0], signum)
        except ProcessLookupError:  # it ended already: its status is on its way
            pass

    for s in FORWARDED:
        signal.signal(s, forward)
    stdin = 0 if _valid_fd(0) else os.open(os.devnull, os.O_RDONLY)
    done, forked = None, False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as sock:
            sock.connect(path)
            msg = json.dumps({"module": module, "args": list(args), "env": dict(os.environ), "cwd": os.getcwd(),
                              "umask": _umask(), "ignored_signals": ignored}).encode()
            socket.send_fds(sock, [msg], [stdin, 1, 2])
            first = json.loads(sock.recv(1 << 16) or b"{}")
            if "pid" in first:
                forked = True
                pid.append(first["pid"])
                for signum in pending:
                    forward(signum, None)
                last = sock.recv(1 << 16)  # a signal here: forward() runs, the call resumes (PEP 475)
                done = json.loads(last) if last else None
    except OSError:  # no server at SOCKET (or it went away before forking): nothing ran
        if forked:
            raise
    if cpu_log:
        with open(cpu_log, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"module": module, "forked": forked, "rc": done and done["rc"],
                                 "cpu": done["cpu"] if done else 0.0}) + "\n")
    if not forked:  # refused or no server: the real thing (signals back to the caller's first, as exec keeps them)
        for s in FORWARDED:
            signal.signal(s, signal.SIG_IGN if int(s) in ignored else signal.SIG_DFL)
        if stdin != 0:
            os.close(stdin)
        os.execv(sys.executable, [sys.executable, "-m", module, *args])
    if done is None:
        raise RuntimeError(f"the fork server at {path} went away during a run")
    rc = done["rc"]
    if rc < 0:  # the run died of a signal: so do we
        signal.signal(-rc, signal.SIG_DFL)
        os.kill(os.getpid(), -rc)
        return 128 - rc  # a signal whose default is not to end a process: the shell's code for it
    return rc


def main(argv: list[str]) -> int:
    if len(argv) in (4, 5) and argv[0] == "serve":
        refused = tuple(m for m in argv[4].split(",") if m) if len(argv) == 5 else REFUSED
        return serve(argv[1], int(argv[2]), [m for m in argv[3].split(",") if m], refused)
    if len(argv) >= 3 and argv[0] == "run":
        cpu_log = None
        if argv[1] == "--cpu-log" and len(argv) >= 5:
            cpu_log, argv = argv[2], [argv[0], *argv[3:]]
        return client(argv[1], argv[2], argv[3:], cpu_log)
    print("usage: forkserver.py serve SOCKET PARENT_PID PRELOAD,... [REFUSED,...]\n"
          "       forkserver.py run [--cpu-log FILE] SOCKET MODULE [ARGS...]", file=sys.stderr)
    return 2


# --- the client ------------------------------------------------------------------------------------------

class ForkRefused(RuntimeError):
    """The server would not fork (it has threads, or imported a module it must not have)."""


class ForkServer:
    """The client: starts the server (a direct child of this process), runs modules in forked children.

    ``run`` is thread-safe (one connection per run). ``cpu_s`` sums the children's rusage (the server reports
    it: they are its children, not ours, until it exits and we reap it)."""

    def __init__(self, preload: tuple[str, ...] = CLI_PRELOAD, env: dict[str, str] | None = None,
                 start_timeout: float = 600, refused: tuple[str, ...] = REFUSED):
        self.env = dict(os.environ if env is None else env)
        self.preload = tuple(preload)
        self.signature = startup_signature(self.env, self.preload)
        self.dir = tempfile.mkdtemp(prefix="castex-forkserver-")
        self.path = os.path.join(self.dir, "sock")
        self.log = os.path.join(self.dir, "server.log")
        self.cpu_s, self.runs = 0.0, 0
        self.lock = threading.Lock()
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), "serve", self.path,
                                          str(os.getpid()), ",".join(preload), ",".join(refused)], env=self.env,
                                         cwd=self.dir,
                                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log)
        ready, _, _ = select.select([self.proc.stdout], [], [], start_timeout)
        line = self.proc.stdout.readline() if ready else b""
        if not line:
            self.close()
            raise RuntimeError(f"the fork server did not start: {open(self.log, errors='replace').read()[-3000:]}")
        ready = json.loads(line)
        self.preloaded, self.refusal = ready["ready"], ready.get("refusal")

    def can_run(self, env: dict[str, str]) -> bool:
        """Whether a child with ``env`` would be what a fresh interpreter is (same startup-read variables)."""
        return self.refusal is None and self.proc.poll() is None and startup_signature(env, self.preload) == self.signature

    def run(self, module: str, args: list[str], *, env: dict[str, str], cwd: str | None = None,
            fds: tuple[int, int, int] = (0, 1, 2), timeout: float | None = None) -> tuple[int, float, bool]:
        """``python -m MODULE ARGS`` in a forked child with stdin/stdout/stderr = ``fds``; returns
        ``(returncode, cpu_s, timed_out)``. Past ``timeout`` s the child and its descendants are killed
        (``returncode`` then -9). Raises ForkRefused when the server will not fork."""
        done, timed_out = request(self.path, {"module": module, "args": list(args), "env": dict(env),
                                              "cwd": cwd or os.getcwd()}, fds, timeout, f"log {self.log}")
        with self.lock:
            self.cpu_s += done["cpu"]
            self.runs += 1
        return done["rc"], done["cpu"], timed_out

    def close(self) -> int:
        """Stop the server (its stdin's EOF) and reap it: its CPU time (and its children's) becomes ours."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            self.proc.stdin.close()
        try:
            rc = self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            rc = self.proc.wait()
        self.proc.stdout.close()
        for name in (self.path, self.log):
            try:
                os.unlink(name)
            except OSError:
                pass
        try:
            os.rmdir(self.dir)
        except OSError:
            pass
        return rc


def request(path: str, req: dict, fds, timeout: float | None = None, where: str = "") -> tuple[dict, bool]:
    """Send one run to the server at ``path`` and wait for it: ``({rc, cpu}, timed_out)``; past ``timeout``
    s the server kills the run and its descendants. Raises ForkRefused when the server will not fork."""
    msg = json.dumps({**req, "umask": _umask(), "ignored_signals": _ignored_signals()}).encode()
    with socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET) as sock:
        sock.connect(path)
        socket.send_fds(sock, [msg], list(fds))
        first = sock.recv(1 << 16)
        if not first:
            raise RuntimeError(f"the fork server went away ({where})")
        if "error" in json.loads(first):
            raise ForkRefused(json.loads(first)["error"])
        timed_out = False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            wait = None if deadline is None else max(0.0, deadline - time.monotonic())
            ready, _, _ = select.select([sock], [], [], wait)
            if ready:
                break
            timed_out, deadline = True, None
            sock.send(b"kill")
        last = sock.recv(1 << 16)
    if not last:
        raise RuntimeError(f"the fork server went away during a run ({where})")
    return json.loads(last), timed_out


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _ignored_signals() -> list[int]:
    """The FORWARDED signals this process ignores (SIG_IGN): what an exec of it would hand on to its child."""
    return [int(s) for s in FORWARDED if signal.getsignal(s) == signal.SIG_IGN]


def _set_signals_as_exec(ignored: list[int]) -> None:
    """In the child: FORWARDED as a fresh interpreter started by the caller has them (see the module docstring)."""
    for s in FORWARDED:
        signal.signal(s, signal.SIG_IGN if int(s) in ignored
                      else signal.default_int_handler if s == signal.SIGINT else signal.SIG_DFL)


def run_completed(server: ForkServer, module: str, args: list[str], *, env: dict[str, str],
                  cwd: str | None = None, timeout: float | None = None, text: bool = True,
                  input: str | bytes | None = None) -> subprocess.CompletedProcess:
    """``subprocess.run([sys.executable, "-m", MODULE, *ARGS], capture_output=True, text=text, env=env,
    cwd=cwd, timeout=timeout, input=input)``, run in a forked child: the same CompletedProcess (args,
    returncode, stdout, stderr), or the same TimeoutExpired (with what was captured) after killing it."""
    import locale

    cmd = [sys.executable, "-m", module, *args]
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err, tempfile.TemporaryFile() as inp:
        if input is not None:
            inp.write(input.encode(locale.getpreferredencoding(False)) if isinstance(input, str) else input)
            inp.flush()
            inp.seek(0)
            stdin = inp.fileno()
        else:
            stdin = 0 if _valid_fd(0) else os.open(os.devnull, os.O_RDONLY)
        try:
            rc, _, timed_out = server.run(module, args, env=env, cwd=cwd, fds=(stdin, out.fileno(), err.fileno()),
                                          timeout=timeout)
        finally:
            if stdin not in (0, inp.fileno()):
                os.close(stdin)
        out.seek(0)
        err.seek(0)
        stdout, stderr = out.read(), err.read()
    if text:  # what Popen's text mode gives: the locale's encoding, universal newlines
        enc = locale.getpreferredencoding(False)
        stdout, stderr = (b.decode(enc).replace("\r\n", "\n").replace("\r", "\n") for b in (stdout, stderr))
    if timed_out:
        raise subprocess.TimeoutExpired(cmd, timeout, output=stdout, stderr=stderr)
    return subprocess.CompletedProcess(cmd, rc, stdout, stderr)


def _valid_fd(fd: int) -> bool:
    try:
        os.fstat(fd)
        return True
    except OSError:
        return False


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
