"""Errors a user can act on, and the one line the CLI prints for them.

Every error castex raises for bad input says *which file or setting*, *what is
wrong* and *what to do*; the CLI prints it as one line (:func:`one_line`)::

    error: <file or setting>: <what is wrong>; <what to do>

and exits with the error's ``exit_code`` (2 bad input/config, 1 failed run,
130 interrupted). docs/errors.md is the user-facing contract.
"""

from __future__ import annotations

import errno
from pathlib import Path


class CastexError(Exception):
    """Base class: a problem the user can fix. ``str()`` is the full message.

    ``path`` names the file, ``setting`` the config key or flag (``seed``,
    ``--concurrency``) the message is about; one of them is the line's subject.
    """

    exit_code = 2

    def __init__(self, what: str, *, path: str | Path | None = None, hint: str | None = None,
                 setting: str | None = None):
        self.what = what
        self.path = Path(path) if path is not None else None
        self.setting = setting
        self.hint = hint
        parts = []
        if self.path is not None:
            parts.append(f"{self.path}: ")
        elif setting:
            parts.append(f"{setting}: ")
        parts.append(what)
        if hint:
            parts.append(f"\n  hint: {hint}")
        super().__init__("".join(parts))


class InputError(CastexError):
    """An input file (mesh, texture, manifest, envmap) is missing or unusable."""


class ConfigError(CastexError):
    """A configuration value or preset is invalid."""


class ModelError(CastexError):
    """Model weights are missing, gated or incompatible."""


class StageError(CastexError):
    """A pipeline stage failed for a reason other than its input (e.g. divergence)."""

    exit_code = 1


class StageTimeout(StageError, TimeoutError):
    """A stage ran past its ``orchestration.stage_timeout_s`` and stopped at a step boundary (a TimeoutError:
    Prefect's task engine records it as its own ``TimedOut`` state)."""


class DiskFull(CastexError):
    """ENOSPC/EDQUOT while writing an output: not retried (it would fail the same way), exit 1."""

    exit_code = 1


class RunLocked(CastexError):
    """Another live castex process holds the run folder's lock (castex.lock)."""


class Interrupted(CastexError):
    """SIGINT/SIGTERM stopped the run at a safe point (a checkpoint was written first)."""

    exit_code = 130


def _printable(text: str) -> str:
    """Control characters (a hostile prompt or file name) shown escaped, so the message stays one line."""
    return "".join(c if c.isprintable() or c == " " else f"\\x{ord(c):02x}" if ord(c) < 256 else f"\\u{ord(c):04x}"
                   for c in text)


def _flatten(text: str) -> str:
    return "; ".join(part.strip() for part in str(text).splitlines() if part.strip())


def one_line(exc: BaseException) -> str:
    """``error: <file or setting>: <what is wrong>; <what to do>`` — always a single line."""
    if isinstance(exc, CastexError):
        subject = str(exc.path) if exc.path is not None else exc.setting
        parts = [_flatten(exc.what)]
        if exc.hint:
            parts.append(_flatten(exc.hint))
        body = "; ".join(p for p in parts if p)
        line = f"{subject}: {body}" if subject else body
    else:  # an unexpected failure: name it, point at --debug
        what = _flatten(str(exc)) or type(exc).__name__
        line = f"{type(exc).__name__}: {what}; rerun with --debug (or CASTEX_DEBUG=1) for the traceback"
    return "error: " + _printable(line)


USER_ERROR_NAMES = ("CastexError", "InputError", "ConfigError", "ModelError", "StageError", "DiskFull", "RunLocked",
                    "Interrupted", "KeyboardInterrupt")
# what Prefect logs when Ctrl-C stops a run (castex prints its own line)
PREFECT_INTERRUPT_MESSAGES = ("aborted by an interrupt signal", "Execution was interrupted")


class ReportedElsewhere(Exception):
    """A failure castex has already reported in one line, raised again only so that Prefect's state is right
    (a library's failed asset: its task run must be Failed, and its row carries the one-line error). Prefect's
    terminal traceback for it repeats what the row and the asset's own log line say, so the filter drops it."""


class UserErrorLogFilter:
    """A ``logging`` filter for Prefect's terminal handler: drops its records about castex's user errors.

    The CLI prints those itself as one line; Prefect's own ERROR records (a
    traceback per failed task and flow) still go to the Prefect API handler.
    """

    def filter(self, record) -> bool:
        if record.levelno < 30 or not record.name.startswith("prefect"):
            return True
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, (CastexError, KeyboardInterrupt, ReportedElsewhere)):
            return False
        message = record.getMessage() if record.args else str(record.msg)
        reported = tuple(c.__name__ for c in ReportedElsewhere.__subclasses__())
        return not any(name in message for name in USER_ERROR_NAMES + reported + PREFECT_INTERRUPT_MESSAGES)


def quiet_prefect_user_errors() -> None:
    """Put :class:`UserErrorLogFilter` on Prefect's terminal handlers (not with ``CASTEX_DEBUG=1``).

    Call after Prefect is imported (its console handler sits on the root logger).
    """
    import logging
    import os

    if os.environ.get("CASTEX_DEBUG", "") not in ("", "0", "false"):
        return
    for name in ("", "prefect", "prefect.flow_runs", "prefect.task_runs"):
        for handler in logging.getLogger(name).handlers:
            if "api" not in type(handler).__name__.lower() and not any(
                    isinstance(f, UserErrorLogFilter) for f in handler.filters):
                handler.addFilter(UserErrorLogFilter())


# A full disk or quota (here, below castex.io, so the CLI's catch-all can name it without importing numpy).
DISK_FULL_ERRNOS = (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC))


def _disk_error(exc: OSError, path: Path) -> Exception:
    """A full disk or quota → :class:`~castex.errors.DiskFull` (one line, exit 1, never retried); others unchanged."""
    if exc.errno not in DISK_FULL_ERRNOS:
        return exc
    what = "no space left on the device" if exc.errno == errno.ENOSPC else "the disk quota is exceeded"
    return DiskFull(f"cannot be written: {what}", path=path,
                    hint="free space (or raise the quota) and run the same command again to resume")
