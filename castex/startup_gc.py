"""Python's cyclic garbage collector paused while a ``castex texture/refine/batch`` process imports its libraries.

Why: starting a run imports torch, Prefect, pydantic, trimesh, scipy… ≈ 1 M long-lived objects, and the
collector walks them again and again as they are made (each full collection visits every object so far)
while they hold almost no garbage. Measured on a fully cached ``castex texture`` rerun (2-core box, shared
Prefect server, load ≈ 13): 10.0 / 10.1 CPU-s with the collector on, 7.8 / 8.8 with it off for the whole
process. Only the start is paused: :func:`resume` (called once the flows and their libraries are imported,
before any stage runs) freezes what exists then (``gc.freeze``: those objects live as long as the process;
later collections skip them, the pattern the ``gc`` docs give for a process that imports, then works) and
turns the collector back on, so a stage's cyclic garbage (and the tensors it holds) is collected as before.

Only the CLI's :func:`castex.cli.main` pauses (a library user's process is never touched), and only for the
commands that reach :func:`castex.api._flows`, which resumes; every other command runs with the collector on.
"""

from __future__ import annotations

import gc

# the commands whose process reaches castex.api._flows (which calls resume) within seconds of starting
PAUSING_COMMANDS = frozenset({"texture", "refine", "batch"})
_paused = [False]


def pause_for(argv: list[str]) -> bool:
    """Pause the collector when ``argv`` (without the program name) runs one of :data:`PAUSING_COMMANDS`
    (the first argument that is not an option: the global options take no value); → whether it paused."""
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in PAUSING_COMMANDS or not gc.isenabled():
        return False
    gc.disable()
    _paused[0] = True
    return True


def resume() -> None:
    """Undo :func:`pause_for` (a no-op when it did not pause): freeze the objects made so far, collector on."""
    if _paused[0]:
        _paused[0] = False
        gc.freeze()
        gc.enable()
