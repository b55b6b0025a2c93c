"""Ctrl-C and SIGTERM: stop at a safe point, keep the work, exit 130.

The CLI wraps a run in :func:`handling_signals`. The first SIGINT/SIGTERM only
sets a flag; the optimization loop (:mod:`castex.optimize`) looks at it at every
step boundary, writes a checkpoint and raises :class:`Interrupted`, so a rerun
resumes from that step. A stage without safe points (load, unwrap, export: a
few seconds each) is stopped by a KeyboardInterrupt raised in the main thread
``grace_s`` (2 s) later, or at once by a second signal. Stages stay Prefect-free:
this module only holds a flag.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterator, TypeVar

from .errors import Interrupted, StageTimeout
from .lock import RunLock

T = TypeVar("T")

_requested = threading.Event()
_signal_name: list[str] = []
_timers: list[threading.Timer] = []  # the pending grace-time KeyboardInterrupts
_deadline = threading.local()  # .value: (monotonic deadline, limit s, stage) of the stage run by this thread


@contextlib.contextmanager
def stage_deadline(stage: str, limit_s: float | None, remaining_s: float | None = None) -> Iterator[None]:
    """Give the stage this thread runs ``limit_s`` seconds (``orchestration.stage_timeout_s``; ``remaining_s``
    of them left): its optimization loop stops at the first step boundary past it, with a checkpoint.

    Why not only Prefect's ``timeout_seconds``: stages run in worker threads, where Prefect can stop them
    only by an exception injected mid-step (Prefect warns so itself), which cannot leave a checkpoint of
    that step. A no-op with ``limit_s`` None."""
    previous = getattr(_deadline, "value", None)
    if limit_s is not None:
        left = float(limit_s if remaining_s is None else remaining_s)
        _deadline.value = (time.monotonic() + left, float(limit_s), stage)
    try:
        yield
    finally:
        _deadline.value = previous


def past_deadline() -> bool:
    """True once the stage this thread runs is past its :func:`stage_deadline`."""
    value = getattr(_deadline, "value", None)
    return value is not None and time.monotonic() >= value[0]


def timed_out(step: int, total: int, checkpoint) -> StageTimeout:
    """The error a stage raises at its safe point past its deadline (after writing ``checkpoint``): one line."""
    _, limit, stage = _deadline.value
    return StageTimeout(f"stage {stage} ran past its timeout of {limit:g} s at step {step} of {total} "
                        f"(checkpoint {checkpoint}); raise it and run again: the stage resumes from there",
                        setting=f"orchestration.stage_timeout_s.{stage}")


def requested() -> bool:
    """True once SIGINT/SIGTERM arrived during :func:`handling_signals`."""
    return _requested.is_set()


def interrupted(stage: str, step: int, total: int, checkpoint) -> Interrupted:
    """The error a stage raises at its safe point (after writing ``checkpoint``).

    The safe point is reached: the grace-time KeyboardInterrupt is no longer needed (stages run in
    worker threads under Prefect; forcing it into the main thread would cut the manifest/API writes
    that record the stop)."""
    for timer in _timers:
        timer.cancel()
    name = _signal_name[0] if _signal_name else "a signal"
    return Interrupted(f"{stage} stopped by {name} after step {step} of {total}; checkpoint {checkpoint}",
                       setting=stage, hint="run the same command again to resume from there")


@contextlib.contextmanager
def handling_signals(grace_s: float = 2.0) -> Iterator[None]:
    """Install the SIGINT/SIGTERM handlers for the duration of a run (main thread only; a no-op elsewhere)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    main_id = threading.main_thread().ident
    timers = _timers

    def handler(signum, frame):
        if _requested.is_set():
            raise KeyboardInterrupt  # second signal, or no safe point reached within grace_s
        _requested.set()
        _signal_name.append(signal.Signals(signum).name)
        # a real signal aimed at the main thread interrupts a blocking call there (PEP 475 reruns the handler)
        timer = threading.Timer(grace_s, signal.pthread_kill, (main_id, signal.SIGINT))
        timer.daemon = True
        timer.start()
        timers.append(timer)

    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in saved:
        signal.signal(s, handler)
    try:
        yield
    finally:
        for timer in timers:
            timer.cancel()
        timers.clear()
        for s, h in saved.items():
            signal.signal(s, h)
        _requested.clear()
        _signal_name.clear()


def guarded_run(out: str | Path, job: Callable[[], T], on_interrupt: Callable[[Path, BaseException], Any]) -> T:
    """Run ``job`` holding ``out``'s lock (:mod:`castex.lock`), with SIGINT/SIGTERM stopping it at a safe point.

    A stopped run calls ``on_interrupt(out, exc)`` (the API passes
    :func:`castex.export.manifest.mark_interrupted`: the run's ``manifest.json`` then says
    ``"status": "interrupted"``; this module stays below the manifest writer) and
    :class:`Interrupted` (or KeyboardInterrupt) propagates (the CLI exits 130).
    """
    with RunLock(out), handling_signals():
        try:
            result = job()
        except (Interrupted, KeyboardInterrupt) as exc:
            on_interrupt(Path(out), exc)
            raise
        if requested():  # a library finishes its table even when its assets were stopped
            on_interrupt(Path(out), KeyboardInterrupt())
            raise Interrupted("stopped by a signal", path=out, hint="run the same command again to resume")
        return result
