"""One interpreter for the sections of bench/gpu_check.sh's CPU dry run (never used on a GPU run).

Each section is a script of its own, and in the dry run most of its CPU time went to importing torch,
diffusers, transformers, trimesh and castex (measured on the 2-core CI box: env 3.2, raster 9.8, step 15.3,
memory 19.4, oom 16.0, sd 12.8 CPU-s, of which the tiny models' work is the small part). Here one server
process imports them once and forks a child per section; the child takes the section's stdin, stdout and
stderr (passed over the socket), cwd, environment and argv, puts the script's folder first on sys.path and
runs it as ``__main__``, so the runner sees what ``python SCRIPT ARGS`` would give: the same output files
and exit status (128 + N when a signal N ended it). When the client is ended (gpu_check.sh's ``timeout``),
the server kills the section's process group.

    python bench/gpucheck_forkserver.py serve SOCKET              # gpu_check.sh --cpu-dry-run starts it
    python bench/gpucheck_forkserver.py run SOCKET SCRIPT ARGS... # one section, as `python SCRIPT ARGS...`

torch and fork: the server runs no torch op, so no OpenMP/intra-op thread pool exists when it forks
(checked: it refuses to serve with more than one thread, and gpu_check.sh then runs each section as before).
"""

from __future__ import annotations

import json
import os
import select
import signal
import socket
import sys

# what the sections import (bench/gpucheck_lib.py and the gpu_check_*.py); castex_flows (Prefect) is not here:
# Prefect reads its settings when imported, and only the oom section needs it
PRELOAD = ("numpy", "torch", "trimesh", "diffusers", "transformers",
           # diffusers and transformers load their model classes lazily, on first use: in each section again (1-2
           # CPU-s each, 2-core box) unless loaded here
           "diffusers.models.unets.unet_2d_condition", "diffusers.models.autoencoders.autoencoder_kl",
           "transformers.models.t5.modeling_t5", "transformers.models.clip.modeling_clip",
           "castex.config", "castex.mesh",
           "castex.stages.load", "castex.stages.preprocess", "castex.stages.unwrap", "castex.render",
           "castex.render.light", "castex.render.encoding", "castex.render.backend_embree",
           "castex.render.backend_torch", "castex.optimize", "castex.texture_adam", "castex.textures",
           "castex.guidance.base", "castex.guidance.deepfloyd", "castex.guidance.random_if", "castex.guidance.tiny",
           "castex.guidance.tiny_sd", "castex.guidance.random_sd", "castex.guidance.stable_diffusion")


def serve(path: str) -> int:
    for name in PRELOAD:
        try:
            __import__(name)
        except Exception as exc:  # noqa: BLE001 - a section that needs it imports it again and reports the error
            print(f"forkserver: preloading {name} failed: {exc}", file=sys.stderr, flush=True)
    if len(os.listdir("/proc/self/task")) != 1:
        print("forkserver: preloading started threads; not serving (forking would copy their locks)", file=sys.stderr)
        return 3
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.bind(path)  # gpu_check.sh waits for the socket: it exists once the imports are done
    sock.listen(1)
    while True:
        conn, _ = sock.accept()
        msg, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
        req = json.loads(msg)
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            sock.close()
            conn.close()
            return _child(req, fds)
        for fd in fds:
            os.close(fd)
        conn.send(str(pid).encode())
        status = None
        while status is None:
            ready, _, _ = select.select([conn], [], [], 0.1)
            if ready and not conn.recv(16):  # the client is gone (its timeout ended it): so is the section
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:  # not yet its own group leader
                    os.kill(pid, signal.SIGKILL)
            done, wstatus = os.waitpid(pid, os.WNOHANG)
            if done:
                status = os.waitstatus_to_exitcode(wstatus)
        try:
            conn.send(str(status).encode())
        except OSError:
            pass
        conn.close()


def _child(req: dict, fds: list[int]) -> int:
    """In the forked child: become ``python SCRIPT ARGS``; what it raises (SystemExit) ends the interpreter."""
    import runpy

    os.setpgid(0, 0)
    for i, fd in enumerate(fds):
        os.dup2(fd, i)
        os.close(fd)
    os.chdir(req["cwd"])
    os.environ.clear()
    os.environ.update(req["env"])
    script = req["argv"][0]
    sys.argv = list(req["argv"])
    sys.path[0] = os.path.dirname(os.path.abspath(script))
    runpy.run_path(script, run_name="__main__")
    return 0


def run(path: str, argv: list[str]) -> int:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    sock.connect(path)
    req = json.dumps({"argv": argv, "cwd": os.getcwd(), "env": dict(os.environ)}).encode()
    socket.send_fds(sock, [req], [0, 1, 2])
    pid = sock.recv(64)
    status = sock.recv(64)
    if not pid or not status:
        print("forkserver: the server went away before the section ended", file=sys.stderr)
        return 1
    code = int(status)
    return code if code >= 0 else 128 - code


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "serve":
        sys.exit(serve(sys.argv[2]))
    if len(sys.argv) >= 4 and sys.argv[1] == "run":
        sys.exit(run(sys.argv[2], sys.argv[3:]))
    sys.exit("usage: gpucheck_forkserver.py serve SOCKET | run SOCKET SCRIPT ARGS...")
